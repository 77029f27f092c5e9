"""``synxray dataset carm``: C-arm views of CTs with pose, material masks and landmarks.

Example::

    synxray dataset carm phantom:64 --views 200 --seed 0 --size 128 -o carm_ds
    synxray dataset verify carm_ds

A killed build resumes when rerun with the same arguments.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from synxray.commands import UsageError


def add_parser(kinds) -> None:
    """Add ``carm`` to the ``synxray dataset`` subcommands."""
    c = kinds.add_parser(
        "carm", help="C-arm views with pose, material masks and landmarks (synxray.datasets.carm_plan)"
    )
    c.add_argument("ct", nargs="+", metavar="CT", help="CT sources: DICOM folder, NIfTI, .npy volume or phantom:N")
    c.add_argument("-o", "--output", required=True, help="output folder (new, empty, or a build to resume)")
    c.add_argument("--views", type=int, required=True, help="views in all, assigned to the CTs in turn")
    c.add_argument("--seed", type=int, default=0, help="seed of every pose (default 0)")
    c.add_argument("--size", type=int, default=128, help="detector side in pixels (default 128)")
    c.add_argument("--pitch", type=float, default=None, help="pixel pitch in mm (default: the detector spans the CT)")
    c.add_argument(
        "--model",
        default="attenuation",
        choices=("attenuation", "lut", "physics"),
        help="render model (default attenuation)",
    )
    for name, lo, hi, unit in (
        ("primary", -40, 40, "degrees"),
        ("secondary", -20, 20, "degrees"),
        ("sid", 700, 800, "mm"),
        ("sdd", 1100, 1300, "mm"),
    ):
        c.add_argument(
            f"--{name}",
            type=float,
            nargs=2,
            default=(lo, hi),
            metavar=("MIN", "MAX"),
            help=f"{name} range in {unit} (default {lo} {hi})",
        )
    c.add_argument("--iso-jitter", type=float, default=10.0, help="isocentre jitter per axis in mm (default 10)")
    c.add_argument("--landmarks", default=None, help="JSON file: a list of [axis0, axis1, axis2] points in CT-frame mm")
    c.add_argument("--block", type=int, default=8, help="views per task (default 8)")
    c.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="local worker processes (default: the CPU count)"
    )
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=run)


def _landmarks(path):
    if path is None:
        return None
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise UsageError(f"--landmarks {path!r}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise UsageError(f"--landmarks {path!r} is not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("points")
    return data


def run(args) -> int:
    from synxray.datasets import build
    from synxray.datasets.carm_plan import plan_carm

    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    plan = plan_carm(
        args.ct,
        args.views,
        args.seed,
        primary=args.primary,
        secondary=args.secondary,
        sid=args.sid,
        sdd=args.sdd,
        iso_jitter_mm=args.iso_jitter,
        detector_shape=(args.size, args.size),
        pitch_mm=args.pitch,
        model=args.model,
        landmarks=_landmarks(args.landmarks),
        block=args.block,
    )
    out = Path(args.output)
    summary = build(plan, out, workers=args.workers, progress=not args.quiet, log=lambda m: print(m, file=sys.stderr))
    if summary["state"] == "complete":
        print(f"{out}: carm dataset already complete ({args.views} views); nothing to do")
    else:
        verb = "resumed and finished" if summary["state"] == "resumed" else "built"
        print(
            f"{verb} carm dataset in {out}: {args.views} views, {summary['files']} files written in "
            f"{summary['seconds']:.1f} s ({summary['images_per_s']:.2f} views/s)"
        )
    return 0

"""``synxray dataset carm``: C-arm views of CTs with pose, label masks, landmarks and needle chords.

Example::

    synxray dataset carm --ct ct.nii.gz --labels labels.nii.gz --landmarks points.json -n 200 --size 128 -o carm_ds
    synxray dataset verify carm_ds

Images are 16-bit PNGs of the clipped transmission (``--image-format png16``, default) or the
float32 image as ``.npy`` or TIFF (``--image-format npy|tiff``).  A killed build resumes when
rerun with the same arguments; ``--scheduler local`` runs the tasks on a Dask LocalCluster of
``--workers`` processes, ``--scheduler tcp://host:8786`` on a cluster that sees the output folder.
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
    c.add_argument("ct", nargs="*", metavar="CT", help="CT sources: DICOM folder, NIfTI, .npy volume or phantom:N")
    c.add_argument("--ct", dest="ct_option", nargs="+", default=None, metavar="CT", help="CT sources (as CT)")
    c.add_argument("-o", "--output", required=True, help="output folder (new, empty, or a build to resume)")
    c.add_argument("-n", "--views", type=int, required=True, help="views in all, assigned to the CTs in turn")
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
    c.add_argument(
        "--no-masks",
        action="store_true",
        help="write no masks or line lengths (one render a view: image, pose, landmarks, needle)",
    )
    c.add_argument(
        "--labels",
        nargs="+",
        default=None,
        metavar="PATH",
        help="integer label volume per CT (NIfTI, .npy or DICOM series on the CT's voxel grid): a mask and line "
        "length per label value; default: approximate material masks from HU",
    )
    c.add_argument(
        "--image-format",
        default="png16",
        choices=("png16", "npy", "tiff"),
        help="png16 (default: 16-bit PNG of the clipped transmission), npy or tiff (float32 image)",
    )
    p = c.add_argument_group("physics model (--model physics)")
    p.add_argument("--kvp", type=float, default=None, help="tube voltage kV of the SpekPy spectrum (default 120)")
    p.add_argument("--energy", type=float, default=None, metavar="KEV", help="a monochromatic beam at KEV instead")
    p.add_argument("--mas", type=float, default=None, help="tube current-time product mAs (default 1)")
    p.add_argument("--noise", action="store_true", help="Poisson quantum noise, seeded per view from --seed")
    n = c.add_argument_group("needle")
    n.add_argument(
        "--needle",
        nargs=6,
        type=float,
        default=None,
        metavar=("H0", "H1", "H2", "T0", "T1", "T2"),
        help="needle hub and tip, mm in the CT frame, as synxray carm: drawn in and its chord written per view",
    )
    n.add_argument("--needle-radius", type=float, default=0.6, help="needle radius mm (default 0.6)")
    n.add_argument("--needle-mu", type=float, default=0.23, help="needle attenuation 1/mm (default 0.23)")
    n.add_argument("--needle-tip", type=float, default=2.0, help="length of the conical tip mm (default 2)")
    c.add_argument("--block", type=int, default=8, help="views per task (default 8)")
    c.add_argument(
        "--workers", type=int, default=os.cpu_count() or 1, help="local worker processes (default: the CPU count)"
    )
    c.add_argument(
        "--scheduler",
        default=None,
        help="Dask: 'local' (a LocalCluster of --workers processes) or a scheduler address tcp://host:8786",
    )
    c.add_argument(
        "--scheduler-timeout", type=float, default=20.0, help="seconds to wait for the Dask scheduler (default 20)"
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


class _local_cluster:
    """A Dask ``LocalCluster`` of ``n`` single-threaded worker processes; yields its scheduler address."""

    def __init__(self, n):
        self.n = n

    def __enter__(self):
        try:
            from distributed import LocalCluster
        except ImportError:
            raise UsageError("--scheduler local needs dask distributed: pip install 'dask[distributed]'") from None
        self.cluster = LocalCluster(
            n_workers=self.n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        )
        return self.cluster.scheduler_address

    def __exit__(self, *exc):
        self.cluster.close()
        return False


def run(args) -> int:
    from synxray.datasets import build
    from synxray.datasets.carm_plan import plan_carm

    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    if args.ct and args.ct_option:
        raise UsageError("give the CTs once: as CT arguments or after --ct, not both")
    cts = args.ct or args.ct_option
    if not cts:
        raise UsageError("no CT given; pass CT sources (e.g. --ct ct.nii.gz or phantom:64)")
    physics = {k: v for k, v in (("kvp", args.kvp), ("energy_kev", args.energy), ("mas", args.mas)) if v is not None}
    if args.noise:
        physics["noise"] = True
    if physics and args.model != "physics":
        raise UsageError("--kvp, --energy, --mas and --noise need --model physics")
    needle = None
    if args.needle is not None:
        from synxray.carm.needle import Needle

        h, t = args.needle[:3], args.needle[3:]
        needle = Needle(h, t, radius=args.needle_radius, mu=args.needle_mu, tip_length=args.needle_tip)
    plan = plan_carm(
        cts,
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
        labels=args.labels,
        image_format=args.image_format,
        physics=physics or None,
        needle=needle,
        masks=not args.no_masks,
    )
    out = Path(args.output)
    log = lambda m: print(m, file=sys.stderr)  # noqa: E731
    if args.scheduler == "local":
        with _local_cluster(args.workers) as address:
            summary = build(plan, out, scheduler=address, progress=not args.quiet, log=log)
    else:
        summary = build(
            plan,
            out,
            workers=args.workers,
            scheduler=args.scheduler,
            scheduler_timeout=args.scheduler_timeout,
            progress=not args.quiet,
            log=log,
        )
    if summary["state"] == "complete":
        print(f"{out}: carm dataset already complete ({args.views} views); nothing to do")
    else:
        verb = "resumed and finished" if summary["state"] == "resumed" else "built"
        print(
            f"{verb} carm dataset in {out}: {args.views} views, {summary['files']} files written in "
            f"{summary['seconds']:.1f} s ({summary['images_per_s']:.2f} views/s)"
        )
    return 0

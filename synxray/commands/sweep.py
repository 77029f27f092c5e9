"""``synxray sweep``: every view of an angle grid, the volume loaded and uploaded once.

The thesis's C-arm demo grid is ``--x -120 120 5 --y -30 30 5``: 49 x 13 =
637 views (stops are inclusive).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from synxray.commands import UsageError
from synxray.commands._ct import add_input_args, add_projector_args, load_input, make_projector


def add_parser(sub) -> None:
    s = sub.add_parser("sweep", help="render every view of an angle grid (one file per view) into a folder")
    add_input_args(s)
    s.add_argument("-o", "--output", required=True, help="output folder")
    s.add_argument(
        "--x",
        nargs=3,
        type=float,
        required=True,
        metavar=("START", "STOP", "STEP"),
        help="tx grid in degrees, stop inclusive (C-arm orbit; thesis -120 120 5)",
    )
    s.add_argument(
        "--y",
        nargs=3,
        type=float,
        required=True,
        metavar=("START", "STOP", "STEP"),
        help="ty grid in degrees, stop inclusive (tilt; thesis -30 30 5)",
    )
    s.add_argument(
        "--format", default="png", choices=("png", "tif", "npy"), help="file type per view (default png, 8-bit)"
    )
    s.add_argument("--block", type=int, default=16, help="views rendered per Projector.sweep call (default 16)")
    add_projector_args(s, splat="bilinear")  # nearest leaves dot holes at tx = +-90, ty != 0
    s.set_defaults(func=run)


def grid(start: float, stop: float, step: float, name: str) -> list:
    """``start, start + step, ...`` up to and including ``stop`` (within 1e-9 of a step)."""
    from synxray.carm.geometry import MAX_DEG

    if not all(math.isfinite(v) for v in (start, stop, step)):
        raise UsageError(f"--{name} START STOP STEP must be finite numbers")
    if max(abs(start), abs(stop), abs(step)) > MAX_DEG:
        raise UsageError(
            f"--{name} {start:g} {stop:g} {step:g}: angles must be at most {MAX_DEG:g} degrees in "
            "magnitude (the same bound as a geometry's)"
        )
    if step == 0 or (stop - start) * step < 0:
        raise UsageError(f"--{name} {start:g} {stop:g} {step:g}: STEP must be non-zero and point from START to STOP")
    count = (stop - start) / step + 1  # a float: --x 0 10 1e-300 gives 1e301, compared before int()
    if not count <= MAX_ANGLES:
        raise UsageError(
            f"--{name} {start:g} {stop:g} {step:g} gives {count:.6g} angles, more than {MAX_ANGLES}; use a larger STEP"
        )
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    return [round(start + i * step, 9) for i in range(count)]


#: Most angles along one axis of a sweep grid, and most views in the whole grid (the thesis grid has 637).
MAX_ANGLES = 100000
MAX_VIEWS = 1000000


def _tag(a: float) -> str:
    return f"{a:+06.1f}" if abs(a * 10 - round(a * 10)) < 1e-6 else f"{a:+.6g}"


def run(args) -> int:
    from synxray._shared.atomic import deferred_interrupt, sync_files, write_text
    from synxray._shared.images import save_image
    from synxray._shared.memory import check_memory
    from synxray._shared.progress import Progress

    xs, ys = grid(*args.x, "x"), grid(*args.y, "y")
    if len(xs) * len(ys) > MAX_VIEWS:
        raise UsageError(
            f"--x and --y give {len(xs)} x {len(ys)} = {len(xs) * len(ys)} views, more than {MAX_VIEWS}; "
            "use larger steps or split the sweep"
        )
    angles = [(tx, ty) for tx in xs for ty in ys]
    names = [f"view_x{_tag(tx)}_y{_tag(ty)}.{args.format}" for tx, ty in angles]
    if len(set(names)) != len(names):
        raise UsageError("the angle grid repeats file names; use steps of at least 1e-6 degrees")
    if args.block < 1:
        raise UsageError(f"--block must be at least 1, got {args.block}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; pass a folder path to -o")
    vol = load_input(args)

    def check_block(h, w):  # each block is a float32 stack on the device and its host copy
        check_memory(
            8.0 * min(args.block, len(angles)) * h * w,
            f"--block {args.block} views of {h} rows x {w} columns",
            "use a smaller --block",
        )

    if not getattr(args, "geometry", None):  # the detector is known before the projector is built
        check_block(*(tuple(args.detector) if args.detector is not None else vol.shape[1:]))
    proj = make_projector(vol, args)
    h, w = proj.detector_shape
    check_block(h, w)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(
            f"cannot create the output folder {out}: {exc.strerror or exc}; choose a writable path"
        ) from None
    rows = []

    def index():  # angles.csv lists exactly the views on disk, so an interrupted sweep is consistent
        write_text(out / "angles.csv", "file,tx_deg,ty_deg\n" + "".join(rows))

    with Progress(len(angles), "sweep", "view", file=sys.stderr) as bar:  # a line every 2 s off a terminal
        for b in range(0, len(angles), args.block):
            views = proj.sweep(angles[b : b + args.block]).cpu().numpy()
            with deferred_interrupt():  # a Ctrl-C lands between blocks, never between a view and its row
                for v, img in enumerate(views):
                    save_image(out / names[b + v], img, invert=args.invert, durable=False)
                sync_files([out / names[b + v] for v in range(len(views))])  # one flush per block
                for v in range(len(views)):
                    tx, ty = angles[b + v]
                    rows.append(f"{names[b + v]},{tx:g},{ty:g}\n")
                index()
            bar.update(len(views))
    print(
        f"wrote {len(angles)} views ({len(xs)} x {len(ys)}, {h} rows x {w} columns, {args.format}) and "
        f"angles.csv to {out} "
        f"[view {args.view}, backend {proj.backend}, device {proj.device}]"
    )
    return 0

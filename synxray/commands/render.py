"""``synxray render``: one synthetic X-ray of a CT volume, written as PNG, TIFF or NumPy."""

from __future__ import annotations

import math

from synxray.commands import UsageError
from synxray.commands._ct import add_input_args, add_projector_args, load_input, make_projector


def add_parser(sub) -> None:
    r = sub.add_parser("render", help="render one view of a CT volume to .png (8-bit), .tif or .npy (float32)")
    add_input_args(r)
    r.add_argument(
        "-o",
        "--output",
        required=True,
        help="output image: .png (8-bit clip(I, 0, 255)), .tif/.tiff or .npy (float32 I)",
    )
    r.add_argument(
        "--angles",
        nargs=2,
        type=float,
        default=None,
        metavar=("TX", "TY"),
        help="degrees about the row axis (C-arm orbit) and the column axis (tilt); default 0 0, "
        "or the pose saved in the --geometry file",
    )
    add_projector_args(r)
    r.set_defaults(func=run)


def run(args) -> int:
    from synxray._shared.images import check_output_path, save_image

    out = check_output_path(args.output)  # fail before loading anything
    if args.angles is not None:
        from synxray.carm.geometry import MAX_DEG

        if not all(math.isfinite(a) and abs(a) <= MAX_DEG for a in args.angles):
            tx, ty = args.angles
            raise UsageError(
                f"--angles {tx:g} {ty:g}: angles must be finite and at most {MAX_DEG:g} degrees in magnitude "
                "(the same bound as sweep's and a geometry's)"
            )
    vol = load_input(args)
    proj = make_projector(vol, args)
    if args.angles is not None:
        angles = tuple(args.angles)
        img = proj.render(angles)
    elif getattr(proj, "geometry", None) is not None:  # the file's own pose, in-plane rotation included
        g = proj.geometry
        angles = (g.primary, g.secondary)
        img = proj.render_pose()
    else:
        angles = (0.0, 0.0)
        img = proj.render(angles)
    save_image(out, img, invert=args.invert)
    h, w = proj.detector_shape
    n, vh, vw = vol.shape
    print(
        f"wrote {out} ({h} rows x {w} columns, view {args.view}, angles {angles[0]:g} {angles[1]:g}; "
        f"volume {n} slices x {vh} rows x {vw} columns; backend {proj.backend}, device {proj.device})"
    )
    return 0

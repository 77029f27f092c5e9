"""``synxray demo``: a contact sheet of the embedded head phantom."""

from __future__ import annotations

from pathlib import Path

from synxray.commands import UsageError


def add_parser(sub) -> None:
    d = sub.add_parser("demo", help="render a contact sheet of the embedded head phantom")
    d.add_argument("-o", "--output", required=True, help="output folder")
    d.add_argument("--size", type=int, default=128, help="phantom size in voxels per axis (default 128)")
    d.add_argument(
        "--thesis",
        action="store_true",
        help="the thesis look: the binary phantom and the nearest splat (shows moire rings; default: "
        "partial-volume edges and the bilinear splat)",
    )
    d.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    d.add_argument(
        "--backend",
        default="auto",
        choices=("auto", "warp", "numba"),
        help="default auto: Warp on CUDA, else the faster CPU backend",
    )
    d.set_defaults(func=run)


def run(args) -> int:
    from synxray._shared.progress import Progress, stage

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; pass a folder path to -o")
    if not 8 <= args.size <= 1024:
        raise UsageError(f"--size {args.size} is out of range; use 8..1024")
    stage("starting (importing torch and the kernels)")
    from synxray.ct import phantom
    from synxray.parallel.demo import DEMO_ANGLES, render_contact_sheet, write_contact_sheet

    stage("building the head phantom")
    vol = phantom.head_phantom(args.size) if args.thesis else phantom.smooth_phantom(args.size)
    stage("compiling the projector (first run only)")
    with Progress(len(DEMO_ANGLES), "synxray demo", "view") as bar:
        res = render_contact_sheet(
            vol,
            splat="nearest" if args.thesis else "bilinear",
            device=args.device,
            backend=args.backend,
            on_view=bar.update,
        )
    write_contact_sheet(res, out)
    (n, h, w), (sh, sw) = res.views.shape, res.sheet.shape
    print(
        f"wrote {n} views and contact_sheet.png ({sh // h} x {sw // w} views of {h} rows x {w} columns) "
        f"to {out} "
        f"[{'thesis look: binary phantom, nearest splat' if args.thesis else 'smooth phantom, bilinear splat'}; "
        f"backend {res.backend}, device {res.device}]"
    )
    return 0

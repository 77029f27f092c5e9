"""``synxray demo``: a contact sheet of the embedded head phantom."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synxray.commands import UsageError, save_png_atomic

#: Largest side of the fine phantom that the smooth one is averaged from (512^3 uint8: 134 MB).
_FINE_MAX = 512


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


def smooth_phantom(size: int) -> np.ndarray:
    """The head phantom with partial-volume edges, uint8 ``[size, size, size]``.

    Each voxel is the mean of the ``f^3`` voxels of ``head_phantom(f * size)`` it covers
    (``f = 512 // size``, at most 4, at least 1), so an ellipsoid edge takes in-between gray
    values instead of a one-voxel staircase.  The staircase's integer chord lengths are what
    draws the concentric moire rings in every view of the binary phantom.
    """
    from synxray.ct.phantom import head_phantom

    f = max(1, min(4, _FINE_MAX // size))
    if f == 1:
        return head_phantom(size)
    fine = head_phantom(size * f)
    acc = fine.reshape(size, f, size, f, size, f).sum(axis=(1, 3, 5), dtype=np.uint32)
    return ((acc + f**3 // 2) // f**3).astype(np.uint8)  # rounded mean


def run(args) -> int:
    from synxray._shared.progress import Progress, stage

    stage("starting (importing torch and the kernels)")
    from synxray.parallel.projector import Projector

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; pass a folder path to -o")
    if not 8 <= args.size <= 1024:
        raise UsageError(f"--size {args.size} is out of range; use 8..1024")
    stage("building the head phantom")
    if args.thesis:
        from synxray.ct.phantom import head_phantom

        vol = head_phantom(args.size)
    else:
        vol = smooth_phantom(args.size)
    splat = "nearest" if args.thesis else "bilinear"
    stage("compiling the projector (first run only)")
    proj = Projector(vol, device=args.device, backend=args.backend, splat=splat)
    angles = [(tx, ty) for ty in (-30.0, 0.0, 30.0) for tx in (-60.0, -30.0, 0.0, 30.0, 60.0)]
    views = []
    with Progress(len(angles), "synxray demo", "view") as bar:
        for a in angles:  # one view per call: the bar moves every view
            views.append(proj.sweep([a]).cpu().numpy()[0])
            bar.update()
    img8 = np.clip(np.stack(views), 0, 255).astype(np.uint8)
    rows, cols = 3, 5
    h, w = img8.shape[1:]
    sheet = np.zeros((rows * h, cols * w), dtype=np.uint8)
    for v, (tx, ty) in enumerate(angles):
        r, c = divmod(v, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = img8[v]
        save_png_atomic(out / f"view_x{tx:+06.1f}_y{ty:+06.1f}.png", img8[v])
    save_png_atomic(out / "contact_sheet.png", sheet)
    print(
        f"wrote {len(angles)} views and contact_sheet.png ({rows} x {cols} views of {h} rows x {w} columns) "
        f"to {out} "
        f"[{'thesis look: binary phantom, nearest splat' if args.thesis else 'smooth phantom, bilinear splat'}; "
        f"backend {proj.backend}, device {proj.device}]"
    )
    return 0

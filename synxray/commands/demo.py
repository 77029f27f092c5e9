"""``synxray demo``: a contact sheet of the embedded head phantom."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synxray.commands import UsageError, save_png_atomic


def add_parser(sub) -> None:
    d = sub.add_parser("demo", help="render a contact sheet of the embedded head phantom")
    d.add_argument("-o", "--output", required=True, help="output folder")
    d.add_argument("--size", type=int, default=128, help="phantom size in voxels per axis (default 128)")
    d.add_argument("--device", default=None, help="Warp device, e.g. cpu or cuda:0 (default: best present)")
    d.add_argument("--backend", default="auto", help="auto, warp or numba (default auto: Warp on CUDA, else the faster CPU backend)")
    d.set_defaults(func=run)


def run(args) -> int:
    import synxray

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UsageError(f"output {out} exists and is not a folder; pass a folder path to -o")
    vol = synxray.head_phantom(args.size)
    proj = synxray.Projector(vol, device=args.device, backend=args.backend)
    angles = [(tx, ty) for ty in (-30.0, 0.0, 30.0) for tx in (-60.0, -30.0, 0.0, 30.0, 60.0)]
    img8 = np.clip(proj.sweep(angles).cpu().numpy(), 0, 255).astype(np.uint8)
    rows, cols = 3, 5
    h, w = img8.shape[1:]
    sheet = np.zeros((rows * h, cols * w), dtype=np.uint8)
    for v, (tx, ty) in enumerate(angles):
        r, c = divmod(v, cols)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = img8[v]
        save_png_atomic(out / f"view_x{tx:+06.1f}_y{ty:+06.1f}.png", img8[v])
    save_png_atomic(out / "contact_sheet.png", sheet)
    print(f"wrote {len(angles)} views and contact_sheet.png ({rows} x {cols} views of {h} rows x {w} columns) "
          f"to {out} "
          f"[backend {proj.backend}, device {proj.device}]")
    return 0

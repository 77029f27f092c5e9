"""The thesis's extreme views (its Figure 6-2): a sagittal series seen laterally, coronally and axially.

Run::

    python bench/extreme_views.py [--size 256] [--backend warp] [--out bench/extreme_views.png]

The embedded head phantom is laid out like a sagittal series (axis 0 left to
right, axis 1 superior to inferior, axis 2 anterior to posterior).  With
``M = Rx(tx) @ Ry(ty)`` and rays along z' (SPEC 2), the ray direction in
volume coordinates ``(x, y, z)`` = (row, column, slice) is row 2 of ``M``:

* ``(0, 0)``: rays along z = axis 0 (left-right): **lateral** view, image rows
  = x (superior-inferior), columns = y (anterior-posterior);
* ``(90, 0)``: ``Rx(90)`` gives ``z' = y``: rays along axis 2 (anterior-
  posterior): **coronal** view, rows = x (superior-inferior), columns
  ``y' = -z`` (left-right mirrored: the patient's left on the image left);
* ``(0, 90)``: ``Ry(90)`` gives ``z' = -x``: rays along axis 1 (superior-
  inferior): **axial** view, rows ``x' = z`` (right to left), columns = y
  (anterior-posterior);
* ``(88, 3)`` is added as a near-extreme oblique view, where nearest-bin
  aliasing (the voxel count per bin changing along the image) would show.

Each mode is one row of the figure (nearest = thesis, bilinear, supersample
2), and a last row shows ``|bilinear - nearest|`` amplified x8 so that any
artefact of either stands out.  Images are ``clip(I, 0, 255)``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

import synxray

VIEWS = (
    ((0.0, 0.0), "(0, 0) lateral"),
    ((90.0, 0.0), "(90, 0) coronal"),
    ((0.0, 90.0), "(0, 90) axial"),
    ((88.0, 3.0), "(88, 3) near-coronal"),
)
MODES = (
    ("nearest", dict(splat="nearest")),
    ("bilinear", dict(splat="bilinear")),
    ("supersample 2", dict(supersample=2)),
)
DIFF_GAIN = 8.0


def render_grid(size: int = 256, backend: str = "warp"):
    """Images per (mode, view), float32 (H, W), and the render time of each."""
    vol = synxray.head_phantom(size)
    images, times = {}, {}
    for mname, mode in MODES:
        proj = synxray.Projector(vol, backend=backend, device="cpu", cache_counts=False, **mode)
        for angles, vname in VIEWS:
            t0 = time.perf_counter()
            images[mname, vname] = proj.render(angles).cpu().numpy()
            times[mname, vname] = time.perf_counter() - t0
    return images, times


def compose(images, size: int) -> Image.Image:
    """One labelled PNG: a row per mode plus the amplified difference row, a column per view."""
    pad, top, left = 6, 22, 110
    rows = [m for m, _ in MODES] + [f"|bil - near| x{DIFF_GAIN:g}"]
    W = left + len(VIEWS) * (size + pad)
    H = top + len(rows) * (size + pad)
    canvas = Image.new("L", (W, H), 255)
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default()
    for c, (_, vname) in enumerate(VIEWS):
        draw.text((left + c * (size + pad) + 4, 4), vname, fill=0, font=font)
    for r, rname in enumerate(rows):
        y = top + r * (size + pad)
        draw.text((4, y + size // 2 - 6), rname, fill=0, font=font)
        for c, (_, vname) in enumerate(VIEWS):
            if r < len(MODES):
                img = np.clip(images[rname, vname], 0, 255)
            else:
                a = np.clip(images["bilinear", vname], 0, 255)
                b = np.clip(images["nearest", vname], 0, 255)
                img = np.clip(np.abs(a - b) * DIFF_GAIN, 0, 255)
            tile = Image.fromarray(np.rint(img).astype(np.uint8), mode="L")
            if tile.size != (size, size):
                tile = tile.resize((size, size), Image.NEAREST)
            canvas.paste(tile, (left + c * (size + pad), y))
    return canvas


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--backend", default="warp", choices=synxray.BACKENDS)
    ap.add_argument("--out", default=str(Path(__file__).with_name("extreme_views.png")))
    args = ap.parse_args(argv)
    images, times = render_grid(args.size, args.backend)
    compose(images, args.size).save(args.out)
    print(f"wrote {args.out}")
    for _, vname in VIEWS:
        a, b = images["bilinear", vname], images["nearest", vname]
        s2 = images["supersample 2", vname]
        print(
            f"{vname:22s} max|bil-near| {np.abs(a - b).max():8.4f}  max|ss2-near| {np.abs(s2 - b).max():8.4f}  "
            f"nonfinite {int((~np.isfinite(a)).sum() + (~np.isfinite(b)).sum() + (~np.isfinite(s2)).sum())}"
        )
    return images


if __name__ == "__main__":
    main()

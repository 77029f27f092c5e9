"""Small PNG line plots and image panels drawn with PIL (no matplotlib dependency)."""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

__all__ = ["line_plot", "panel", "magnitude_spectrum", "save_png"]

_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207))


def save_png(path, img: Image.Image) -> None:
    """Atomic PNG write through :mod:`synxray._shared.atomic` (encoded first, fsync, rename; mode from the umask)."""
    import io

    from synxray._shared.atomic import write_bytes

    buf = io.BytesIO()
    img.save(buf, format="PNG")
    write_bytes(path, buf.getvalue())


def _axes(draw, box, title, xr, yr, logy):
    x0, y0, x1, y1 = box
    draw.rectangle(box, outline=(0, 0, 0))
    draw.text((x0 + 4, y0 - 14), title, fill=(0, 0, 0))
    fmt = (lambda v: f"{10**v:.3g}") if logy else (lambda v: f"{v:.3g}")
    for i in range(5):
        yv = yr[0] + (yr[1] - yr[0]) * i / 4
        yy = y1 - (y1 - y0) * i / 4
        draw.line((x0 - 3, yy, x0, yy), fill=(0, 0, 0))
        draw.text((x0 - 56, yy - 6), fmt(yv), fill=(0, 0, 0))
    for i in range(5):
        xv = xr[0] + (xr[1] - xr[0]) * i / 4
        xx = x0 + (x1 - x0) * i / 4
        draw.line((xx, y1, xx, y1 + 3), fill=(0, 0, 0))
        draw.text((xx - 10, y1 + 5), f"{xv:.4g}", fill=(0, 0, 0))


def line_plot(path, panels, width: int = 900, height: int = 330) -> None:
    """Side-by-side line charts as one PNG.

    Parameters
    ----------
    panels : list of (title, {label: (xs, ys)}, logy)
        One chart each; series drawn in colour with a legend.
    """
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    pw = width // max(1, len(panels))
    for p, (title, series, logy) in enumerate(panels):
        box = (p * pw + 60, 25, (p + 1) * pw - 15, height - 30)
        pts = {
            k: [
                (float(x), float(y))
                for x, y in zip(*v)
                if y is not None and math.isfinite(float(y)) and (not logy or y > 0)
            ]
            for k, v in series.items()
        }
        allp = [q for v in pts.values() for q in v]
        if not allp:
            _axes(draw, box, title + " (no data)", (0, 1), (0, 1), False)
            continue
        tf = (lambda y: math.log10(y)) if logy else (lambda y: y)
        xs, ys = [q[0] for q in allp], [tf(q[1]) for q in allp]
        xr = (min(xs), max(xs) if max(xs) > min(xs) else min(xs) + 1)
        yr = (min(ys), max(ys) if max(ys) > min(ys) else min(ys) + 1)
        _axes(draw, box, title, xr, yr, logy)
        x0, y0, x1, y1 = box
        for c, (label, v) in enumerate(pts.items()):
            col = _COLOURS[c % len(_COLOURS)]
            xy = [
                (x0 + (x - xr[0]) / (xr[1] - xr[0]) * (x1 - x0), y1 - (tf(y) - yr[0]) / (yr[1] - yr[0]) * (y1 - y0))
                for x, y in v
            ]
            if len(xy) > 1:
                draw.line(xy, fill=col, width=2)
            for q in xy if len(xy) < 40 else ():
                draw.ellipse((q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2), fill=col)
            draw.text((x1 - 120, y0 + 5 + 12 * c), label, fill=col)
    save_png(path, img)


def magnitude_spectrum(img8: np.ndarray) -> np.ndarray:
    """Centred log-magnitude spectrum ``log(1 + |fftshift(fft2(img))|)`` scaled to uint8 (H, W)."""
    m = np.log1p(np.abs(np.fft.fftshift(np.fft.fft2(np.asarray(img8, dtype=np.float64)))))
    return np.round(255 * (m - m.min()) / max(m.max() - m.min(), 1e-12)).astype(np.uint8)


def panel(path, rows, gap: int = 4) -> None:
    """A grid of labelled gray images: ``rows`` is a list of rows of ``(label, uint8 (H, W))``."""
    h = max(im.shape[0] for r in rows for _, im in r)
    w = max(im.shape[1] for r in rows for _, im in r)
    ncol = max(len(r) for r in rows)
    img = Image.new("L", (ncol * (w + gap) + gap, len(rows) * (h + gap + 14) + gap), 255)
    draw = ImageDraw.Draw(img)
    for i, r in enumerate(rows):
        for j, (label, im) in enumerate(r):
            x, y = gap + j * (w + gap), gap + i * (h + gap + 14)
            draw.text((x, y), str(label), fill=0)
            img.paste(Image.fromarray(np.asarray(im, dtype=np.uint8)), (x, y + 14))
    save_png(path, img)

"""The demo contact sheet: parallel views of a volume at fixed angles, tiled on one image.

:data:`DEMO_ANGLES` are 15 poses ``(tx, ty)`` in degrees, ``ty`` in -30, 0, 30 (one row each)
and ``tx`` in -60 .. 60 by 30 (one column each).  :func:`render_contact_sheet` renders them with
:class:`synxray.parallel.Projector`; :func:`write_contact_sheet` writes each view and the sheet
as 8-bit PNG files, atomically.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["DEMO_ANGLES", "ContactSheet", "render_contact_sheet", "write_contact_sheet", "view_filename"]

#: Columns of the contact sheet (one per ``tx``); its rows are one per ``ty``.
SHEET_COLUMNS = 5
#: Poses ``(tx, ty)`` in degrees, in sheet order: row by row, left to right.
DEMO_ANGLES = tuple((tx, ty) for ty in (-30.0, 0.0, 30.0) for tx in (-60.0, -30.0, 0.0, 30.0, 60.0))


@dataclass(frozen=True)
class ContactSheet:
    """Views and their tiling.

    Attributes
    ----------
    views : numpy.ndarray, uint8, shape (n, h, w)
        The views ``clip(I, 0, 255)`` (fractions dropped), one per angle.
    angles : tuple of (float, float)
        ``(tx, ty)`` in degrees of each view.
    sheet : numpy.ndarray, uint8, shape (rows * h, columns * w)
        The views tiled row by row; tiles past the last view are 0.
    backend, device : str
        Where the projector ran.
    """

    views: np.ndarray
    angles: tuple
    sheet: np.ndarray
    backend: str
    device: str


def tile(views: np.ndarray, columns: int) -> np.ndarray:
    """``views [n, h, w]`` tiled row by row on a ``ceil(n / columns) x columns`` grid (empty tiles 0)."""
    n, h, w = views.shape
    rows = -(-n // columns)
    sheet = np.zeros((rows * h, columns * w), dtype=views.dtype)
    for v in range(n):
        r, c = divmod(v, columns)
        sheet[r * h : (r + 1) * h, c * w : (c + 1) * w] = views[v]
    return sheet


def render_contact_sheet(
    volume, *, splat: str = "bilinear", device=None, backend: str = "auto", angles=DEMO_ANGLES, on_view=None
) -> ContactSheet:
    """Render ``volume`` at each of ``angles`` with the parallel projector and tile the views.

    Parameters
    ----------
    volume : array-like, shape (n, h, w)
        Gray volume (uint8) or anything :class:`synxray.parallel.Projector` takes.
    splat, device, backend
        As :class:`synxray.parallel.Projector`.
    angles : sequence of (float, float)
        Poses ``(tx, ty)`` in degrees; the sheet has :data:`SHEET_COLUMNS` columns.
    on_view : callable, optional
        Called with no argument after each view (a progress bar's ``update``).
    """
    from synxray.parallel.projector import Projector

    proj = Projector(volume, device=device, backend=backend, splat=splat)
    views = []
    for a in angles:  # one view per call, so on_view reports every view
        views.append(proj.sweep([a]).cpu().numpy()[0])
        if on_view is not None:
            on_view()
    img8 = np.clip(np.stack(views), 0, 255).astype(np.uint8)
    return ContactSheet(img8, tuple(tuple(a) for a in angles), tile(img8, SHEET_COLUMNS), proj.backend, proj.device)


def view_filename(tx: float, ty: float) -> str:
    """File name of the view at ``(tx, ty)`` degrees, e.g. ``view_x-060.0_y+030.0.png``."""
    return f"view_x{tx:+06.1f}_y{ty:+06.1f}.png"


def write_contact_sheet(result: ContactSheet, out) -> list[Path]:
    """Write each view (:func:`view_filename`) and ``contact_sheet.png`` into folder ``out``; returns the paths."""
    from synxray._shared.atomic import write_image

    out = Path(out)
    paths = []
    for img, (tx, ty) in zip(result.views, result.angles):
        paths.append(out / view_filename(tx, ty))
        write_image(paths[-1], img, "PNG")
    paths.append(out / "contact_sheet.png")
    write_image(paths[-1], result.sheet, "PNG")
    return paths

"""Voxel-driven splatting for the C-arm: per-axis projection tables, footprints, and the supersampling rule."""

from __future__ import annotations

import math

import numpy as np

from synxray.carm.geometry import Geometry

__all__ = ["axis_tables", "line_extents", "auto_supersample", "SPLATS"]


def axis_tables(P: np.ndarray, shape, supersample=(1, 1, 1)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis float64 terms of the projective map, one row per (sub-)voxel position.

    ``P @ (i, j, k, 1) = (T0[I] + T1[J]) + T2[K]`` where ``I`` runs over the
    ``n * s0`` sub-voxel centres of axis 0 (``i = (I + 0.5) / s0 - 0.5``) and
    likewise ``J``, ``K``; the constant column is folded into ``T0``.  Every
    backend sums the three terms in this order, so nearest bins agree exactly
    between them.

    Returns
    -------
    T0, T1, T2 : ndarray, float64, shapes (n s0, 3), (h s1, 3), (w s2, 3)
    """
    P = np.asarray(P, dtype=np.float64)
    out = []
    for ax in range(3):
        s = int(supersample[ax])
        idx = (np.arange(shape[ax] * s, dtype=np.float64) + 0.5) / s - 0.5
        t = idx[:, None] * P[:, ax][None, :]
        if ax == 0:
            t = t + P[:, 3][None, :]
        out.append(np.ascontiguousarray(t))
    return tuple(out)


def line_extents(nonzero: np.ndarray) -> np.ndarray:
    """First and one-past-last nonzero column of every (slice, row) line, int32 (n * h, 2).

    Lines without a nonzero voxel get ``(0, 0)``; the attenuation kernels
    skip the air around the body with it.
    """
    nz = np.asarray(nonzero, dtype=bool)
    n, h, w = nz.shape
    flat = nz.reshape(n * h, w)
    anyv = flat.any(axis=1)
    first = np.where(anyv, flat.argmax(axis=1), 0)
    last = np.where(anyv, w - flat[:, ::-1].argmax(axis=1), 0)
    return np.ascontiguousarray(np.stack([first, last], axis=1).astype(np.int32))


#: Accepted values of ``splat`` (kernel mode numbers 0, 1, 2).
SPLATS = ("nearest", "bilinear", "area")
#: Largest projected sub-voxel (pixels) each splat takes without gaps or beating: ``auto_supersample``'s bound.
_FOOTPRINT_LIMIT = {"nearest": 1.0, "bilinear": 1.0, "area": 4.0}


def max_magnification(geometry: Geometry, shape, spacing) -> float:
    """Largest magnification ``sdd / d`` over the volume box (its corner nearest the source); 1 for parallel.

    A box reaching behind the source (``d <= 0`` at a corner) gives ``inf``.
    """
    if geometry.projection != "cone":
        return 1.0
    P = geometry.matrix(shape, spacing)
    corners = np.array(
        [[a, b, c, 1.0] for a in (-0.5, shape[0] - 0.5) for b in (-0.5, shape[1] - 0.5) for c in (-0.5, shape[2] - 0.5)]
    )
    d = float((corners @ P[2]).min())
    return geometry.sdd / d if d > 0 else math.inf


def auto_supersample(geometry: Geometry, spacing, shape=None, splat="area") -> tuple[int, int, int]:
    """Smallest per-axis split keeping every sub-voxel's projection under the splat's limit at every depth.

    The bound is the sub-voxel's extent times the largest magnification over
    the volume (:func:`max_magnification`; the isocentre's ``sdd / sid`` when
    ``shape`` is None) over the smaller pixel pitch, for any orientation (each
    axis on its own, a conservative rule).  The limit is 4 pixels for
    ``area`` (the widest footprint box its kernels spread, so a voxel up to
    4 pixels wide needs no split) and 1 pixel for ``nearest`` and
    ``bilinear``.  Capped at 8 per axis.
    """
    m = geometry.magnification if shape is None else max_magnification(geometry, shape, spacing)
    limit = min(geometry.pixel_pitch) * _FOOTPRINT_LIMIT[splat]
    return tuple(int(min(8, max(1, math.ceil(s * m / limit - 1e-9)))) if math.isfinite(m) else 8 for s in spacing)


def _check_supersample(s, geometry, spacing, shape=None, splat="area") -> tuple[int, int, int]:
    if isinstance(s, str):
        if s != "auto":
            raise ValueError(f"supersample must be an int >= 1, three ints or 'auto', got {s!r}")
        return auto_supersample(geometry, spacing, shape, splat)
    if isinstance(s, (int, np.integer)) and not isinstance(s, bool):
        s = (s, s, s)
    try:
        t = tuple(s)
    except TypeError:
        raise TypeError(f"supersample must be an int >= 1, three ints or 'auto', got {s!r}") from None
    if len(t) != 3 or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 16 for v in t):
        raise ValueError(f"supersample must be an int in 1..16 or three of them, got {s!r}")
    return tuple(int(v) for v in t)

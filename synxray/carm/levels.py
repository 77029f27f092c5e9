"""Level of detail for the C-arm: a volume pyramid made by 2 x 2 x 2 reduction, and the rule that picks a level.

What a level holds (the quantity each model sums)
-------------------------------------------------
``attenuation``
    Mean ``mu`` (1/mm) of the 2 x 2 x 2 fine voxels of each coarse cell.  The
    line integral of the trilinear coarse volume is then the integral of a
    box-smoothed ``mu``: exact for a ``mu`` constant over each cell, and off by
    the variation inside the cell otherwise (the table in ``bench/RESULTS.md``).
``physics``
    Mean HU of the fine voxels (the physics projector consumes HU: it maps HU
    to a material and a density per voxel, :mod:`synxray.kernels.material_warp`).
    A per-material mean is not kept: mean HU of a cell that mixes bone and lung
    becomes soft tissue of mean density, a partial-volume effect of the same
    size as a CT scanner's own at that voxel size.
``lut``
    Per coarse cell the sum ``S`` of the fine voxels' LUT weights ``w(g)``
    (after ``air_hu`` / ``body``) and their count ``C``, both float32.  A coarse
    view splats ``S`` and ``C`` with the same footprint weights, so
    ``lam * S / D`` stays the (footprint-weighted) mean of ``w`` over the same
    fine voxels that the native view averages, and ``D`` (the counts) costs
    ``1 / 8**L`` of the native count pass: the counts of a new pose are
    computed at the level in use (the live view's cold-count cost).

Odd sizes
---------
``attenuation`` / ``physics``: an odd axis is padded by its edge voxel before
the pair reduction (the last cell repeats the last slice), so every level is a
regular lattice of ``ceil(n / 2**L)`` cells whose box runs up to ``2**L - 1``
fine voxels past the native box on such an axis.  Nothing is integrated there:
the ray projector of a level clips its rays to the native box, ``[0, n /
2**L]`` per axis in the level's voxel-edge space
(:class:`synxray.carm.rays.RayProjector` ``clip``; a ray crossing that face
may take one sample, half a cell of path, beyond it), and the attenuation
splat weighs a partial cell by the part of it inside the native box (its mass
is its mean times that volume); without the clip, rays grazing the padded
face would see tissue where native sees air.  ``physics`` levels are not
clipped yet.
``lut``: an odd axis is padded with empty voxels (weight 0, count 0): a
partial cell holds the sum and the count of the fine voxels it has, and is
splatted at the lattice position (its centroid lies up to half a fine voxel
away; one boundary slice per odd axis).  Level ``L`` is made from level
``L - 1`` by the same rule, never from level 0 directly.

Frame of a level
----------------
Spacing doubles per level.  Coarse voxel ``[I, J, K]`` of level ``L`` is the
centroid of fine voxels ``[2^L I .. 2^L I + 2^L - 1]`` per axis, so in the CT
frame (mm, origin at the centre of fine voxel ``[0, 0, 0]``,
:mod:`synxray.carm.geometry`) it sits at ``offset_L + (I, J, K) * spacing_L``
with ``offset_L = (2^L - 1) / 2 * spacing_0``.  A geometry is rendered at a
level through the same isocentre, written in the level's frame
(:func:`level_geometry`): the detector, its pixels and the pixel definition of
:mod:`synxray.carm.geometry` do not change.

Memory
------
Built lazily, once per resident projector, the first time a level is asked
for; level ``L`` has about ``N / 8**L`` cells for ``N`` fine voxels, all levels
together under ``N / 7``.  ``attenuation`` / ``physics``: one float32 per cell
(under ``4 N / 7`` bytes), plus the level's projector (the ray projector keeps
a second float32 copy on its device; the physics projector its material
volume); ``lut``: two float32 per cell (under ``8 N / 7`` bytes) plus their
cropped device copies.  On the chest CT at native 512 x 479 x 512 (126 M
voxels) that is at most 72 MB (``mu``) or 144 MB (``lut``) for every level.

Level choice
------------
``lod=0`` (the default of ``render``, ``render_carm``, ``sweep`` and
``synxray carm``) is the native volume; ``lod=L`` an explicit level.
``lod="auto"`` (:func:`auto_level`) picks the coarsest level whose voxel (its
largest edge) stays at or below :data:`LOD_FRACTION` of the pixel footprint at
the isocentre, ``min(pitch) * sid / sdd`` (cone) or ``min(pitch)``
(parallel); the ray step (half the smallest spacing of the level) scales with
it.  It is faster and less accurate: 0.24-4.4 % off the float64 integrator on
the chest CT where it picks level 1-2 (pitch 4.5 mm and up), against
0.0006-0.004 % for level 0 (bench/RESULTS.md).  Previews
(:meth:`synxray.carm.projector.CarmProjector.preview`) start their ladder at
this level.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "LOD_FRACTION",
    "MIN_CELLS",
    "check_lod",
    "auto_level",
    "max_level",
    "level_shape",
    "level_spacing",
    "level_offset",
    "level_geometry",
    "reduce_mean",
    "reduce_sum_count",
]

#: ``lod="auto"``: the largest voxel edge of the chosen level is at most this fraction of the pixel footprint
#: at the isocentre (bench/RESULTS.md, "Level of detail": at 1/2 the attenuation line integral of the chest CT
#: stays within the error the native ray kernel has against the float64 reference).
LOD_FRACTION = 0.5
#: A level is offered only while every axis keeps at least this many cells.
MIN_CELLS = 8


def level_shape(shape, level: int) -> tuple[int, int, int]:
    """Cells per axis of ``level`` (each halving rounds up)."""
    s = [int(v) for v in shape]
    for _ in range(int(level)):
        s = [(v + 1) // 2 for v in s]
    return tuple(s)


def level_spacing(spacing, level: int) -> tuple[float, float, float]:
    """mm per cell of ``level``: ``spacing * 2**level``."""
    return tuple(float(s) * 2.0 ** int(level) for s in spacing)


def level_offset(spacing, level: int) -> np.ndarray:
    """CT-frame position (mm) of cell ``[0, 0, 0]`` of ``level``: ``(2**level - 1) / 2 * spacing``, float64 (3,)."""
    return (2.0 ** int(level) - 1.0) * 0.5 * np.asarray(spacing, dtype=np.float64)


def max_level(shape) -> int:
    """The coarsest level whose every axis keeps at least :data:`MIN_CELLS` cells (0 for a small volume)."""
    L = 0
    while min(level_shape(shape, L + 1)) >= MIN_CELLS and max(level_shape(shape, L)) > 1:
        L += 1
    return L


def footprint_mm(geometry) -> float:
    """A pixel's footprint at the isocentre, mm: ``min(pitch) * sid / sdd`` (cone), ``min(pitch)`` (parallel)."""
    p = min(geometry.pixel_pitch)
    return float(p * geometry.sid / geometry.sdd) if geometry.projection == "cone" else float(p)


def auto_level(geometry, shape, spacing, fraction: float = LOD_FRACTION) -> int:
    """The coarsest level ``L`` with ``max(spacing) * 2**L <= fraction * footprint`` (module docstring), capped
    at :func:`max_level`; 0 when even the native voxel is larger."""
    room = fraction * footprint_mm(geometry) / max(float(s) for s in spacing)
    L = int(math.floor(math.log2(room) + 1e-9)) if room >= 1.0 else 0
    return max(0, min(L, max_level(shape)))


def check_lod(lod, shape=None):
    """Validate ``lod``: ``"auto"`` or an int level ``0 .. max_level(shape)``; ValueError with one line otherwise."""
    if isinstance(lod, str):
        if lod != "auto":
            raise ValueError(f"lod must be 'auto' or an int level >= 0 (0 = native), got {lod!r}")
        return lod
    if isinstance(lod, bool) or not isinstance(lod, (int, np.integer)) or lod < 0:
        raise ValueError(f"lod must be 'auto' or an int level >= 0 (0 = native), got {lod!r}")
    if shape is not None and lod > max_level(shape):
        raise ValueError(
            f"lod {int(lod)} is too coarse for a {'x'.join(map(str, shape))} volume; use 0 .. "
            f"{max_level(shape)} (each level keeps at least {MIN_CELLS} cells per axis) or 'auto'"
        )
    return int(lod)


def level_geometry(geometry, shape, spacing, level: int):
    """``geometry`` with its isocentre written in the frame of ``level`` (the same view; module docstring)."""
    if level == 0:
        return geometry
    iso = geometry._iso(shape, spacing) - level_offset(spacing, level)
    return dataclasses.replace(geometry, isocenter=tuple(float(v) for v in iso))


def level_needle(needle, spacing, level: int):
    """A needle's points in the frame of ``level`` (None stays None)."""
    if needle is None or level == 0:
        return needle
    off = level_offset(spacing, level)
    return dataclasses.replace(
        needle,
        hub=tuple(float(v) for v in np.asarray(needle.hub) - off),
        tip=tuple(float(v) for v in np.asarray(needle.tip) - off),
    )


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Fine indices of the two members of each coarse cell along an axis of ``n``; odd ``n`` repeats the last."""
    m = (n + 1) // 2
    a = 2 * np.arange(m)
    return a, np.minimum(a + 1, n - 1)


def reduce_mean(a: np.ndarray) -> np.ndarray:
    """One 2 x 2 x 2 mean reduction, odd axes padded by their edge voxel; float32 (ceil(n/2), ceil(h/2), ceil(w/2)).

    Summed in float64 one pair of slices at a time (memory: two fine slices).
    """
    a = np.asarray(a)
    n, h, w = a.shape
    r0, r1 = _pairs(h)
    c0, c1 = _pairs(w)
    i0, i1 = _pairs(n)
    out = np.empty(((n + 1) // 2, len(r0), len(c0)), dtype=np.float32)
    for I in range(out.shape[0]):
        slab = a[i0[I]].astype(np.float64) + a[i1[I]]
        rows = slab[r0] + slab[r1]
        out[I] = (rows[:, c0] + rows[:, c1]) * 0.125
    return out


def reduce_sum_count(s: np.ndarray, c: np.ndarray | None = None, wtab: np.ndarray | None = None):
    """One 2 x 2 x 2 sum reduction of weights ``S`` and counts ``C``, odd axes padded with empty voxels; float32.

    ``c`` None (and no ``wtab``): only ``S`` is reduced (``C`` returned as None).
    ``wtab`` given: ``s`` is the native uint8 gray volume and its weights are
    ``wtab[s]`` with count 1 per voxel (``c`` unused), so the native weights are
    never stored as floats.  Summed in float64 two fine slices at a time.

    Returns
    -------
    S, C : ndarray, float32 (ceil(n/2), ceil(h/2), ceil(w/2))
    """
    s = np.asarray(s)
    n, h, w = s.shape
    m = ((n + 1) // 2, (h + 1) // 2, (w + 1) // 2)
    S = np.empty(m, dtype=np.float32)
    C = np.empty(m, dtype=np.float32)
    table = None if wtab is None else np.asarray(wtab, dtype=np.float64)

    def cells(slab):
        # (h, w) float64 -> (ceil(h/2), ceil(w/2)) sums, a missing row / column adds nothing
        if h % 2 or w % 2:
            slab = np.pad(slab, ((0, h % 2), (0, w % 2)))
        return slab.reshape(m[1], 2, m[2], 2).sum(axis=(1, 3))

    for I in range(m[0]):
        idx = [2 * I] + ([2 * I + 1] if 2 * I + 1 < n else [])
        if table is not None:
            ws = sum(table[s[i]] for i in idx)
            cs = np.full((h, w), float(len(idx)))
        else:
            ws = sum(s[i].astype(np.float64) for i in idx)
            cs = None if c is None else sum(np.asarray(c[i], dtype=np.float64) for i in idx)
        S[I] = cells(ws)
        if cs is not None:
            C[I] = cells(cs)
    return S, (C if (c is not None or table is not None) else None)

"""The ``lut`` model's counts ``D``: the area splat of the whole volume box, in closed form where that is exact.

``D`` depends on the geometry only (every voxel of the box counts, air
included), so in a live view, where every frame is a new pose, the exact
count pass (one splat of every voxel of the box) is the cost of every
frame.  Conventions: voxel centres at ``index * spacing``
in the CT frame (mm), the box is the voxels' edges ``[-0.5, n - 0.5]`` per
axis; pixels (H, W) as :class:`synxray.carm.Geometry`.

Closed form
    The kernels add ``wscale / d**2`` per sub-voxel, split over pixels by the
    splat with weights summing to 1.  By the derivation in
    :mod:`synxray.carm.projector`, ``sum(f / d**2) * v / pixel_factor`` is
    the line integral of ``f`` for sub-voxels of volume ``v``; with ``f = 1``
    it is the ray's chord through the box, so the continuum value of ``D`` is
    ``wscale * chord * pixel_factor / v`` (:func:`box_counts`).  Inside the
    silhouette it differs from the exact sum by the voxel lattice's beat only
    (0.01 gray RMSE on the chest CT, AP).

The silhouette band
    Within a pixel or so of the box's silhouette the exact sum is the splat's
    blur of the edge and the closed form is sharp; where a face is nearly
    parallel to the rays a pixel there holds hundreds of voxels or none, and
    ``S / D`` there is wrong by any factor.  The splat renderer
    (:mod:`synxray.carm.render_splat`, ``counts="box"``) takes the
    exact sum on the band: the pixels within ``radius`` of a pixel whose ray
    misses the box, where the volume has weight (``S > 0``; elsewhere
    ``I = 0`` whatever ``D``).  Only voxels near the box's surface reach those
    pixels: the box contains ``core + ball(delta)`` for the core inset by
    ``delta``, so the projection of the core stays ``delta`` times the least
    magnification away from the silhouette.  The shell of that thickness is
    cut into tiles, and only the tiles whose projected bounding box (grown by
    the largest footprint) touches a band pixel are splatted exactly.
"""

from __future__ import annotations

import math

import numpy as np

from synxray.carm.geometry import Geometry, pixel_rays
from synxray.kernels.ray_numpy import box_chord

__all__ = [
    "box_chords",
    "box_counts",
    "silhouette_band",
    "shell_tiles",
    "TILE",
    "BAND_RADIUS",
    "MIN_CHORD",
]

#: Shell tiles span at most this many voxels along the box's faces (fewer, larger kernel calls against finer culling).
TILE = 128
#: Pixels around a ray that misses the box whose counts come from the exact splat (1 left a 10 % error in the
#: second pixel of a face seen edge-on, where the chord's ramp starts).
BAND_RADIUS = 2
#: Rays shorter than this many voxels (of the smallest spacing) inside the box count exactly too: near a vertex
#: the lattice's beat is a large part of a short chord's few voxels.
MIN_CHORD = 4.0


def box_chords(geometry: Geometry, shape, spacing) -> np.ndarray:
    """Length (mm) of every pixel's ray inside the voxel box of a ``shape`` volume, float64 (H, W).

    The ray runs from the source through the pixel centre (cone: only in
    front of the source) or along the whole line (parallel); the slab method
    of :func:`synxray.kernels.ray_numpy.box_chord`.
    """
    o, d = pixel_rays(geometry, shape, spacing)
    sp = np.asarray(spacing, dtype=np.float64)
    t0, t1 = box_chord(o, d, -0.5 * sp, (np.asarray(shape, dtype=np.float64) - 0.5) * sp)
    return np.maximum(t1 - t0, 0.0)


def box_counts(geometry: Geometry, shape, spacing, supersample=(1, 1, 1), wscale=1.0, chord=None) -> np.ndarray:
    """Closed-form counts: the continuum area splat of a constant box of ``shape`` voxels, float64 (H, W).

    ``D = wscale * chord * pixel_factor / v`` with ``v`` the sub-voxel volume
    ``prod(spacing) / prod(supersample)`` (module docstring).  A coarse level
    whose cells carry their fine-voxel counts has the same ``D`` with the
    native shape and spacing and the level's split.  ``chord``: the view's
    :func:`box_chords`, when already at hand.
    """
    if chord is None:
        chord = box_chords(geometry, shape, spacing)
    sub = np.asarray(supersample, dtype=np.float64)
    v = float(np.prod(np.asarray(spacing, dtype=np.float64)) / np.prod(sub))
    return float(wscale) * chord * geometry.pixel_factor() / v


def silhouette_band(chord: np.ndarray, radius: int = BAND_RADIUS, min_chord: float = 0.0) -> np.ndarray:
    """Pixels within ``radius`` (Chebyshev) of a ray that misses the box, or whose ``chord < min_chord``; bool (H, W).

    The pixels that miss are included.
    """
    out = chord <= 0
    r = int(radius)
    if r > 0 and out.any():
        H, W = out.shape
        p = np.pad(out, r)
        grow = np.zeros_like(out)
        for a in range(2 * r + 1):
            for b in range(2 * r + 1):
                grow |= p[a : a + H, b : b + W]
        out = grow
    return out | (chord < min_chord)


def _project_corners(P, lo, hi):
    """Pixel rows, columns and depths of the 8 corners of the voxel-index box ``[lo, hi]``."""
    c = np.array([[a, b, e, 1.0] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for e in (lo[2], hi[2])])
    q = c @ np.asarray(P, dtype=np.float64).T
    return q[:, 0] / q[:, 2], q[:, 1] / q[:, 2], q[:, 2]


def shell_thickness(geometry: Geometry, shape, spacing, reach_px: float, depth_mm: float = 0.0):
    """Voxels per axis of the shell whose voxels alone can reach pixels within ``reach_px`` of the silhouette.

    ``depth_mm`` more for pixels whose ray is shorter than that inside the box
    (every point of such a chord lies within its length of the surface).
    ``None`` when the box reaches behind the source (no least magnification)
    or the shell would be the whole box.
    """
    P = geometry.matrix(shape, spacing)
    n = np.asarray(shape, dtype=np.float64)
    _, _, d = _project_corners(P, np.full(3, -0.5), n - 0.5)
    if geometry.projection == "cone":
        if d.min() <= 0:
            return None
        m_min = geometry.sdd / float(d.max())
    else:
        m_min = 1.0
    delta_mm = reach_px * max(geometry.pixel_pitch) / m_min + float(depth_mm)
    # two voxels of slack: sub-voxel centres, and a level's box padded past the native one by under a cell
    t = [int(math.ceil(delta_mm / float(s))) + 2 for s in spacing]
    if any(2 * ti >= ni for ti, ni in zip(t, shape)):
        return None
    return tuple(t)


def shell_tiles(shape, t, tile: int = TILE) -> list:
    """The shell of thickness ``t`` (voxels per axis) of a ``shape`` box as disjoint tiles ``(offset, size)``.

    Two slabs per axis (axis 0 whole, axis 1 inside axis 0's core, axis 2
    inside both), each cut into pieces of at most ``tile`` voxels along its
    other axes.
    """
    n = [int(v) for v in shape]
    t = [int(v) for v in t]
    out = []
    for ax in range(3):
        ranges = []
        for b in range(3):
            if b < ax:
                ranges.append([(t[b], n[b] - t[b])])  # inside the slabs of the earlier axes
            elif b == ax:
                ranges.append([(0, t[b]), (n[b] - t[b], n[b])])
            else:
                ranges.append([(0, n[b])])
        for r0 in ranges[0]:
            for r1 in ranges[1]:
                for r2 in ranges[2]:
                    rr = [r0, r1, r2]
                    pieces = [
                        [(a, min(a + tile, hi)) for a in range(lo, hi, tile)] if b != ax else [(lo, hi)]
                        for b, (lo, hi) in enumerate(rr)
                    ]
                    for p0 in pieces[0]:
                        for p1 in pieces[1]:
                            for p2 in pieces[2]:
                                off = (p0[0], p1[0], p2[0])
                                size = (p0[1] - p0[0], p1[1] - p1[0], p2[1] - p2[0])
                                if all(s > 0 for s in size):
                                    out.append((off, size))
    return out


def band_plan(chord, weighted, geometry, shape, spacing, footprint_px, radius=BAND_RADIUS, min_chord=MIN_CHORD):
    """The silhouette band of a view and the shell tiles whose exact splat gives ``D`` there.

    Parameters
    ----------
    chord : ndarray, float (H, W)
        The view's chords through the native box (mm, :func:`box_chords`).
    weighted : ndarray, bool (H, W)
        Pixels where the weight sum ``S`` may be non-zero (all True when it
        is not known: more tiles, the same ``D``).
    geometry, shape, spacing
        The view and the box of the count lattice that the tiles cut (the
        voxels, or a level's cells in the level's frame).
    footprint_px : float
        The largest footprint (pixels) a voxel of the lattice has in this view.
    radius : int
        :func:`silhouette_band`'s least radius; at least half the footprint
        plus half a pixel (the splat's blur of the edge).
    min_chord : float
        Rays shorter than this many voxels of the lattice's largest spacing
        count exactly too.

    Returns
    -------
    band : ndarray, bool (H, W)
        The pixels whose ``D`` is the exact splat of ``tiles``.
    tiles : list of (offset, size), or None
        The lattice sub-boxes to splat exactly; None when the shell would be
        the whole box (count the whole box exactly).
    """
    # the splat blurs the edge over half a footprint (and the outermost pixel straddles it): the band grows with it
    radius = max(int(radius), int(math.ceil(0.5 * footprint_px + 0.5)))
    depth = float(min_chord) * float(max(spacing))
    band = silhouette_band(chord, radius, depth) & weighted
    if not band.any():
        return band, []
    # a band pixel's centre lies within radius * sqrt(2) pixels of the silhouette (a missing ray's pixel centre
    # is outside it), or its ray within `depth` of the surface; the pixel reaches sqrt(2) / 2 further, a voxel's
    # splat half its footprint from its projected centre; half a pixel of margin
    reach = (radius + 0.5) * math.sqrt(2.0) + 0.5 * footprint_px + 0.5
    t = shell_thickness(geometry, shape, spacing, reach, depth)
    if t is None:
        return band, None
    P = geometry.matrix(shape, spacing)
    H, W = band.shape
    # a summed-area table of the band: does any band pixel lie in a tile's projected box?
    sat = np.zeros((H + 1, W + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(band, axis=0), axis=1)
    grow = 0.5 * footprint_px + 1.0
    keep = []
    for off, size in shell_tiles(shape, t):
        lo = np.asarray(off, dtype=np.float64) - 0.5
        r, c, _ = _project_corners(P, lo, lo + np.asarray(size, dtype=np.float64))
        r0 = max(int(math.floor(r.min() - grow + 0.5)), 0)
        r1 = min(int(math.floor(r.max() + grow + 0.5)), H - 1)
        c0 = max(int(math.floor(c.min() - grow + 0.5)), 0)
        c1 = min(int(math.floor(c.max() + grow + 0.5)), W - 1)
        if r0 <= r1 and c0 <= c1 and sat[r1 + 1, c1 + 1] - sat[r0, c1 + 1] - sat[r1 + 1, c0] + sat[r0, c0] > 0:
            keep.append((off, size))
    return band, keep

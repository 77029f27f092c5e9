"""Analytic phantoms of constant-valued ellipsoids and their exact reference images (SPEC 5).

A phantom is a list of ellipsoids, each with one integer gray value, in a
volume box that is scaled to any shape ``(n, h, w)``.  Two things follow from
it, independently of the projector:

* :func:`voxelize` samples it on the voxel grid (``uint8 [n, h, w]``), the
  volume the projector renders;
* :func:`reference_image` integrates it exactly along the ray of each
  detector bin: ``I*(ray) = lam * integral(w(g(s)) ds) / integral_box(ds)``,
  from closed-form chord lengths (ellipsoid quadratics and the box slab
  method), so the error of every render mode is measurable without any
  other implementation.

Conventions
-----------
Coordinates follow SPEC 1 and 2.  Voxel ``(i, j, k)`` = (slice, row, column)
has centred coordinates ``z = i - (n-1)/2``, ``x = j - (h-1)/2``,
``y = k - (w-1)/2`` in voxel units, so the voxel cubes fill the box
``[-n/2, n/2] x [-h/2, h/2] x [-w/2, w/2]`` (listed in array-axis order).

Ellipsoids are given in *normalised* coordinates in array-axis order:
``u_a = P_a / (N_a / 2)`` with ``N = (n, h, w)``, so the box is
``[-1, 1]^3`` for every shape and voxel ``i`` of axis ``a`` sits at
``u = (2 i + 1) / N_a - 1`` (the same grid as :func:`synxray.head_phantom`).
A non-cubic shape stretches the phantom with the box.

Gray rule
---------
``rule="add"`` (Shepp-Logan style): ``g = clip(background + sum of the values
of every ellipsoid containing the point, 0, 255)``; values are integers in
-255..255, so ``g`` is an exact integer.  ``rule="paint"``: ``g`` is the
value of the *last* ellipsoid (in list order) containing the point, else the
background (the convention of :data:`synxray.ct.phantom.HEAD_ELLIPSOIDS`).
Ellipsoids are closed sets; boundaries have measure zero in the integrals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from synxray.parallel.lut import DEFAULT_LAM, as_lut
from synxray.parallel.rotation import rotation_matrix

__all__ = [
    "Ellipsoid",
    "Phantom",
    "shepp_logan_head",
    "embedded_head",
    "single_ellipsoid",
    "gray_at",
    "voxelize",
    "reference_image",
    "ray_origins",
    "box_chords",
]

RULES = ("add", "paint")


@dataclass(frozen=True)
class Ellipsoid:
    """One constant-valued ellipsoid in normalised box coordinates.

    Parameters
    ----------
    centre : (float, float, float)
        Centre in normalised coordinates, array-axis order (axis 0, 1, 2);
        the box is ``[-1, 1]`` on each axis.
    semi : (float, float, float)
        Positive semi-axes in the same units, before rotation.
    value : int
        Gray value (``rule="paint"``: 0..255) or increment (``rule="add"``:
        -255..255).
    angle : float
        Rotation in degrees about array axis ``axis``: the ellipsoid's
        principal axis ``a`` (the lower of the two other axes) points along
        ``(cos angle, sin angle)`` in the plane of axes ``(a, b)``, ``a < b``.
    axis : int
        Array axis (0, 1 or 2) the rotation is about.
    name : str
        Label only.
    """

    centre: tuple
    semi: tuple
    value: int
    angle: float = 0.0
    axis: int = 0
    name: str = ""

    def __post_init__(self):
        c = tuple(float(v) for v in self.centre)
        s = tuple(float(v) for v in self.semi)
        if len(c) != 3 or len(s) != 3:
            raise ValueError(
                f"ellipsoid {self.name!r}: centre and semi need 3 entries each, got {self.centre!r}, {self.semi!r}"
            )
        if not all(math.isfinite(v) for v in c + s) or min(s) <= 0:
            raise ValueError(f"ellipsoid {self.name!r}: centre must be finite and semi-axes positive, got {c}, {s}")
        if isinstance(self.value, bool) or int(self.value) != self.value or abs(int(self.value)) > 255:
            raise ValueError(f"ellipsoid {self.name!r}: value must be an integer in -255..255, got {self.value!r}")
        if self.axis not in (0, 1, 2) or not math.isfinite(float(self.angle)):
            raise ValueError(
                f"ellipsoid {self.name!r}: axis must be 0, 1 or 2 and angle finite, got {self.axis!r}, {self.angle!r}"
            )
        object.__setattr__(self, "centre", c)
        object.__setattr__(self, "semi", s)
        object.__setattr__(self, "value", int(self.value))
        object.__setattr__(self, "angle", float(self.angle))

    def rotation(self) -> np.ndarray:
        """3x3 rotation whose columns are the principal axes (normalised, array-axis order)."""
        a, b = [ax for ax in (0, 1, 2) if ax != self.axis]
        r = math.radians(self.angle)
        rot = np.eye(3)
        rot[a, a], rot[a, b], rot[b, a], rot[b, b] = math.cos(r), -math.sin(r), math.sin(r), math.cos(r)
        return rot

    def form(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """Affine map to the unit ball in centred voxel coordinates.

        Returns
        -------
        L : numpy.ndarray, shape (3, 3), float64
        b : numpy.ndarray, shape (3,), float64
            A point ``P`` (centred voxel coordinates, array-axis order) is
            inside when ``|L @ P - b| <= 1``.
        """
        half = np.asarray(shape, dtype=np.float64) / 2.0
        base = np.diag(1.0 / np.asarray(self.semi)) @ self.rotation().T
        return base @ np.diag(1.0 / half), base @ np.asarray(self.centre)

    def extent(self) -> np.ndarray:
        """Half-widths of the axis-aligned bounding box (normalised units, shape (3,))."""
        rs = self.rotation() * np.asarray(self.semi)[None, :]
        return np.sqrt((rs**2).sum(axis=1))


@dataclass(frozen=True)
class Phantom:
    """Constant-valued ellipsoids combined by a gray rule (see the module notes).

    Parameters
    ----------
    ellipsoids : sequence of Ellipsoid
    rule : {"add", "paint"}
    background : int
        Gray value outside every ellipsoid, 0..255.
    name : str
    """

    ellipsoids: tuple
    rule: str = "add"
    background: int = 0
    name: str = ""

    def __post_init__(self):
        ell = tuple(self.ellipsoids)
        if not ell or not all(isinstance(e, Ellipsoid) for e in ell):
            raise ValueError("a Phantom needs at least one Ellipsoid")
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {', '.join(RULES)}, got {self.rule!r}")
        if int(self.background) != self.background or not 0 <= self.background <= 255:
            raise ValueError(f"background must be a gray value 0..255, got {self.background!r}")
        if self.rule == "paint" and any(not 0 <= e.value <= 255 for e in ell):
            raise ValueError("rule='paint' needs every ellipsoid value in 0..255")
        object.__setattr__(self, "ellipsoids", ell)
        object.__setattr__(self, "background", int(self.background))

    @property
    def values(self) -> np.ndarray:
        """Ellipsoid values, shape (K,), int64."""
        return np.array([e.value for e in self.ellipsoids], dtype=np.int64)

    def combine(self, member: np.ndarray) -> np.ndarray:
        """Gray values from a membership array ``(..., K)`` of bools (int64, 0..255)."""
        member = np.asarray(member, dtype=bool)
        vals = self.values
        if self.rule == "add":
            g = np.full(member.shape[:-1], self.background, dtype=np.int64)
            for k, v in enumerate(vals):
                g += member[..., k] * v
            return np.clip(g, 0, 255)
        K = member.shape[-1]
        last = K - 1 - np.argmax(member[..., ::-1], axis=-1)
        return np.where(member.any(axis=-1), vals[last], self.background)


# -- phantoms -------------------------------------------------------------------

#: 3D Shepp-Logan geometry (Kak & Slaney, Table 3.1 style): x0, y0, z0, A, B, C, phi.
_SL_GEOMETRY = (
    ("skull", 0.0, 0.0, 0.0, 0.69, 0.92, 0.90, 0.0),
    ("brain", 0.0, 0.0, 0.0, 0.6624, 0.874, 0.88, 0.0),
    ("right ventricle", -0.22, 0.0, -0.25, 0.41, 0.16, 0.21, 108.0),
    ("left ventricle", 0.22, 0.0, -0.25, 0.31, 0.11, 0.22, 72.0),
    ("upper blob", 0.0, 0.35, -0.25, 0.21, 0.25, 0.50, 0.0),
    ("small sphere", 0.0, 0.10, -0.25, 0.046, 0.046, 0.046, 0.0),
    ("right nodule", -0.08, -0.65, -0.25, 0.046, 0.023, 0.02, 0.0),
    ("left nodule", 0.06, -0.65, -0.25, 0.046, 0.023, 0.02, 90.0),
    ("lower nodule", 0.06, -0.105, 0.625, 0.056, 0.04, 0.10, 90.0),
    ("lower cavity", 0.0, 0.10, 0.625, 0.056, 0.056, 0.10, 0.0),
)
#: Gray increments chosen so that the regions span every LUT segment (SPEC 4):
#: skull 255, brain 120, ventricles 50 (below an air threshold of 64), blob 160,
#: sphere 180 (220 inside the blob), nodules 210, lower nodule 220, cavity 80 (right
#: ventricle inside the blob: 90).
_SL_VALUES = (255, -135, -70, -70, 40, 60, 90, 90, 100, -40)


def shepp_logan_head() -> Phantom:
    """A 3D Shepp-Logan-like head in gray units (``rule="add"``).

    The geometry is the 3D Shepp-Logan table (Kak & Slaney) with its axes
    mapped to the embedded head's layout: array axis 0 = x (left-right),
    axis 1 = -z (superior to inferior), axis 2 = -y (anterior to posterior);
    the in-plane angle phi becomes a rotation of ``-phi`` about axis 1.  The
    values are new, in gray levels, so the regions cover every LUT segment:
    skull 255, brain 120, ventricles 50, blob 160, sphere 180/220, nodules
    210, lower nodule 220, cavity 80, air 0.  Where ellipsoids overlap their
    increments add: the sphere inside the blob is 220, the right ventricle
    inside the blob 90.
    """
    ell = []
    for (name, x0, y0, z0, a, b, c, phi), v in zip(_SL_GEOMETRY, _SL_VALUES):
        ell.append(Ellipsoid(centre=(x0, -z0, -y0), semi=(a, c, b), value=v, angle=-phi, axis=1, name=name))
    return Phantom(tuple(ell), rule="add", background=0, name="shepp-logan head")


def embedded_head() -> Phantom:
    """The ellipsoids of :func:`synxray.head_phantom` as an analytic phantom (``rule="paint"``).

    Each HU value is windowed with :func:`synxray.ct.volume.hu_to_gray` (thesis
    window); ``voxelize(embedded_head(), shape)`` reproduces
    ``head_phantom(shape)`` up to float32 rounding at ellipsoid surfaces.
    """
    from synxray.ct.phantom import HEAD_ELLIPSOIDS
    from synxray.ct.volume import hu_to_gray

    ell = tuple(Ellipsoid(centre=c, semi=s, value=int(hu_to_gray(hu)), name=name) for name, hu, c, s in HEAD_ELLIPSOIDS)
    return Phantom(ell, rule="paint", background=int(hu_to_gray(-1000.0)), name="embedded head")


def single_ellipsoid(semi, value, centre=(0.0, 0.0, 0.0), angle=0.0, axis=0) -> Phantom:
    """One ellipsoid (a sphere when the semi-axes are equal on a cube) on air."""
    return Phantom(
        (Ellipsoid(centre, semi, value, angle, axis, "ellipsoid"),), rule="paint", background=0, name="ellipsoid"
    )


# -- voxelisation ------------------------------------------------------------------


def _check_shape(shape) -> tuple[int, int, int]:
    try:
        n, h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise TypeError(f"shape must be three positive ints (n, h, w), got {shape!r}") from None
    if min(n, h, w) < 1:
        raise ValueError(f"shape entries must be positive, got {shape!r}")
    return n, h, w


def gray_at(phantom: Phantom, points, shape) -> np.ndarray:
    """Gray value of the phantom at arbitrary points (a direct point test).

    Parameters
    ----------
    phantom : Phantom
    points : array_like, shape (..., 3)
        Centred voxel coordinates in array-axis order ``(z, x, y)``.
    shape : (int, int, int)
        Volume shape ``(n, h, w)`` the phantom is scaled to.

    Returns
    -------
    numpy.ndarray, shape (...), int64
        Gray values 0..255 (points outside the box get the rule's value too).
    """
    shape = _check_shape(shape)
    pts = np.asarray(points, dtype=np.float64)
    member = np.empty(pts.shape[:-1] + (len(phantom.ellipsoids),), dtype=bool)
    for k, e in enumerate(phantom.ellipsoids):
        member[..., k] = _radius2(e.form(shape), pts) <= 1.0
    return phantom.combine(member)


def _affine(form, pts) -> np.ndarray:
    """``pts @ L.T - b`` for points (..., 3), written out (no BLAS threads on small matrices)."""
    L, b = form
    x0, x1, x2 = pts[..., 0:1], pts[..., 1:2], pts[..., 2:3]
    return x0 * L[:, 0] + x1 * L[:, 1] + x2 * L[:, 2] - b


def _radius2(form, pts) -> np.ndarray:
    """Squared radius in the ellipsoid's unit-ball frame; <= 1 inside."""
    q = _affine(form, pts)
    return (q * q).sum(axis=-1)


def _voxelize_once(phantom: Phantom, shape, offset) -> np.ndarray:
    """Gray at the voxel centres shifted by ``offset`` (voxel units), uint8 (n, h, w)."""
    # normalised coordinate of each sample, per axis
    axes = [(np.arange(s) - (s - 1) / 2.0 + o) / (s / 2.0) for s, o in zip(shape, offset)]
    if phantom.rule == "add":
        acc = np.full(shape, phantom.background, dtype=np.int16)
    else:
        acc = np.full(shape, phantom.background, dtype=np.uint8)
    for e in phantom.ellipsoids:
        ext = e.extent()
        box = []
        for a, c, r in zip(axes, e.centre, ext):
            idx = np.flatnonzero(np.abs(a - c) <= r * (1 + 1e-12))
            box.append(slice(idx[0], idx[-1] + 1) if idx.size else slice(0, 0))
        if any(b.stop == b.start for b in box):
            continue
        d = [ax[b] - c for ax, b, c in zip(axes, box, e.centre)]
        d0, d1, d2 = d[0][:, None, None], d[1][None, :, None], d[2][None, None, :]
        if e.angle:
            # rotated: r2 = |diag(1/semi) R^T (u - c)|^2 over the bounding box
            A = np.diag(1.0 / np.asarray(e.semi)) @ e.rotation().T
            r2 = sum((row[0] * d0 + row[1] * d1 + row[2] * d2) ** 2 for row in A)
        else:
            # axis-aligned: separable, cheap
            s = e.semi
            r2 = ((d0 / s[0]) ** 2 + (d1 / s[1]) ** 2) + (d2 / s[2]) ** 2
        inside = r2 <= 1.0
        view = acc[tuple(box)]
        if phantom.rule == "add":
            view[inside] += np.int16(e.value)
        else:
            view[inside] = np.uint8(e.value)
    if phantom.rule == "add":
        return np.clip(acc, 0, 255).astype(np.uint8)
    return acc


def voxelize(phantom: Phantom, shape, subsamples: int = 1) -> np.ndarray:
    """Sample a phantom on the voxel grid of ``shape``.

    Parameters
    ----------
    phantom : Phantom
    shape : (int, int, int)
        ``(n, h, w)``; the phantom is scaled to the box of this shape.
    subsamples : int
        ``1``: the gray value at each voxel centre.  ``s > 1``: the mean of
        the gray values at ``s^3`` points per voxel, at offsets
        ``(2m + 1) / (2s) - 1/2`` voxel per axis (``m = 0..s-1``), rounded
        half to even -- a partial-volume voxelisation, closer to a CT scan.

    Returns
    -------
    numpy.ndarray, shape (n, h, w), uint8
    """
    shape = _check_shape(shape)
    if isinstance(subsamples, bool) or int(subsamples) != subsamples or subsamples < 1:
        raise ValueError(f"subsamples must be a positive int, got {subsamples!r}")
    s = int(subsamples)
    if s == 1:
        return _voxelize_once(phantom, shape, (0.0, 0.0, 0.0))
    offs = (2 * np.arange(s) + 1) / (2 * s) - 0.5
    total = np.zeros(shape, dtype=np.uint32)
    for o0 in offs:
        for o1 in offs:
            for o2 in offs:
                total += _voxelize_once(phantom, shape, (o0, o1, o2))
    return np.rint(total / float(s**3)).astype(np.uint8)


# -- exact reference ---------------------------------------------------------------


def ray_origins(shape, angles, detector_shape=None) -> tuple[np.ndarray, np.ndarray]:
    """The ray of each detector bin in centred voxel coordinates (array-axis order).

    Bin ``(r, c)`` is the line ``x' = r - (H-1)/2``, ``y' = c - (W-1)/2`` of the
    rotated frame, direction ``z'``; in volume coordinates
    ``p(t) = M3.T @ (x', y', t)`` with ``M3 = rotation_matrix(*angles)[:3, :3]``,
    so ``t`` is arc length in voxels.

    Returns
    -------
    origins : numpy.ndarray, shape (H * W, 3), float64
        Point ``t = 0`` of each ray, order ``(z, x, y)``, bins in C order.
    direction : numpy.ndarray, shape (3,), float64
        Unit direction, order ``(z, x, y)``.
    """
    n, h, w = _check_shape(shape)
    H, W = (h, w) if detector_shape is None else (int(detector_shape[0]), int(detector_shape[1]))
    m = rotation_matrix(*angles)[:3, :3]
    xp = np.repeat(np.arange(H) - (H - 1) / 2.0, W)
    yp = np.tile(np.arange(W) - (W - 1) / 2.0, H)
    o_xyz = xp[:, None] * m[0][None, :] + yp[:, None] * m[1][None, :]
    perm = [2, 0, 1]  # (x, y, z) -> array-axis order (z, x, y)
    return o_xyz[:, perm], m[2][perm].copy()


def box_chords(shape, origins, direction) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit of each ray through the closed volume box (slab method).

    Returns
    -------
    t_in, t_out : numpy.ndarray, shape (R,), float64
        ``t_out - t_in`` is the chord length (voxels) where positive; rays
        that miss have ``t_out <= t_in``.
    """
    half = np.asarray(_check_shape(shape), dtype=np.float64) / 2.0
    R = origins.shape[0]
    t_in = np.full(R, -np.inf)
    t_out = np.full(R, np.inf)
    for a in range(3):
        o, d = origins[:, a], direction[a]
        if d != 0.0:
            t1, t2 = (-half[a] - o) / d, (half[a] - o) / d
            t_in = np.maximum(t_in, np.minimum(t1, t2))
            t_out = np.minimum(t_out, np.maximum(t1, t2))
        else:
            miss = np.abs(o) > half[a]
            t_in = np.where(miss, np.inf, t_in)
            t_out = np.where(miss, -np.inf, t_out)
    return t_in, t_out


def _ellipsoid_intervals(phantom, shape, origins, direction):
    """Entry/exit parameters of each ray in each ellipsoid, shape (R, K) each; NaN where missed."""
    R, K = origins.shape[0], len(phantom.ellipsoids)
    t0 = np.full((R, K), np.nan)
    t1 = np.full((R, K), np.nan)
    for k, e in enumerate(phantom.ellipsoids):
        L, _ = e.form(shape)
        ed = L @ direction  # (3,)
        q = _affine(e.form(shape), origins)  # (R, 3)
        A = float(ed @ ed)
        B = q[:, 0] * ed[0] + q[:, 1] * ed[1] + q[:, 2] * ed[2]
        C = (q * q).sum(axis=1) - 1.0
        disc = B * B - A * C
        hit = disc > 0.0
        root = np.sqrt(np.where(hit, disc, 0.0))
        t0[:, k] = np.where(hit, (-B - root) / A, np.nan)
        t1[:, k] = np.where(hit, (-B + root) / A, np.nan)
    return t0, t1


def reference_image(
    phantom: Phantom,
    shape,
    angles,
    detector_shape=None,
    lam: float = DEFAULT_LAM,
    lut=None,
    *,
    chunk: int = 16384,
    return_chords: bool = False,
):
    """Exact continuous reference ``I*`` of a phantom for one view (SPEC 5).

    ``I*(ray) = lam * integral(w(g(s)) ds) / integral_box(ds)`` along the ray
    of each bin's centre, with ``w(g) = g * LUT_1[g]``.  The ellipsoid chords
    come from the ray-ellipsoid quadratic, the box chord from the slab
    method; the breakpoints are sorted per ray, and ``g`` is constant on
    each sub-interval (evaluated at its midpoint from the memberships), so
    both integrals are exact sums of lengths up to float64 rounding.

    Parameters
    ----------
    phantom : Phantom
    shape : (int, int, int)
        Volume shape ``(n, h, w)`` the phantom is scaled to (box
        ``[-N_a/2, N_a/2]`` per axis, voxel units).
    angles : (float, float)
        ``(tx, ty)`` in degrees, ``M = Rx(tx) @ Ry(ty)`` as the projector.
    detector_shape : (int, int), optional
        ``(H, W)``; default ``(h, w)``.
    lam : float
        Brightness lambda.
    lut : synxray.LUT, optional
        Lookup table; the thesis's by default.
    chunk : int
        Rays processed at once (bounds memory: about ``chunk * 2K^2`` bytes).
    return_chords : bool
        Also return the box chord length per bin.

    Returns
    -------
    numpy.ndarray, shape (H, W), float64
        ``I*``; bins whose ray misses the box are exactly 0.  With
        ``return_chords``, a pair ``(I*, chord)`` with chord (H, W) in voxels.
    """
    shape = _check_shape(shape)
    n, h, w = shape
    H, W = (h, w) if detector_shape is None else (int(detector_shape[0]), int(detector_shape[1]))
    if H < 1 or W < 1:
        raise ValueError(f"detector_shape entries must be positive, got {detector_shape!r}")
    wtab = as_lut(lut).weights()
    origins, direction = ray_origins(shape, angles, (H, W))
    t_in, t_out = box_chords(shape, origins, direction)
    chord = np.where(t_out > t_in, t_out - t_in, 0.0)
    integral = np.zeros(H * W)
    rays = np.flatnonzero(chord > 0)
    for start in range(0, rays.size, chunk):
        sel = rays[start : start + chunk]
        lo, hi = t_in[sel], t_out[sel]
        e0, e1 = _ellipsoid_intervals(phantom, shape, origins[sel], direction)
        # clip each ellipsoid interval to the box; a missed ellipsoid becomes the empty [lo, lo]
        e0 = np.where(np.isnan(e0), lo[:, None], np.clip(e0, lo[:, None], hi[:, None]))
        e1 = np.where(np.isnan(e1), lo[:, None], np.clip(e1, lo[:, None], hi[:, None]))
        e1 = np.maximum(e0, e1)
        bp = np.sort(np.concatenate([lo[:, None], hi[:, None], e0, e1], axis=1), axis=1)  # (r, 2K+2)
        length = np.diff(bp, axis=1)  # (r, 2K+1)
        mid = 0.5 * (bp[:, :-1] + bp[:, 1:])
        member = (e0[:, None, :] <= mid[:, :, None]) & (mid[:, :, None] <= e1[:, None, :]) & (e1 > e0)[:, None, :]
        g = phantom.combine(member)  # (r, 2K+1)
        integral[sel] = (wtab[g] * length).sum(axis=1)
    img = np.zeros(H * W)
    hit = chord > 0
    img[hit] = float(lam) * integral[hit] / chord[hit]
    img = img.reshape(H, W)
    if return_chords:
        return img, chord.reshape(H, W)
    return img

"""C-arm geometry: parallel or cone-beam projection of a CT volume, and a needle.

Conventions
-----------
CT frame
    Millimetres along the volume's array axes ``(axis 0, axis 1, axis 2)`` =
    (slice, row, column), origin at the centre of voxel ``[0, 0, 0]``: voxel
    ``[i, j, k]`` sits at ``(i * s0, j * s1, k * s2)`` for spacing
    ``(s0, s1, s2)`` mm.  Needle points and the isocentre are given in it.
Isocentre
    The point the C-arm turns about; by default the volume centre
    ``((n-1) s0 / 2, (h-1) s1 / 2, (w-1) s2 / 2)``.
Pose
    As the parallel projector (SPEC 2), with mm instead of voxel units: a CT
    point is centred on the isocentre and written ``(x, y, z)`` = (along
    rows, along columns, along slices), then turned by
    ``R = Rz(inplane) @ Rx(primary) @ Ry(secondary)`` (Ry first, right
    handed, degrees).  ``primary`` is the thesis's ``tx`` (the C-arm orbit
    about the row axis; called LAO/RAO here, positive = LAO when the volume
    is in the ``synxray.io`` ``ap`` view), ``secondary`` is ``ty`` (the tilt
    about the column axis; cranial/caudal, positive = cranial in that view),
    ``inplane`` turns the detector about the central ray:
    ``(x'', y'') = (x' cos g - y' sin g, x' sin g + y' cos g)``.  The
    anatomical names follow from the volume's orientation; the arithmetic is
    the one stated here.
Cone beam
    The source sits at ``z' = -sid`` on the central ray through the
    isocentre; the detector plane is ``z' = sdd - sid``, perpendicular to the
    central ray.  A point at depth ``d = z' + sid`` (mm from the source along
    the central ray) lands at detector coordinates ``u = sdd x' / d``,
    ``v = sdd y' / d`` mm (magnification ``sdd / d``; ``sdd / sid`` at the
    isocentre).  Points with ``d <= 0`` are behind the source and dropped.
Parallel
    ``u = x'``, ``v = y'`` (no divide); ``sid`` and ``sdd`` are unused.
Detector
    ``H x W`` pixels (rows, columns), pitch ``(pr, pc)`` mm.  The principal
    point (where the central ray through the isocentre meets the detector)
    lies ``principal_point = (ur, uc)`` mm from the detector centre, so
    detector coordinate ``u`` maps to the continuous pixel coordinate
    ``row = (u + ur) / pr + (H - 1) / 2`` (pixel centres at integers), and
    likewise ``col``.  The nearest-bin rule is ``floor(row + 0.5)``, as SPEC 2.
Attenuation pixel (the one definition, SPEC 5)
    The line integral of ``mu`` along the ray from the source (parallel: along
    the central-ray direction) through the pixel centre, ``mu`` trilinear
    between voxel centres (the edge value held in the outer half voxel, 0
    outside the volume box); with ``pixel_samples=s``, the mean of that
    integral over the ``s x s`` rays through the centres of the pixel's
    ``s x s`` sub-squares.  :mod:`synxray.raycast` computes it;
    :func:`pixel_rays` gives the rays.

With ``sid = sdd`` (detector through the isocentre), pitch = spacing and a
very large ``sid``, the cone beam reduces to the parallel projector of SPEC 2
at angles ``(primary, secondary)``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from numbers import Real
from pathlib import Path

import numpy as np

from synxray.geometry import rotation_matrix

__all__ = ["Geometry", "Needle", "PROJECTIONS", "needle_chord", "pixel_rays", "axis_tables", "line_extents",
           "sweep_geometries"]

#: Accepted values of ``Geometry.projection``.
PROJECTIONS = ("cone", "parallel")

_JSON_KIND = "synxray.carm.Geometry"


def _real(name, v, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (Real, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if positive and v <= 0:
        raise ValueError(f"{name} must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return v


def _pair(name, v, *, positive=False, integer=False):
    try:
        a, b = v
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a pair of numbers, got {v!r}") from None
    if integer:
        for x in (a, b):
            if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
                raise TypeError(f"{name} must be a pair of positive ints, got {v!r}")
            if x <= 0:
                raise ValueError(f"{name} entries must be >= 1, got {v!r}")
        return int(a), int(b)
    return _real(name, a, positive=positive), _real(name, b, positive=positive)


def _point(name, v):
    try:
        arr = [x for x in v]
    except TypeError:
        raise TypeError(f"{name} must be a 3-D point (three numbers, mm), got {v!r}") from None
    if len(arr) != 3:
        raise ValueError(f"{name} must have 3 coordinates (mm along axes 0, 1, 2), got {len(arr)}: {v!r}")
    return tuple(_real(name, x) for x in arr)


def _rz(deg: float) -> np.ndarray:
    r = math.radians(math.fmod(deg, 360.0))
    c, s = (1.0, 0.0) if deg % 360.0 == 0 else (math.cos(r), math.sin(r))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Geometry:
    """A C-arm (cone-beam) or parallel projection geometry; all lengths in mm, angles in degrees.

    Parameters
    ----------
    detector_shape : (int, int)
        Detector pixels ``(H, W)`` (rows, columns).
    pixel_pitch : (float, float)
        Pixel pitch ``(pr, pc)`` in mm along rows and columns.
    sid : float
        Source-to-isocentre distance (mm), cone beam only.
    sdd : float
        Source-to-detector distance (mm), cone beam only; ``sdd >= sid`` is
        usual but not required.
    primary : float
        LAO/RAO angle, the rotation about the row axis (the thesis's ``tx``).
    secondary : float
        Cranial/caudal angle, the rotation about the column axis (``ty``).
    inplane : float
        Rotation of the detector about the central ray.
    principal_point : (float, float)
        Position of the principal point on the detector, mm from its centre,
        along rows and columns.
    isocenter : (float, float, float) or None
        Isocentre in the CT frame (mm along axes 0, 1, 2 from voxel
        ``[0, 0, 0]``); None = the volume centre.
    projection : {"cone", "parallel"}
        Perspective (C-arm) or orthographic projection.

    Notes
    -----
    The full conventions are in the :mod:`synxray.carm` module docstring.
    :meth:`matrix` gives the 3x4 projective map from voxel indices to pixel
    coordinates that every backend evaluates.

    Examples
    --------
    >>> g = Geometry(detector_shape=(256, 256), pixel_pitch=(1.2, 1.2), sid=750.0, sdd=1200.0)
    >>> g2 = Geometry.from_json(g.to_json())
    >>> g2 == g
    True
    """

    detector_shape: tuple = (256, 256)
    pixel_pitch: tuple = (1.0, 1.0)
    sid: float = 750.0  # source-to-isocentre distance (mm)
    sdd: float = 1200.0  # source-to-detector distance (mm)
    primary: float = 0.0  # LAO(+)/RAO(-) (deg), about the row axis
    secondary: float = 0.0  # cranial(+)/caudal(-) (deg), about the column axis
    inplane: float = 0.0  # detector rotation about the central ray (deg)
    principal_point: tuple = (0.0, 0.0)  # mm from the detector centre (rows, columns)
    isocenter: tuple | None = None  # CT frame mm; None = volume centre
    projection: str = "cone"

    def __post_init__(self):
        if not isinstance(self.projection, str) or self.projection not in PROJECTIONS:
            raise ValueError(f"unknown projection {self.projection!r}; choose one of {', '.join(PROJECTIONS)}")
        H, W = _pair("detector_shape", self.detector_shape, integer=True)
        if H * W > 2**31 - 1:
            raise ValueError(f"detector_shape {self.detector_shape!r} has more pixels than the kernels index")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("detector_shape", (H, W))
        set_("pixel_pitch", _pair("pixel_pitch", self.pixel_pitch, positive=True))
        set_("sid", _real("sid", self.sid, positive=True))
        set_("sdd", _real("sdd", self.sdd, positive=True))
        for k in ("primary", "secondary", "inplane"):
            set_(k, _real(k, getattr(self, k)))
        set_("principal_point", _pair("principal_point", self.principal_point))
        if self.isocenter is not None:
            set_("isocenter", _point("isocenter", self.isocenter))

    # -- construction -----------------------------------------------------
    def with_pose(self, primary: float, secondary: float = 0.0, inplane: float | None = None) -> "Geometry":
        """A copy at another C-arm pose (``inplane`` kept unless given)."""
        return dataclasses.replace(self, primary=primary, secondary=secondary,
                                   inplane=self.inplane if inplane is None else inplane)

    @property
    def magnification(self) -> float:
        """``sdd / sid`` for the cone beam (the isocentre's magnification), 1 for parallel."""
        return self.sdd / self.sid if self.projection == "cone" else 1.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["detector_shape"] = list(self.detector_shape)
        d["pixel_pitch"] = list(self.pixel_pitch)
        d["principal_point"] = list(self.principal_point)
        d["isocenter"] = None if self.isocenter is None else list(self.isocenter)
        return {"kind": _JSON_KIND, "version": 1, **d}

    @classmethod
    def from_dict(cls, d: dict) -> "Geometry":
        if not isinstance(d, dict):
            raise TypeError(f"a geometry must be a JSON object, got {type(d).__name__}")
        d = dict(d)
        kind = d.pop("kind", _JSON_KIND)
        if kind != _JSON_KIND:
            raise ValueError(f"not a synxray C-arm geometry (kind {kind!r}, expected {_JSON_KIND!r})")
        d.pop("version", None)
        names = {f.name for f in dataclasses.fields(cls)}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"unknown geometry keys {extra}; valid keys: {', '.join(sorted(names))}")
        for k in ("detector_shape", "pixel_pitch", "principal_point", "isocenter"):
            if isinstance(d.get(k), list):
                d[k] = tuple(d[k])
        return cls(**d)

    def to_json(self) -> str:
        """The geometry as a small JSON text (``from_json`` reads it back exactly)."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "Geometry":
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"geometry JSON is not valid JSON: {exc}") from None
        return cls.from_dict(d)

    def save(self, path) -> None:
        """Write :meth:`to_json` to ``path`` atomically (:func:`synxray.atomic.write_text`: old file or new, never torn)."""
        from synxray.atomic import write_text

        write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path) -> "Geometry":
        """Read a geometry saved by :meth:`save`."""
        return cls.from_json(Path(path).read_text())

    # -- maps ---------------------------------------------------------------
    def rotation(self) -> np.ndarray:
        """The 3x3 float64 ``R = Rz(inplane) @ Rx(primary) @ Ry(secondary)``."""
        return _rz(self.inplane) @ rotation_matrix(self.primary, self.secondary)[:3, :3]

    def _iso(self, shape, spacing) -> np.ndarray:
        if self.isocenter is not None:
            return np.asarray(self.isocenter, dtype=np.float64)
        return (np.asarray(shape, dtype=np.float64) - 1.0) * 0.5 * np.asarray(spacing, dtype=np.float64)

    def _centre_px(self) -> tuple[float, float]:
        H, W = self.detector_shape
        pr, pc = self.pixel_pitch
        return self.principal_point[0] / pr + (H - 1) / 2.0, self.principal_point[1] / pc + (W - 1) / 2.0

    def camera_matrix(self, shape, spacing) -> np.ndarray:
        """4x4 float64 map from CT-frame mm ``(c0, c1, c2, 1)`` to rotated ``(x', y', z', 1)``."""
        iso = self._iso(shape, spacing)
        # CT frame (axis 0, 1, 2) -> centred (x = rows, y = columns, z = slices)
        perm = np.zeros((4, 4))
        perm[0, 1] = perm[1, 2] = perm[2, 0] = perm[3, 3] = 1.0
        perm[:3, 3] = -iso[[1, 2, 0]]
        rot = np.eye(4)
        rot[:3, :3] = self.rotation()
        return rot @ perm

    def intrinsic(self) -> np.ndarray:
        """3x4 float64 map from ``(x', y', z', 1)`` to homogeneous pixel coordinates ``(row d, col d, d)``."""
        pr, pc = self.pixel_pitch
        cr, cc = self._centre_px()
        if self.projection == "cone":
            f, s = self.sdd, self.sid
            return np.array([[f / pr, 0.0, cr, cr * s], [0.0, f / pc, cc, cc * s], [0.0, 0.0, 1.0, s]])
        return np.array([[1.0 / pr, 0.0, 0.0, cr], [0.0, 1.0 / pc, 0.0, cc], [0.0, 0.0, 0.0, 1.0]])

    def matrix(self, shape, spacing) -> np.ndarray:
        """3x4 float64 projective map from voxel indices ``(i, j, k, 1)`` to ``(row d, col d, d)``.

        ``row = P[0] @ v / (P[2] @ v)`` is the continuous pixel row of voxel
        centre ``v`` (pixel centres at integers), ``d = P[2] @ v`` its depth
        from the source in mm (cone) or 1 (parallel).
        """
        scale = np.diag(list(np.asarray(spacing, dtype=np.float64)) + [1.0])
        return self.intrinsic() @ self.camera_matrix(shape, spacing) @ scale

    def source(self, shape, spacing) -> np.ndarray:
        """Source position in the CT frame (mm); for parallel, the unit ray direction instead."""
        m = self.camera_matrix(shape, spacing)
        r, t = m[:3, :3], m[:3, 3]
        if self.projection == "parallel":
            return r.T @ np.array([0.0, 0.0, 1.0])
        return r.T @ (np.array([0.0, 0.0, -self.sid]) - t)

    def pixel_points(self, shape, spacing) -> np.ndarray:
        """Centres of all detector pixels in the CT frame (mm), float64 (H, W, 3).

        For the parallel projection the points lie in the plane ``z' = 0``
        through the isocentre.
        """
        H, W = self.detector_shape
        pr, pc = self.pixel_pitch
        u = (np.arange(H) - (H - 1) / 2.0) * pr - self.principal_point[0]
        v = (np.arange(W) - (W - 1) / 2.0) * pc - self.principal_point[1]
        zd = self.sdd - self.sid if self.projection == "cone" else 0.0
        cam = np.stack(np.broadcast_arrays(u[:, None], v[None, :], np.full((1, 1), zd)), axis=-1)
        m = self.camera_matrix(shape, spacing)
        r, t = m[:3, :3], m[:3, 3]
        return (cam - t) @ r  # r.T @ (cam - t) per pixel

    def pixel_factor(self) -> np.ndarray:
        """Per-pixel divisor of the voxel-driven line integral, float64 (H, W).

        Cone: ``pr * pc * cos(theta) / sdd**2``, the pixel's solid angle times
        the squared distance from the source, per unit of ``1 / d**2``, where
        ``theta`` is the angle between the pixel's ray and the central ray.
        Parallel: ``pr * pc``.  See :func:`synxray.carm_render.render_carm`.
        """
        H, W = self.detector_shape
        pr, pc = self.pixel_pitch
        if self.projection == "parallel":
            return np.full((H, W), pr * pc)
        u = (np.arange(H) - (H - 1) / 2.0) * pr - self.principal_point[0]
        v = (np.arange(W) - (W - 1) / 2.0) * pc - self.principal_point[1]
        cos = self.sdd / np.sqrt(self.sdd**2 + u[:, None] ** 2 + v[None, :] ** 2)
        return pr * pc * cos / self.sdd**2


def sweep_geometries(geometries, what: str = "sweep") -> list:
    """The geometries of one sweep as a list: at least one, every item a :class:`Geometry`, one detector shape.

    Views of a sweep are rendered and reshaped together, so detectors of (4, 6)
    and (6, 4) pixels would pass a reshape garbled; ``what`` names the caller
    in the errors.
    """
    geoms = list(geometries)
    if not geoms:
        raise ValueError(f"{what} needs at least one geometry")
    for g in geoms:
        if not isinstance(g, Geometry):
            raise TypeError(f"geometries must be synxray.carm.Geometry objects, got {type(g).__name__}")
    shapes = {g.detector_shape for g in geoms}
    if len(shapes) > 1:
        raise ValueError(f"all geometries of a {what} need the same detector_shape, got {sorted(shapes)}")
    return geoms


def pixel_rays(geometry: Geometry, shape, spacing) -> tuple[np.ndarray, np.ndarray]:
    """Ray origins and unit directions per pixel in the CT frame (mm), each float64 (H, W, 3).

    Cone: every origin is the source.  Parallel: origins are the pixel centres
    moved far back along the ray (beyond any volume), so that a ray covers the
    whole line.
    """
    pts = geometry.pixel_points(shape, spacing)
    src = geometry.source(shape, spacing)
    if geometry.projection == "cone":
        d = pts - src
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return np.broadcast_to(src, pts.shape).copy(), d
    ext = float(np.linalg.norm(np.asarray(shape) * np.asarray(spacing))) + 1e3
    d = np.broadcast_to(src, pts.shape).copy()
    return pts - ext * d, d


@dataclass(frozen=True)
class Needle:
    """A straight needle: a cylinder from ``hub`` to a cone-shaped point at ``tip``.

    Parameters
    ----------
    hub, tip : (float, float, float)
        End points in the CT frame (mm along axes 0, 1, 2 from voxel
        ``[0, 0, 0]``).
    radius : float
        Shaft radius (mm); 0.6 mm is an 18 G needle.
    mu : float
        Linear attenuation coefficient (1/mm); steel at ~70 keV is about 0.23.
    tip_length : float
        Length of the conical point (mm), at most the needle length; 0 gives a
        plain cylinder.
    """

    hub: tuple
    tip: tuple
    radius: float = 0.6
    mu: float = 0.23
    tip_length: float = 2.0

    def __post_init__(self):
        object.__setattr__(self, "hub", _point("needle hub", self.hub))
        object.__setattr__(self, "tip", _point("needle tip", self.tip))
        object.__setattr__(self, "radius", _real("needle radius", self.radius, positive=True))
        object.__setattr__(self, "mu", _real("needle mu", self.mu, nonneg=True))
        object.__setattr__(self, "tip_length", _real("needle tip_length", self.tip_length, nonneg=True))
        length = float(np.linalg.norm(np.subtract(self.tip, self.hub)))
        if length <= 0:
            raise ValueError(f"needle hub and tip must differ, both are {self.hub}")
        if self.tip_length > length:
            raise ValueError(f"needle tip_length {self.tip_length} mm exceeds the needle length {length:.6g} mm")

    @classmethod
    def from_points(cls, coords, **kw) -> "Needle":
        """From six numbers ``(h0, h1, h2, t0, t1, t2)`` (hub then tip, mm)."""
        c = list(coords)
        if len(c) != 6:
            raise ValueError(f"a needle needs 6 numbers (hub x3, tip x3, mm), got {len(c)}")
        return cls(tuple(c[:3]), tuple(c[3:]), **kw)


def _slab(o, d, a, lo, hi):
    """Parameter interval where ``lo <= (o + t d) . a <= hi`` (arrays over rays)."""
    oa = o @ a
    da = d @ a
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - oa) / da
        t2 = (hi - oa) / da
    par = np.abs(da) < 1e-15
    inside = (oa >= lo) & (oa <= hi)
    t0 = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t3 = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return t0, t3


def _cylinder(o, d, p, a, r, length):
    """Chord length through the solid cylinder of axis ``p + s a``, ``0 <= s <= length``."""
    w = o - p
    dp = d - np.outer(d @ a, a)
    wp_ = w - np.outer(w @ a, a)
    A = np.einsum("ij,ij->i", dp, dp)
    B = 2.0 * np.einsum("ij,ij->i", dp, wp_)
    C = np.einsum("ij,ij->i", wp_, wp_) - r * r
    disc = B * B - 4 * A * C
    ok = (A > 1e-15) & (disc > 0)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    Ai = np.where(ok, A, 1.0)
    t0 = np.where(ok, (-B - sq) / (2 * Ai), np.inf)
    t1 = np.where(ok, (-B + sq) / (2 * Ai), -np.inf)
    # rays parallel to the axis: inside the tube for all t, or never
    par = A <= 1e-15
    t0 = np.where(par & (C <= 0), -np.inf, t0)
    t1 = np.where(par & (C <= 0), np.inf, t1)
    s0, s1 = _slab(w, d, a, 0.0, length)
    lo = np.maximum(np.maximum(t0, s0), 0.0)
    hi = np.minimum(t1, s1)
    return np.clip(hi - lo, 0.0, None)


def _cone(o, d, apex, a, r, h):
    """Chord length through the solid cone with apex ``apex``, axis ``a`` (toward the base), height ``h``, base radius ``r``."""
    w = o - apex
    k2 = (r / h) ** 2
    cos2 = 1.0 / (1.0 + k2)
    da, wa = d @ a, w @ a
    # points with (X.a)^2 >= cos2 |X|^2 and X.a >= 0 form the solid nappe (convex)
    A = da * da - cos2
    B = 2.0 * (da * wa - cos2 * np.einsum("ij,ij->i", d, w))
    C = wa * wa - cos2 * np.einsum("ij,ij->i", w, w)
    s0, s1 = _slab(w, d, a, 0.0, h)
    lo = np.maximum(s0, 0.0)
    hi = s1
    out = np.zeros(len(o))
    valid = hi > lo
    # sample the slab interval: the cone test is a quadratic q(t) = A t^2 + B t + C >= 0 with X.a >= 0
    disc = B * B - 4 * A * C
    sq = np.sqrt(np.clip(disc, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        ra = (-B - sq) / (2 * A)
        rb = (-B + sq) / (2 * A)
    r1, r2 = np.minimum(ra, rb), np.maximum(ra, rb)
    # within [lo, hi] the axial coordinate is >= 0, so only the solid nappe matters:
    # the set {q >= 0} there is an interval for A < 0 ([r1, r2]) and the complement
    # (-inf, r1] u [r2, inf) for A > 0; convexity of the solid cone makes the
    # intersection with [lo, hi] a single interval
    neg = A < 0
    lo_n = np.maximum(lo, r1)
    hi_n = np.minimum(hi, r2)
    seg_neg = np.where((disc > 0) & (hi_n > lo_n), hi_n - lo_n, 0.0)
    # A >= 0: inside where t <= r1 or t >= r2, clipped to [lo, hi]; the part
    # in [lo, hi] lies on one side only (convexity), take the union length
    left = np.clip(np.minimum(hi, r1) - lo, 0.0, None)
    right = np.clip(hi - np.maximum(lo, r2), 0.0, None)
    seg_pos = np.where(disc > 0, left + right, hi - lo)
    # the ray exactly along the generator/axis (A == 0): linear test
    lin = np.abs(A) < 1e-15
    with np.errstate(divide="ignore", invalid="ignore"):
        tl = -C / B
    seg_lin = np.where(B > 0, np.clip(hi - np.maximum(lo, tl), 0, None), np.clip(np.minimum(hi, tl) - lo, 0, None))
    seg = np.where(lin, seg_lin, np.where(neg, seg_neg, seg_pos))
    out = np.where(valid, np.clip(seg, 0.0, None), 0.0)
    return out


def needle_chord(needle: Needle, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Exact chord length (mm) of rays through the needle, float64 of the rays' shape.

    Parameters
    ----------
    needle : Needle
    origins, directions : ndarray (..., 3)
        Ray origins and unit directions in the CT frame (mm); only the part of
        each ray with parameter ``t >= 0`` counts.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    hub = np.asarray(needle.hub, dtype=np.float64)
    tip = np.asarray(needle.tip, dtype=np.float64)
    L = float(np.linalg.norm(tip - hub))
    a = (tip - hub) / L
    shaft = L - needle.tip_length
    out = np.zeros(len(o))
    if shaft > 0:
        out += _cylinder(o, d, hub, a, needle.radius, shaft)
    if needle.tip_length > 0:
        out += _cone(o, d, tip, -a, needle.radius, needle.tip_length)
    return out.reshape(np.asarray(origins).shape[:-1])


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

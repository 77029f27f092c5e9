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
    is in the ``synxray.ct`` ``ap`` view), ``secondary`` is ``ty`` (the tilt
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
    ``s x s`` sub-squares.  :mod:`synxray.carm.rays` computes it;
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

from synxray.parallel.rotation import rotation_matrix

__all__ = ["Geometry", "PROJECTIONS", "pixel_rays", "sweep_geometries"]

#: Accepted values of ``Geometry.projection``.
PROJECTIONS = ("cone", "parallel")

_JSON_KIND = "synxray.carm.Geometry"

#: Largest magnitude of a length (mm: sid, sdd, pitch, principal point, isocentre): 1000 km (a source at
#: 1e8 mm is the tests' parallel limit).  The one bound for every geometry number, used by the API,
#: ``synxray carm``/``render``/``register`` and the server, so that no product of them overflows float64
#: (``sdd**2 + u**2``).
MAX_MM = 1e9
#: Largest offset of the principal point from the detector centre, in pixels (``principal_point / pitch``):
#: pixel coordinates stay exact in float32 (2**24), so kernels never bin into garbage.
MAX_CENTRE_PX = float(2**24)
#: Largest magnitude of an angle (degrees).
MAX_DEG = 1e6
#: Largest geometry JSON file read (bytes); a geometry is a few hundred.
MAX_JSON_BYTES = 1 << 20


def _real(name, v, *, positive=False, nonneg=False, bound=MAX_MM, unit="mm"):
    if isinstance(v, bool) or not isinstance(v, (Real, np.floating, np.integer)):
        raise TypeError(f"{name} must be a real number, got {v!r}")
    try:
        v = float(v)
    except OverflowError:  # an int of hundreds of digits
        raise ValueError(
            f"{name} must be finite and at most {bound:g} {unit} in magnitude, got a {len(str(abs(v)))}-digit integer"
        ) from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v!r}")
    if abs(v) > bound:
        raise ValueError(f"{name} {v:g} is out of range; its magnitude must be at most {bound:g} {unit}")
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
        Source-to-detector distance (mm), cone beam only; ``sdd >= sid``
        (the detector beyond the isocentre) is required.  Every length is
        finite with magnitude at most :data:`MAX_MM`, every angle at most
        :data:`MAX_DEG` degrees.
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
        if self.projection == "cone" and self.sdd < self.sid:
            # the one rule for the API, the CLI and the server: the detector lies beyond the isocentre
            raise ValueError(
                f"sdd {self.sdd:g} mm is less than sid {self.sid:g} mm; the detector must lie beyond "
                "the isocentre (sdd >= sid)"
            )
        for k in ("primary", "secondary", "inplane"):
            set_(k, _real(k, getattr(self, k), bound=MAX_DEG, unit="degrees"))
        set_("principal_point", _pair("principal_point", self.principal_point))
        for c, pitch, axis in zip(self.principal_point, self.pixel_pitch, ("rows", "columns")):
            if abs(c / pitch) > MAX_CENTRE_PX:
                raise ValueError(
                    f"principal_point {c:g} mm along {axis} is {abs(c / pitch):.3g} pixels of "
                    f"{pitch:g} mm from the detector centre; at most {MAX_CENTRE_PX:.3g} pixels"
                )
        if self.isocenter is not None:
            set_("isocenter", _point("isocenter", self.isocenter))

    # -- construction -----------------------------------------------------
    def with_pose(self, primary: float, secondary: float = 0.0, inplane: float | None = None) -> Geometry:
        """A copy at another C-arm pose (``inplane`` kept unless given)."""
        return dataclasses.replace(
            self, primary=primary, secondary=secondary, inplane=self.inplane if inplane is None else inplane
        )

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
    def from_dict(cls, d: dict) -> Geometry:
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
    def from_json(cls, text: str) -> Geometry:
        """Parse :meth:`to_json` text; any other document is one ``ValueError``/``TypeError`` line."""
        if isinstance(text, (bytes, bytearray)):
            try:
                text = bytes(text).decode("utf-8")
            except UnicodeDecodeError:
                raise ValueError("geometry JSON is not UTF-8 text") from None
        if not isinstance(text, str):
            raise TypeError(f"geometry JSON must be text, got {type(text).__name__}")
        if len(text) > MAX_JSON_BYTES:
            raise ValueError(
                f"geometry JSON of {len(text)} characters is too large; a geometry is a few hundred "
                f"(at most {MAX_JSON_BYTES})"
            )

        def constant(name):
            raise ValueError(f"geometry JSON holds {name}; use finite numbers")

        try:
            d = json.loads(text, parse_constant=constant)
        except json.JSONDecodeError as exc:
            raise ValueError(f"geometry JSON is not valid JSON: {exc}") from None
        except RecursionError:
            raise ValueError("geometry JSON is nested too deeply; a geometry is one flat object") from None
        return cls.from_dict(d)

    def save(self, path) -> None:
        """Write :meth:`to_json` to ``path`` atomically (:func:`synxray._shared.atomic.write_text`: old file or new, never torn)."""
        from synxray._shared.atomic import write_text

        write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path, *, report=None) -> Geometry:
        """Read a geometry saved by :meth:`save` (at most :data:`MAX_JSON_BYTES`, UTF-8).

        ``report``, when given, is called with one line naming the fields the file does not
        state and the defaults they took (not called when it states every field).
        """
        path = Path(path)
        with open(path, "rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
        try:
            g = cls.from_json(data)
        except (ValueError, TypeError) as exc:
            raise type(exc)(f"{path}: {exc}") from None
        if report is None:
            return g
        stated = json.loads(data)  # parsed once already: valid, flat and small
        taken = [f.name for f in dataclasses.fields(cls) if f.name not in stated]
        if taken:
            d = g.to_dict()
            shown = ("the volume centre" if d[k] is None else json.dumps(d[k]) for k in taken)
            report(
                f"{path} does not state {', '.join(taken)}; took the defaults "
                + ", ".join(f"{k} {v}" for k, v in zip(taken, shown))
            )
        return g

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
        Parallel: ``pr * pc``.  See :func:`synxray.carm.projector.render_carm`.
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

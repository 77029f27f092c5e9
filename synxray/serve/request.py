"""One view request from the simulator page: parsed, range-checked, turned into a Geometry and a Needle.

The page sends a JSON object per request (one WebSocket text message).  Every
field is optional (a missing one takes the default the server announced in
its ``hello`` message); unknown fields, wrong types, non-finite numbers and
values out of range are rejected with one line naming the field, the value
and the allowed range.  Nothing in a request can name a file.

Fields (units, ranges)
----------------------
``type``            "render" (the only request kind)
``id``              int 0 .. 2**53, echoed in the frame (the page's request counter)
``primary``         LAO(+)/RAO(-) degrees, -180 .. 180 (:class:`synxray.carm.Geometry`)
``secondary``       cranial(+)/caudal(-) degrees, -90 .. 90
``inplane``         detector rotation about the central ray, degrees, -180 .. 180
``sid``, ``sdd``    source-to-isocentre / source-to-detector distance, mm, 50 .. 5000, sdd >= sid
``pitch``           pixel pitch mm (the zoom), 0.05 .. 20, square pixels
``size``            detector pixels per side, 16 .. the server's ``max_size``
``projection``      "cone" or "parallel"
``model``           "lut" (thesis), "attenuation" (exp(-line integral)) or "physics" (materials, a
                    SpekPy tube spectrum, the detector; :mod:`synxray.carm.physics`)
``splat``           "auto" (the server's default: the model's default method, rays for ``attenuation``
                    and the area splat for ``lut``), "area" (no grid artefacts), "nearest" (the thesis)
                    or "bilinear" (:class:`synxray.CarmProjector`); not used by ``physics`` (it casts rays)
``kvp``             physics: tube voltage, kV, 40 .. 150 (the default 2.5 mm Al filtered spectrum)
``mas``             physics: tube current-time product, mAs, 0.001 .. 1000 (the dose of the noise)
``noise``           physics: bool, Poisson quantum noise at that dose
``seed``            physics: int 0 .. 2**31 - 1, the noise seed (the same seed, the same image)
``level``, ``width`` display window on the 8-bit scale of ``synxray carm``'s PNG:
                    level -255 .. 510, width 1 .. 1020 (127.5 / 255 = unchanged)
``invert``          bool, fluoroscopy look (bone dark)
``format``          "png" (lossless) or "jpeg"; ``quality`` 10 .. 100 (JPEG)
``needle``          null, or {"entry": [c0, c1, c2], "direction": [d0, d1, d2], "depth": mm}:
                    the hub at ``entry`` (CT frame mm, within the volume box widened by its
                    own size on every side), the tip ``depth`` mm (0.5 .. 2000) further along
                    the (normalised, non-zero) ``direction``
``save``            bool: the frame is for the page's "save PNG" button (echoed)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np

from synxray.carm.geometry import PROJECTIONS, Geometry
from synxray.carm.needle import Needle
from synxray.carm.projector import MODELS
from synxray.carm.splat import SPLATS

#: The page's splat menu: "auto" is the model's default method (CarmProjector with splat=None).
SPLAT_CHOICES = ("auto",) + SPLATS

__all__ = ["RequestError", "ViewRequest", "Limits", "parse_request", "MAX_MESSAGE_BYTES", "FORMATS"]

#: Largest request message accepted (bytes of UTF-8 text); a request is a few hundred bytes.
MAX_MESSAGE_BYTES = 8192
#: Frame encodings.
FORMATS = ("png", "jpeg")

_ANGLES = {"primary": (-180.0, 180.0), "secondary": (-90.0, 90.0), "inplane": (-180.0, 180.0)}
_RANGES = {
    **_ANGLES,
    "sid": (50.0, 5000.0),
    "sdd": (50.0, 5000.0),
    "pitch": (0.05, 20.0),
    "level": (-255.0, 510.0),
    "width": (1.0, 1020.0),
    "kvp": (40.0, 150.0),
    "mas": (0.001, 1000.0),
}
_MAX_ID = 2**53


class RequestError(ValueError):
    """A request the server refuses; ``id`` is the request's id where it could be read, else None."""

    def __init__(self, message: str, request_id=None):
        super().__init__(message)
        self.request_id = request_id


@dataclass(frozen=True)
class Limits:
    """What the server accepts beyond the fixed ranges: the detector size cap and the needle box.

    ``box_mm`` is the volume's extent ``((n-1) s0, (h-1) s1, (w-1) s2)`` in the CT frame.
    """

    max_size: int = 1024
    box_mm: tuple = (255.0, 255.0, 255.0)


@dataclass(frozen=True)
class ViewRequest:
    """A validated request; build with :func:`parse_request`.  Lengths in mm, angles in degrees."""

    id: int = 0
    primary: float = 0.0
    secondary: float = 0.0
    inplane: float = 0.0
    sid: float = 750.0
    sdd: float = 1200.0
    pitch: float = 1.5
    size: int = 256
    projection: str = "cone"
    model: str = "lut"
    splat: str = "auto"
    level: float = 127.5
    width: float = 255.0
    invert: bool = False
    format: str = "png"
    quality: int = 90
    needle: tuple | None = None  # (entry (3,), unit direction (3,), depth) once validated
    save: bool = False
    kvp: float = 120.0
    mas: float = 1.0
    noise: bool = False
    seed: int = 0

    def geometry(self) -> Geometry:
        """The C-arm geometry of this view (square detector, principal point at the centre)."""
        return Geometry(
            detector_shape=(self.size, self.size),
            pixel_pitch=(self.pitch, self.pitch),
            sid=self.sid,
            sdd=self.sdd,
            primary=self.primary,
            secondary=self.secondary,
            inplane=self.inplane,
            projection=self.projection,
        )

    def needle_points(self) -> tuple[tuple, tuple] | None:
        """``(hub, tip)`` in the CT frame (mm), or None without a needle."""
        if self.needle is None:
            return None
        entry, direction, depth = self.needle
        tip = tuple(float(e + depth * d) for e, d in zip(entry, direction))
        return tuple(entry), tip

    def make_needle(self) -> Needle | None:
        """The :class:`synxray.carm.Needle` (default radius, mu and tip length), or None."""
        pts = self.needle_points()
        return None if pts is None else Needle(*pts)

    def to_dict(self) -> dict:
        """The request as plain JSON types (the needle as entry/direction/depth)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if self.needle is not None:
            entry, direction, depth = self.needle
            d["needle"] = {"entry": list(entry), "direction": list(direction), "depth": depth}
        return d


def _reject_constant(name):
    raise ValueError(f"{name} is not allowed in JSON; send finite numbers only")


def _float(v) -> float:
    # a JSON integer beyond float range (e.g. 400 digits) is +-inf, refused as not finite, not an OverflowError
    try:
        return float(v)
    except OverflowError:
        return math.inf if v > 0 else -math.inf


def _number(key, v, rid):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RequestError(f"{key} must be a number, got {json.dumps(v)[:40]}", rid)
    v = _float(v)
    if not math.isfinite(v):
        raise RequestError(f"{key} must be finite, got {v!r}", rid)
    lo, hi = _RANGES[key]
    if not lo <= v <= hi:
        raise RequestError(f"{key} {v:g} is out of range; allowed {lo:g} .. {hi:g}", rid)
    return v


def _integer(key, v, lo, hi, rid):
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError(f"{key} must be an integer, got {json.dumps(v)[:40]}", rid)
    if not lo <= v <= hi:
        shown = v if abs(v) < 10**6 else f"{float(v):.6g}"  # a 1e308 "integer" has 309 digits
        raise RequestError(f"{key} {shown} is out of range; allowed {lo} .. {hi}", rid)
    return v


def _choice(key, v, options, rid):
    if not isinstance(v, str) or v not in options:
        raise RequestError(f"{key} must be one of {', '.join(options)}, got {json.dumps(v)[:40]}", rid)
    return v


def _flag(key, v, rid):
    if not isinstance(v, bool):
        raise RequestError(f"{key} must be true or false, got {json.dumps(v)[:40]}", rid)
    return v


def _vector(key, v, rid):
    if not isinstance(v, list) or len(v) != 3:
        raise RequestError(f"{key} must be a list of 3 numbers (mm along axes 0, 1, 2), got {json.dumps(v)[:60]}", rid)
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(_float(x)):
            raise RequestError(f"{key} must hold 3 finite numbers, got {json.dumps(v)[:60]}", rid)
        out.append(float(x))
    return out


def _needle(v, limits: Limits, rid):
    if v is None:
        return None
    if not isinstance(v, dict):
        raise RequestError(
            f"needle must be null or an object with entry, direction, depth, got {json.dumps(v)[:40]}", rid
        )
    extra = sorted(set(v) - {"entry", "direction", "depth"})
    missing = sorted({"entry", "direction", "depth"} - set(v))
    if extra or missing:
        raise RequestError(f"needle needs exactly entry, direction, depth (unknown {extra}, missing {missing})", rid)
    entry = _vector("needle entry", v["entry"], rid)
    for axis, (c, ext) in enumerate(zip(entry, limits.box_mm)):
        if not -ext - 1.0 <= c <= 2.0 * ext + 1.0:
            raise RequestError(
                f"needle entry axis {axis} = {c:g} mm is far outside the volume; allowed "
                f"{-ext - 1.0:g} .. {2.0 * ext + 1.0:g} mm",
                rid,
            )
    direction = np.asarray(_vector("needle direction", v["direction"], rid), dtype=np.float64)
    norm = float(np.linalg.norm(direction))
    if not norm > 1e-9:
        raise RequestError("needle direction must not be zero", rid)
    depth = v["depth"]
    if isinstance(depth, bool) or not isinstance(depth, (int, float)) or not math.isfinite(_float(depth)):
        raise RequestError(f"needle depth must be a finite number (mm), got {json.dumps(depth)[:40]}", rid)
    if not 0.5 <= float(depth) <= 2000.0:
        raise RequestError(f"needle depth {float(depth):g} mm is out of range; allowed 0.5 .. 2000 mm", rid)
    return tuple(entry), tuple(float(x) for x in direction / norm), float(depth)


def parse_request(text, limits: Limits = Limits(), defaults: ViewRequest = ViewRequest()) -> ViewRequest:
    """Parse and range-check one request message.

    Parameters
    ----------
    text : str or bytes
        The WebSocket message (UTF-8 JSON object, at most
        :data:`MAX_MESSAGE_BYTES`).
    limits : Limits
        Detector size cap and the volume box for the needle entry.
    defaults : ViewRequest
        Values of the fields the message leaves out.

    Returns
    -------
    ViewRequest

    Raises
    ------
    RequestError
        One line naming the problem; ``request_id`` set when the id could be read.
    """
    if isinstance(text, (bytes, bytearray)):
        raise RequestError("binary messages are not requests; send a JSON text message")
    if not isinstance(text, str):
        raise RequestError(f"a request must be JSON text, got {type(text).__name__}")
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > MAX_MESSAGE_BYTES:
        raise RequestError(f"message of {size} bytes is too large; at most {MAX_MESSAGE_BYTES} bytes")
    try:
        msg = json.loads(text, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise RequestError(f"message is not valid JSON: {first}") from None
    if not isinstance(msg, dict):
        raise RequestError(f"a request must be a JSON object, got {type(msg).__name__}")
    rid = msg.get("id")
    rid = rid if isinstance(rid, int) and not isinstance(rid, bool) and 0 <= rid <= _MAX_ID else None
    if msg.get("type", "render") != "render":
        raise RequestError(f"unknown message type {json.dumps(msg.get('type'))[:40]}; the only type is 'render'", rid)
    fields = set(ViewRequest.__dataclass_fields__) | {"type"}
    extra = sorted(set(msg) - fields)
    if extra:
        raise RequestError(f"unknown request fields {extra}; valid fields: {', '.join(sorted(fields))}", rid)
    out = {}
    for key, v in msg.items():
        if key == "type":
            continue
        if key in _RANGES:
            out[key] = _number(key, v, rid)
        elif key == "id":
            out[key] = _integer(key, v, 0, _MAX_ID, rid)
        elif key == "size":
            out[key] = _integer(key, v, 16, limits.max_size, rid)
        elif key == "quality":
            out[key] = _integer(key, v, 10, 100, rid)
        elif key == "seed":
            out[key] = _integer(key, v, 0, 2**31 - 1, rid)
        elif key == "projection":
            out[key] = _choice(key, v, PROJECTIONS, rid)
        elif key == "model":
            out[key] = _choice(key, v, MODELS, rid)
        elif key == "splat":
            out[key] = _choice(key, v, SPLAT_CHOICES, rid)
        elif key == "format":
            out[key] = _choice(key, v, FORMATS, rid)
        elif key in ("invert", "save", "noise"):
            out[key] = _flag(key, v, rid)
        elif key == "needle":
            out[key] = _needle(v, limits, rid)
    req = replace(defaults, **out)
    if req.projection == "cone" and req.sdd < req.sid:
        raise RequestError(
            f"sdd {req.sdd:g} mm is less than sid {req.sid:g} mm; the detector must lie beyond "
            "the isocentre (sdd >= sid)",
            rid,
        )
    return req

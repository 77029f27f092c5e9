"""A needle (metal cylinder with a conical tip) and its exact chord along rays, in the CT frame (mm)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synxray.carm.geometry import _point, _real

__all__ = ["Needle", "needle_chord"]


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
    def from_points(cls, coords, **kw) -> Needle:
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

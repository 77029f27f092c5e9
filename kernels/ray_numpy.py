"""Float64 NumPy reference of :mod:`synxray.kernels.ray_warp`: the same integrals, computed another way.

``siddon``
    Every voxel's chord is computed on its own (the slab test of the ray
    against the voxel's cube, per axis), then ``sum mu_v * chord_v``: no
    traversal, so it checks the Warp kernel's plane walk.  Memory is
    ``rays x voxels``: small volumes only.
``trilinear``
    The midpoint rule of :mod:`synxray.kernels.ray_warp` over the chord through
    the full volume box, with ``scipy.ndimage.map_coordinates`` (order 1,
    ``mode="nearest"``: the edge value held) as the interpolator.

Conventions (CT frame, voxel-edge space, ``t >= 0``) are those of
:mod:`synxray.kernels.ray_warp`.  The signature is the Warp launcher's with
NumPy arrays; ``box`` is accepted and ignored (the full box is always used).
"""

from __future__ import annotations

import numpy as np

__all__ = ["integrate", "box_chord"]


def box_chord(origins, directions, lo, hi):
    """Entry and exit parameters (t >= 0) of rays through the axis-aligned box ``[lo, hi]``, float64 (R,) each.

    Rays that miss give ``t1 <= t0``.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), o.shape)
    hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), o.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (lo - o) / d
        tb = (hi - o) / d
    par = d == 0
    inside = (o >= lo) & (o <= hi)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
    return np.maximum(tmin.max(axis=-1), 0.0), tmax.min(axis=-1)


def _edge_rays(spacing, origins, directions):
    s = np.asarray(spacing, dtype=np.float64)
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    return o / s + 0.5, d / s


def _siddon(mu, uo, ud):
    out = np.zeros(len(uo))
    # per axis and per slab index: the t interval where the ray is inside that slab
    lims = []
    for a in range(3):
        idx = np.arange(mu.shape[a], dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (idx[None, :] - uo[:, a : a + 1]) / ud[:, a : a + 1]
            tb = (idx[None, :] + 1.0 - uo[:, a : a + 1]) / ud[:, a : a + 1]
        par = ud[:, a : a + 1] == 0
        ins = (uo[:, a : a + 1] >= idx[None, :]) & (uo[:, a : a + 1] < idx[None, :] + 1.0)
        lo = np.where(par, np.where(ins, -np.inf, np.inf), np.minimum(ta, tb))
        hi = np.where(par, np.where(ins, np.inf, -np.inf), np.maximum(ta, tb))
        lims.append((lo, hi))
    chunk = max(1, int(2e7 // mu.size))
    for r0 in range(0, len(uo), chunk):
        sl = slice(r0, r0 + chunk)
        t_lo = np.maximum(
            np.maximum(lims[0][0][sl, :, None, None], lims[1][0][sl, None, :, None]),
            np.maximum(lims[2][0][sl, None, None, :], 0.0),
        )
        t_hi = np.minimum(
            np.minimum(lims[0][1][sl, :, None, None], lims[1][1][sl, None, :, None]), lims[2][1][sl, None, None, :]
        )
        chord = np.clip(t_hi - t_lo, 0.0, None)
        out[sl] = np.einsum("rijk,ijk->r", chord, mu)
    return out


def march_samples(uo, ud, shape, step, chunk=1024):
    """Midpoint-rule samples of each ray's chord through the box ``[0, shape)`` (voxel-edge space), by chunks.

    Each ray's chord is cut into ``n = max(ceil(length / step), 1)`` equal
    steps ``dt``; yields ``(sl, valid, pts, dt)`` per chunk of rays: the
    chunk's slice, the (rays, kmax) mask of real samples, their voxel-centre
    index coordinates ``pts`` (K, 3) in the mask's order, and ``dt`` (rays,)
    (0 for a ray that misses the box).
    """
    t0, t1 = box_chord(uo, ud, np.zeros(3), np.asarray(shape, dtype=np.float64))
    for r0 in range(0, len(uo), chunk):
        sl = slice(r0, r0 + chunk)
        a, b = t0[sl], t1[sl]
        hit = b > a
        n = np.where(hit, np.maximum(np.ceil((b - a) / step), 1), 1).astype(np.int64)
        dt = np.where(hit, (b - a) / n, 0.0)
        kmax = int(n.max()) if hit.any() else 0
        if kmax == 0:
            continue
        k = np.arange(kmax, dtype=np.float64)
        t = a[:, None] + (k[None, :] + 0.5) * dt[:, None]
        valid = (k[None, :] < n[:, None]) & hit[:, None]
        pts = (uo[sl, None, :] + t[..., None] * ud[sl, None, :] - 0.5)[valid]  # voxel-centre index coordinates
        yield sl, valid, pts, dt


def _trilinear(mu, uo, ud, step, chunk=1024):
    from scipy.ndimage import map_coordinates

    out = np.zeros(len(uo))
    for sl, valid, pts, dt in march_samples(uo, ud, mu.shape, step, chunk):
        acc = np.zeros(valid.shape)
        acc[valid] = map_coordinates(mu, pts.T, order=1, mode="nearest")
        out[sl] = acc.sum(axis=1) * dt
    return out


def integrate(mu, spacing, origins, directions, method, step, box=None, out=None, threads=None):
    """Float64 line integrals of ``mu`` along rays; see :func:`synxray.kernels.ray_warp.integrate`.

    Parameters
    ----------
    mu : ndarray (n, h, w)
        1/mm per voxel.
    spacing : (float, float, float)
        mm per voxel.
    origins, directions : ndarray (..., 3)
        CT frame mm; unit directions.
    method : {"siddon", "trilinear"}
    step : float
        Trilinear step (mm).
    box, threads
        Ignored (accepted for the launcher's signature).
    out : ndarray (R,), optional
        Written and returned if given.

    Returns
    -------
    ndarray, float64 (R,)
    """
    mu = np.asarray(mu, dtype=np.float64)
    uo, ud = _edge_rays(spacing, origins, directions)
    if method == "siddon":
        res = _siddon(mu, uo, ud)
    elif method == "trilinear":
        res = _trilinear(mu, uo, ud, float(step))
    else:
        raise ValueError(f"unknown method {method!r}; choose one of siddon, trilinear")
    if out is not None:
        out[...] = res.reshape(out.shape)
        return out
    return res

"""Numba ray-driven attenuation projector: the cross-check of :mod:`synxray.kernels.ray_warp`.

Same entry point and arguments as :func:`synxray.kernels.ray_warp.integrate`
(NumPy arrays instead of Warp arrays), the same integrals (conventions, the
voxel-edge space and the march box are described there), computed by another
formulation:

``siddon``
    Siddon's parametric planes merged in order (Jacobs et al. 1998): the
    parameter of every plane crossed is computed from its index, ``t_p = (p -
    u_o) / u_d``, never accumulated, and each segment's voxel is found from the
    segment's midpoint, ``floor(u_o + t_mid u_d)``, not tracked by index steps
    as the Warp traversal does.  Voxels are half-open, ``[i, i + 1)``: a ray
    lying exactly in the far face of the volume box sees nothing (as the NumPy
    reference; the Warp kernel reads the last voxel there).
``trilinear``
    The midpoint rule over the chord through the full volume box, ``N =
    ceil((t1 - t0) / step)`` samples, interpolated as a sum of eight corner
    weights (the Warp kernel nests linear interpolations); the samples run
    over a range found independently from the march box, with one sample of
    margin on each side.  ``fast=True`` on a float32 volume with at least 2
    voxels per axis: float32 sample positions and interpolation, as the Warp
    kernel ``trilinear-fast``.

One ray per iteration of a ``prange`` loop (Numba's threading layer, on
``threads`` cores); a ray reads only its own inputs and writes its own output,
so the result does not depend on the thread count.  Geometry and sums are
float64 (float32 sums along the ray with ``fast``).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["METHODS", "integrate", "integrate_poses", "default_threads"]

#: Accepted integration methods.
METHODS = ("siddon", "trilinear")

#: Rays per chunk of the dynamic schedule (rays through the body cost far more than rays through air).
CHUNK = 64


@nb.njit(inline="always", nogil=True, cache=True)
def _slab(uo, ud, lo, hi, t0, t1):
    # intersect [t0, t1] with the slab lo <= uo + t ud <= hi of one axis
    if ud == 0.0:
        if uo < lo or uo > hi:
            return t0, -1.0
        return t0, t1
    ta = (lo - uo) / ud
    tb = (hi - uo) / ud
    return max(t0, min(ta, tb)), min(t1, max(ta, tb))


@nb.njit(inline="always", nogil=True, cache=True)
def _chord(u0, u1, u2, d0, d1, d2, lo, hi):
    # parameters (t >= 0, mm) where the ray enters and leaves the box [lo, hi]; t1 <= t0 if it misses
    t0, t1 = _slab(u0, d0, lo[0], hi[0], 0.0, np.inf)
    t0, t1 = _slab(u1, d1, lo[1], hi[1], t0, t1)
    t0, t1 = _slab(u2, d2, lo[2], hi[2], t0, t1)
    return t0, t1


@nb.njit(inline="always", nogil=True, cache=True)
def _first_plane(u, d, t0):
    # index p of the first voxel plane crossed after t0, its parameter and the index step
    if d == 0.0:
        return 0.0, np.inf, 0.0
    x = u + t0 * d
    if d > 0.0:
        p = math.floor(x) + 1.0
        while (p - u) / d < t0 - 1.0:
            p += 1.0
        while (p - 1.0 - u) / d > t0:
            p -= 1.0
        return p, (p - u) / d, 1.0
    p = math.ceil(x) - 1.0
    while (p - u) / d <= t0:
        p -= 1.0
    while (p + 1.0 - u) / d > t0:
        p += 1.0
    return p, (p - u) / d, -1.0


@nb.njit(inline="always", nogil=True, cache=True)
def _siddon_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi):
    t0, t1 = _chord(u0, u1, u2, d0, d1, d2, lo, hi)
    if not t1 > t0:
        return 0.0
    n0, n1, n2 = mu.shape
    p0, s0, e0 = _first_plane(u0, d0, t0)
    p1, s1, e1 = _first_plane(u1, d1, t0)
    p2, s2, e2 = _first_plane(u2, d2, t0)
    acc = 0.0
    t = t0
    # every pass crosses at least one plane; the bound only guards against a bug
    for _ in range(n0 + n1 + n2 + 4):
        tn = min(s0, min(s1, s2))
        te = min(tn, t1)
        if te > t:
            tm = 0.5 * (t + te)
            i = int(math.floor(u0 + tm * d0))
            j = int(math.floor(u1 + tm * d1))
            k = int(math.floor(u2 + tm * d2))
            if 0 <= i < n0 and 0 <= j < n1 and 0 <= k < n2:
                acc += np.float64(mu[i, j, k]) * (te - t)
        if tn >= t1:
            break
        t = te
        # advance every axis whose plane lies at tn (planes crossed at once give no empty segment)
        if s0 == tn:
            p0 += e0
            s0 = (p0 - u0) / d0
        if s1 == tn:
            p1 += e1
            s1 = (p1 - u1) / d1
        if s2 == tn:
            p2 += e2
            s2 = (p2 - u2) / d2
    return acc


@nb.njit(inline="always", nogil=True, cache=True)
def _axis(q, n):
    # lower and upper stencil index and the upper weight along one axis (value held beyond the end centres)
    if n == 1 or q <= 0.0:
        return 0, min(1, n - 1), 0.0
    if q >= n - 1.0:
        return n - 1, n - 1, 0.0
    i = int(q)  # 0 < q < n - 1: truncation is the floor (math.floor is a libm call in Numba)
    return i, i + 1, q - i


@nb.njit(inline="always", nogil=True, cache=True)
def _sample(mu, q0, q1, q2):
    # trilinear value at voxel-centre index coordinates, as the sum of eight weighted corners
    i0, i1, fi = _axis(q0, mu.shape[0])
    j0, j1, fj = _axis(q1, mu.shape[1])
    k0, k1, fk = _axis(q2, mu.shape[2])
    gi, gj, gk = 1.0 - fi, 1.0 - fj, 1.0 - fk
    return (
        gi * gj * gk * np.float64(mu[i0, j0, k0])
        + gi * gj * fk * np.float64(mu[i0, j0, k1])
        + gi * fj * gk * np.float64(mu[i0, j1, k0])
        + gi * fj * fk * np.float64(mu[i0, j1, k1])
        + fi * gj * gk * np.float64(mu[i1, j0, k0])
        + fi * gj * fk * np.float64(mu[i1, j0, k1])
        + fi * fj * gk * np.float64(mu[i1, j1, k0])
        + fi * fj * fk * np.float64(mu[i1, j1, k1])
    )


@nb.njit(inline="always", nogil=True, cache=True)
def _lerp32(a, b, f):
    return a * (np.float32(1.0) - f) + b * f


@nb.njit(inline="always", nogil=True, cache=True)
def _axis32(q, n):
    qc = min(max(q, np.float32(0.0)), np.float32(n - 1))
    i = min(int(qc), n - 2)
    return i, qc - np.float32(i)


@nb.njit(inline="always", nogil=True, cache=True)
def _sample32(mu, q0, q1, q2):
    # float32 trilinear value (n >= 2 per axis), the arithmetic of the Warp kernel trilinear-fast
    i, fi = _axis32(q0, mu.shape[0])
    j, fj = _axis32(q1, mu.shape[1])
    k, fk = _axis32(q2, mu.shape[2])
    c00 = _lerp32(mu[i, j, k], mu[i, j, k + 1], fk)
    c01 = _lerp32(mu[i, j + 1, k], mu[i, j + 1, k + 1], fk)
    c10 = _lerp32(mu[i + 1, j, k], mu[i + 1, j, k + 1], fk)
    c11 = _lerp32(mu[i + 1, j + 1, k], mu[i + 1, j + 1, k + 1], fk)
    return _lerp32(_lerp32(c00, c01, fj), _lerp32(c10, c11, fj), fi)


@nb.njit(inline="always", nogil=True, cache=True)
def _trilinear_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi, zero, full, step, fast):
    t0, t1 = _chord(u0, u1, u2, d0, d1, d2, zero, full)
    if not t1 > t0:
        return 0.0
    n = max(1, int(math.ceil((t1 - t0) / step)))
    dt = (t1 - t0) / n
    m0, m1 = _chord(u0, u1, u2, d0, d1, d2, lo, hi)
    if not m1 > m0:
        return 0.0
    # samples t0 + (k + 1/2) dt inside [m0, m1], one more each side (they read zeros)
    k0 = max(0, int(math.ceil((m0 - t0) / dt - 0.5)) - 1)
    k1 = min(n, int(math.floor((m1 - t0) / dt - 0.5)) + 2)
    if fast:
        a = t0 + 0.5 * dt
        q0 = np.float32(u0 + a * d0 - 0.5)
        q1 = np.float32(u1 + a * d1 - 0.5)
        q2 = np.float32(u2 + a * d2 - 0.5)
        e0 = np.float32(dt * d0)
        e1 = np.float32(dt * d1)
        e2 = np.float32(dt * d2)
        s = np.float32(0.0)
        for k in range(k0, k1):
            fk = np.float32(k)
            s += _sample32(mu, q0 + fk * e0, q1 + fk * e1, q2 + fk * e2)
        return np.float64(s) * dt
    acc = 0.0
    for k in range(k0, k1):
        t = t0 + (k + 0.5) * dt
        acc += _sample(mu, u0 + t * d0 - 0.5, u1 + t * d1 - 0.5, u2 + t * d2 - 0.5)
    return acc * dt


@nb.njit(parallel=True, nogil=True, cache=True)
def _integrate(mu, inv_s, origins, directions, method, step, lo, hi, fast, out):
    zero = np.zeros(3)
    full = np.array([float(mu.shape[0]), float(mu.shape[1]), float(mu.shape[2])])
    for r in nb.prange(out.shape[0]):
        u0 = origins[r, 0] * inv_s[0] + 0.5
        u1 = origins[r, 1] * inv_s[1] + 0.5
        u2 = origins[r, 2] * inv_s[2] + 0.5
        d0 = directions[r, 0] * inv_s[0]
        d1 = directions[r, 1] * inv_s[1]
        d2 = directions[r, 2] * inv_s[2]
        if method == 0:
            out[r] = _siddon_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi)
        else:
            out[r] = _trilinear_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi, zero, full, step, fast)


@nb.njit(inline="always", nogil=True, cache=True)
def _kcut(t, t0, dt, n):
    # the first sample k whose position t0 + (k + 1/2) dt is >= t, clamped to 0..n
    return min(max(int(math.ceil((t - t0) / dt - 0.5)), 0), n)


@nb.njit(inline="always", nogil=True, cache=True)
def _plane(u, d, i, gb):
    # parameter where the ray leaves block i along one axis (from the index: no accumulated rounding)
    if d > 0.0:
        return ((i + 1) * gb - u) / d
    if d < 0.0:
        return (i * gb - u) / d
    return np.inf


@nb.njit(inline="always", nogil=True, cache=True)
def _block0(u, d, t, gb, g):
    return min(max(int(math.floor((u + t * d) / gb)), 0), g - 1)


@nb.njit(inline="always", nogil=True, cache=True)
def _sum_samples(mu, u0, u1, u2, d0, d1, d2, t0, dt, ka, kb, fast, q, e, s, acc):
    # add samples ka..kb-1 to the float32 sum s (fast) or the float64 sum acc
    if fast:
        for k in range(ka, kb):
            fk = np.float32(k)
            s += _sample32(mu, q[0] + fk * e[0], q[1] + fk * e[1], q[2] + fk * e[2])
    else:
        for k in range(ka, kb):
            t = t0 + (k + 0.5) * dt
            acc += _sample(mu, u0 + t * d0 - 0.5, u1 + t * d1 - 0.5, u2 + t * d2 - 0.5)
    return s, acc


@nb.njit(inline="always", nogil=True, cache=True)
def _trilinear_skip(mu, grid, gb, u0, u1, u2, d0, d1, d2, lo, hi, zero, full, step, fast):
    """:func:`_trilinear_ray` walking the max-mu grid (blocks of ``gb`` voxels): samples are taken only
    in blocks whose max (apron included) is > 0, the others read exact zeros."""
    t0, t1 = _chord(u0, u1, u2, d0, d1, d2, zero, full)
    if not t1 > t0:
        return 0.0
    m0, m1 = _chord(u0, u1, u2, d0, d1, d2, lo, hi)
    if not m1 > m0:
        return 0.0  # misses the non-zero box: every sample reads zeros (as _trilinear_ray)
    n = max(1, int(math.ceil((t1 - t0) / step)))
    dt = (t1 - t0) / n
    a = t0 + 0.5 * dt
    q = (np.float32(u0 + a * d0 - 0.5), np.float32(u1 + a * d1 - 0.5), np.float32(u2 + a * d2 - 0.5))
    e = (np.float32(dt * d0), np.float32(dt * d1), np.float32(dt * d2))
    g0, g1, g2 = grid.shape
    fgb = float(gb)
    i = _block0(u0, d0, t0, fgb, g0)
    j = _block0(u1, d1, t0, fgb, g1)
    k = _block0(u2, d2, t0, fgb, g2)
    si, sj, sk = (1 if d0 > 0 else -1), (1 if d1 > 0 else -1), (1 if d2 > 0 else -1)
    ti, tj, tk = _plane(u0, d0, i, fgb), _plane(u1, d1, j, fgb), _plane(u2, d2, k, fgb)
    s = np.float32(0.0)
    acc = 0.0
    ka = 0
    for _ in range(g0 + g1 + g2 + 3):
        # the nearest block plane (ties: the lowest axis first, as the Warp kernel)
        if ti <= tj and ti <= tk:
            t, ni, nj, nk = ti, i + si, j, k
            leave = ni < 0 or ni >= g0
        elif tj <= tk:
            t, ni, nj, nk = tj, i, j + sj, k
            leave = nj < 0 or nj >= g1
        else:
            t, ni, nj, nk = tk, i, j, k + sk
            leave = nk < 0 or nk >= g2
        last = leave or t >= t1
        kb = n if last else _kcut(t, t0, dt, n)
        if kb > ka:
            if grid[i, j, k] > 0.0:
                s, acc = _sum_samples(mu, u0, u1, u2, d0, d1, d2, t0, dt, ka, kb, fast, q, e, s, acc)
            ka = kb
        if last:
            break
        if ni != i:
            i = ni
            ti = _plane(u0, d0, i, fgb)
        elif nj != j:
            j = nj
            tj = _plane(u1, d1, j, fgb)
        else:
            k = nk
            tk = _plane(u2, d2, k, fgb)
    if fast:
        return np.float64(s) * dt
    return acc * dt


@nb.njit(parallel=True, nogil=True, cache=True)
def _integrate_poses(mu, inv_s, poses, H, W, ns, method, step, lo, hi, grid, gb, fast, out):
    zero = np.zeros(3)
    full = np.array([float(mu.shape[0]), float(mu.shape[1]), float(mu.shape[2])])
    hw = H * W
    fs = float(ns)
    for p in nb.prange(out.shape[0]):
        v = p // hw
        r = (p - v * hw) // W
        c = p - v * hw - r * W
        acc = 0.0
        for a in range(ns):
            rr = r + (a + 0.5) / fs - 0.5
            for b in range(ns):
                cc = c + (b + 0.5) / fs - 0.5
                o0 = poses[v, 0, 0] + rr * poses[v, 1, 0] + cc * poses[v, 2, 0]
                o1 = poses[v, 0, 1] + rr * poses[v, 1, 1] + cc * poses[v, 2, 1]
                o2 = poses[v, 0, 2] + rr * poses[v, 1, 2] + cc * poses[v, 2, 2]
                e0 = poses[v, 3, 0] + rr * poses[v, 4, 0] + cc * poses[v, 5, 0]
                e1 = poses[v, 3, 1] + rr * poses[v, 4, 1] + cc * poses[v, 5, 1]
                e2 = poses[v, 3, 2] + rr * poses[v, 4, 2] + cc * poses[v, 5, 2]
                norm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                u0 = o0 * inv_s[0] + 0.5
                u1 = o1 * inv_s[1] + 0.5
                u2 = o2 * inv_s[2] + 0.5
                d0 = e0 / norm * inv_s[0]
                d1 = e1 / norm * inv_s[1]
                d2 = e2 / norm * inv_s[2]
                if method == 0:
                    acc += _siddon_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi)
                elif gb > 0:
                    acc += _trilinear_skip(mu, grid, gb, u0, u1, u2, d0, d1, d2, lo, hi, zero, full, step, fast)
                else:
                    acc += _trilinear_ray(mu, u0, u1, u2, d0, d1, d2, lo, hi, zero, full, step, fast)
        out[p] = np.float32(acc / (fs * fs))


def integrate_poses(
    mu,
    spacing,
    poses,
    detector_shape,
    pixel_samples,
    method,
    step,
    box,
    out,
    grid=None,
    block=0,
    threads=None,
    fast=False,
):
    """Line-integral images of ``V`` views in one call, rays made per pixel from a pose table.

    Same arguments as :func:`synxray.kernels.ray_warp.integrate_poses` with NumPy
    arrays: ``mu`` float32/float64 (n, h, w); ``poses`` float64 (V, 6, 3);
    ``out`` float32 (V * H * W,), written in place; ``grid`` float32 from
    :func:`synxray.kernels.ray_warp.skip_grid` with edge ``block`` (0: no
    skipping).  One pixel per iteration of a ``prange`` loop (``threads``
    cores); the result does not depend on the thread count.

    Raises
    ------
    ValueError
        For an unknown method or arrays of the wrong type or shape.
    """
    if not isinstance(mu, np.ndarray) or mu.ndim != 3 or mu.dtype not in (np.float32, np.float64) or mu.size == 0:
        raise ValueError(
            f"mu must be a non-empty float32/float64 NumPy array (n, h, w), got "
            f"{type(mu).__name__} {getattr(mu, 'dtype', '')} {getattr(mu, 'shape', '')}"
        )
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (6, 3):
        raise ValueError(f"poses must be (V, 6, 3) float64 (o0, ob, oc, d0, db, dc per view), got {poses.shape}")
    H, W = (int(x) for x in detector_shape)
    if (
        not isinstance(out, np.ndarray)
        or out.dtype != np.float32
        or out.shape != (len(poses) * H * W,)
        or not out.flags.c_contiguous
    ):
        raise ValueError(
            f"out must be a contiguous float32 NumPy array ({len(poses) * H * W},), got "
            f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
        )
    sp = np.asarray(spacing, dtype=np.float64)
    lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in box)
    fast = bool(fast and method == "trilinear" and mu.dtype == np.float32 and min(mu.shape) >= 2)
    gb = int(block) if (grid is not None and method == "trilinear") else 0
    grid = np.zeros((1, 1, 1), np.float32) if grid is None else np.ascontiguousarray(grid, dtype=np.float32)
    n = default_threads() if threads is None else min(max(1, int(threads)), nb.config.NUMBA_NUM_THREADS)
    if len(out) == 0:
        return
    mu = np.ascontiguousarray(mu)
    before = nb.get_num_threads()
    nb.set_num_threads(n)
    try:
        with nb.parallel_chunksize(CHUNK):
            _integrate_poses(
                mu,
                1.0 / sp,
                poses,
                H,
                W,
                int(pixel_samples),
                METHODS.index(method),
                float(step),
                lo,
                hi,
                grid,
                gb,
                fast,
                out,
            )
    finally:
        nb.set_num_threads(before)


def default_threads() -> int:
    """CPU threads for a call: ``SYNXRAY_THREADS`` if set, else the cores this process may use (Numba's at most)."""
    from synxray.kernels.threads import resolve_threads

    return min(resolve_threads(None), nb.config.NUMBA_NUM_THREADS)


def _rays(name, a, count=None):
    if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 3 or a.dtype != np.float64:
        got = f"{type(a).__name__} {getattr(a, 'dtype', '')} {getattr(a, 'shape', '')}"
        raise ValueError(f"{name} must be a float64 NumPy array (R, 3), got {got}; use np.asarray(x, np.float64)")
    if count is not None and len(a) != count:
        raise ValueError(f"{name} has {len(a)} rays, origins has {count}; give one direction per origin")
    return np.ascontiguousarray(a)


def integrate(mu, spacing, origins, directions, method, step, box, out, threads=None, fast=False):
    """Line integral of ``mu`` along each ray into ``out`` (float64, one per ray).

    Parameters
    ----------
    mu : ndarray, float32 or float64, (n, h, w)
        Attenuation per voxel (1/mm), axes (slice, row, column).
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    origins, directions : ndarray, float64, (R, 3)
        Ray origins (mm, CT frame) and unit directions.
    method : {"siddon", "trilinear"}
    step : float
        Trilinear step (mm, > 0); unused by Siddon.
    box : (lo, hi)
        March box in voxel-edge space (:func:`synxray.kernels.ray_warp.support_box`);
        the full box ``((0, 0, 0), mu.shape)`` if unknown.
    out : ndarray, float64, (R,)
        Written in place.
    threads : int, optional
        CPU threads (default :func:`default_threads`; at most ``NUMBA_NUM_THREADS``).
    fast : bool
        Trilinear with a float32 volume of at least 2 voxels per axis: float32
        sample positions and interpolation (about 3e-7 relative difference).

    Raises
    ------
    ValueError
        For an unknown method, arrays of the wrong type or shape, or a step
        or spacing that is not a positive finite number.
    """
    if not isinstance(mu, np.ndarray) or mu.ndim != 3 or mu.dtype not in (np.float32, np.float64) or mu.size == 0:
        raise ValueError(
            f"mu must be a non-empty float32/float64 NumPy array (n, h, w), got "
            f"{type(mu).__name__} {getattr(mu, 'dtype', '')} {getattr(mu, 'shape', '')}"
        )
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    sp = np.asarray(spacing, dtype=np.float64)
    if sp.shape != (3,) or not np.isfinite(sp).all() or (sp <= 0).any():
        raise ValueError(f"spacing must be three positive finite numbers (mm per voxel), got {spacing!r}")
    step = float(step)
    if method == "trilinear" and not (math.isfinite(step) and step > 0):
        raise ValueError(f"step must be a positive finite number of mm for trilinear, got {step!r}")
    origins = _rays("origins", origins)
    directions = _rays("directions", directions, len(origins))
    if (
        not isinstance(out, np.ndarray)
        or out.shape != (len(origins),)
        or out.dtype != np.float64
        or not out.flags.c_contiguous
    ):
        raise ValueError(
            f"out must be a contiguous float64 NumPy array ({len(origins)},), got "
            f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
        )
    lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in box)
    fast = bool(fast and method == "trilinear" and mu.dtype == np.float32 and min(mu.shape) >= 2)
    n = default_threads() if threads is None else min(max(1, int(threads)), nb.config.NUMBA_NUM_THREADS)
    if len(out) == 0:
        return
    mu = np.ascontiguousarray(mu)
    before = nb.get_num_threads()
    nb.set_num_threads(n)  # thread-local in Numba: other Python threads keep theirs
    try:
        with nb.parallel_chunksize(CHUNK):
            _integrate(mu, 1.0 / sp, origins, directions, METHODS.index(method), step, lo, hi, fast, out)
    finally:
        nb.set_num_threads(before)

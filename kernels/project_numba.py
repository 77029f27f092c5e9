"""Numba implementation of the projector: the independent cross-check.

Same conventions and modes as :mod:`kernels.project_warp`, but a different
formulation: every voxel's bin is computed directly from three per-axis
tables of exact int64 fixed-point terms (no incremental walk, no run
accumulator), loops run in memory order, and the cores each fill a private
``(S, D)`` pair (float64 partial sums) that is summed at the end.  Bins therefore agree exactly with
the Warp kernels; float sums agree to rounding of a different summation
order, and ``fixed`` sums agree bit for bit.

Chunks are fixed ranges of absolute slice index, so a crop (``box``) visits
each chunk's voxels in the same order as the full volume does: skipping
zero-weight voxels leaves float sums bit-identical.
"""

from __future__ import annotations

import os

import numba as nb
import numpy as np

if "NUMBA_THREADING_LAYER" not in os.environ:
    # OpenMP worker threads spin-wait between parallel regions: on this shared 2-core
    # machine one tiny render took 74 ms with 'omp' and 0.6 ms with 'workqueue'
    # (bench/RESULTS.md).  Set NUMBA_THREADING_LAYER to choose another layer; note
    # that 'workqueue' must not be entered from several Python threads at once.
    nb.config.THREADING_LAYER = "workqueue"

from synxray.geometry import FRAC_BITS

__all__ = ["axis_terms", "accumulate", "intensity"]

_SHIFT = FRAC_BITS + 1


def axis_terms(q: np.ndarray, shape: tuple) -> tuple[np.ndarray, ...]:
    """Per-axis int64 terms ``(xi, yi, xj, yj, xk, yk)`` whose sums give the fixed-point x', y'."""
    n, h, w = shape
    z2 = 2 * np.arange(n, dtype=np.int64) - (n - 1)
    x2 = 2 * np.arange(h, dtype=np.int64) - (h - 1)
    y2 = 2 * np.arange(w, dtype=np.int64) - (w - 1)
    return (q[0, 2] * z2, q[1, 2] * z2, q[0, 0] * x2, q[1, 0] * x2, q[0, 1] * y2, q[1, 1] * y2)


@nb.njit(parallel=True, cache=True, nogil=True)
def _nearest(vol, wtab, xi, yi, xj, yj, xk, yk, H, W, nchunks, box, count):
    n = vol.shape[0]
    i0, i1, j0, j1, k0, k1 = box
    # per-thread partial sums in float64: float32 roundings only once, at the end
    s_priv = np.zeros((nchunks, H * W), dtype=np.float64)
    d_priv = np.zeros((nchunks, H * W), dtype=np.int32)
    xoff = np.int64(H) << FRAC_BITS
    yoff = np.int64(W) << FRAC_BITS
    per = (n + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        sp = s_priv[ch]
        dp = d_priv[ch]
        for i in range(max(i0, ch * per), min(i1, (ch + 1) * per)):
            for j in range(j0, j1):
                bx = xi[i] + xj[j] + xoff
                by = yi[i] + yj[j] + yoff
                for k in range(k0, k1):
                    wv = wtab[vol[i, j, k]]
                    if count == 0 and wv == 0.0:
                        continue
                    tx = bx + xk[k]
                    ty = by + yk[k]
                    if tx < 0 or ty < 0:
                        continue
                    r = tx >> _SHIFT
                    c = ty >> _SHIFT
                    if r >= H or c >= W:
                        continue
                    b = r * W + c
                    sp[b] += wv
                    if count != 0:
                        dp[b] += 1
    S = np.zeros(H * W, dtype=np.float64)
    D = np.zeros(H * W, dtype=np.int32)
    for ch in range(nchunks):
        S += s_priv[ch]
        D += d_priv[ch]
    return S.astype(np.float32), D


@nb.njit(cache=True, inline="always")
def _floor_split(pos, den):
    q = (pos + den) // den - 1
    return q, pos - q * den


@nb.njit(cache=True, inline="always")
def _corner(ar, ac, dr, dc):
    ar0 = 65536 - ar
    a11 = (ar * ac) >> 16
    a01 = (ar0 * ac) >> 16
    if dr == 0:
        return a01 if dc == 1 else ar0 - a01
    return a11 if dc == 1 else ar - a11


@nb.njit(parallel=True, cache=True, nogil=True)
def _general(vol, wtab, xi, yi, xj, yj, xk, yk, subx, suby, s, bilinear, fixed, H, W, nchunks, box, count, S_like,
             acc):
    # S_like: dtype of the result (float32, float64, or int64 for fixed point); acc: dtype of the
    # per-thread sums (float64 for float results: float32 roundings only once, at the end)
    n = vol.shape[0]
    i0, i1, j0, j1, k0, k1 = box
    s_priv = np.zeros((nchunks, H * W), dtype=acc.dtype)
    d_priv = np.zeros((nchunks, H * W), dtype=acc.dtype)
    den = np.int64(s) << (FRAC_BITS + 1)
    hx = H if bilinear == 0 else H - 1
    wy = W if bilinear == 0 else W - 1
    xoff = np.int64(s * hx) << FRAC_BITS
    yoff = np.int64(s * wy) << FRAC_BITS
    nsub = subx.shape[0]
    per = (n + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        sp = s_priv[ch]
        dp = d_priv[ch]
        for i in range(max(i0, ch * per), min(i1, (ch + 1) * per)):
            for j in range(j0, j1):
                for k in range(k0, k1):
                    wv = wtab[vol[i, j, k]]
                    if count == 0 and wv == 0:
                        continue
                    bx = s * (xi[i] + xj[j] + xk[k]) + xoff
                    by = s * (yi[i] + yj[j] + yk[k]) + yoff
                    for m in range(nsub):
                        px = bx + subx[m]
                        py = by + suby[m]
                        if bilinear == 0:
                            if px < 0 or py < 0:
                                continue
                            r = px // den
                            c = py // den
                            if r >= H or c >= W:
                                continue
                            b = r * W + c
                            if fixed:
                                sp[b] += wv * 65536
                                if count != 0:
                                    dp[b] += 65536
                            else:
                                sp[b] += wv
                                if count != 0:
                                    dp[b] += 1.0
                        else:
                            if px < -den or py < -den:
                                continue
                            r0, remr = _floor_split(px, den)
                            c0, remc = _floor_split(py, den)
                            if fixed:
                                ar = (remr * 65536) // den
                                ac = (remc * 65536) // den
                            else:
                                fr = np.float64(remr) / np.float64(den)
                                fc = np.float64(remc) / np.float64(den)
                            for dr in range(2):
                                rr = r0 + dr
                                if rr < 0 or rr >= H:
                                    continue
                                for dc in range(2):
                                    cc = c0 + dc
                                    if cc < 0 or cc >= W:
                                        continue
                                    b = rr * W + cc
                                    if fixed:
                                        a = _corner(ar, ac, dr, dc)
                                        if a > 0:
                                            sp[b] += wv * a
                                            if count != 0:
                                                dp[b] += a
                                    else:
                                        a = (1.0 - fr if dr == 0 else fr) * (1.0 - fc if dc == 0 else fc)
                                        if a > 0.0:
                                            sp[b] += a * wv
                                            if count != 0:
                                                dp[b] += a
    S = np.zeros(H * W, dtype=acc.dtype)
    D = np.zeros(H * W, dtype=acc.dtype)
    for ch in range(nchunks):
        S += s_priv[ch]
        D += d_priv[ch]
    return S.astype(S_like.dtype), D.astype(S_like.dtype)


def accumulate(vol: np.ndarray, wtab: np.ndarray, q: np.ndarray, detector_shape: tuple,
               nchunks: int | None = None, *, method: str = "direct", count: bool = True, box=None,
               splat: str = "nearest", supersample: int = 1, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Flat ``S`` and ``D`` of one view; see :func:`kernels.project_warp.accumulate`.

    ``method`` is ``"direct"`` (nearest, float32 S and int32 D: the thesis-exact
    default), ``"splat"`` (float sums of ``dtype``, bilinear and/or
    supersampled) or ``"fixed"`` (int64, units as in the Warp kernel).
    ``wtab`` must be float32, float64 or int64 to match.  ``nchunks`` is the
    number of private accumulators (default: Numba's thread count); the
    Warp ``lines`` method maps to ``direct`` here.

    Float sums of either dtype are formed in float64 per thread and rounded
    to ``dtype`` once at the end (the Warp kernels instead block float32 sums
    in 64-voxel slabs: cheaper atomics on a GPU); both keep 2048-deep rays
    within 1e-5 of float64.
    """
    from synxray.kernels.project_warp import sub_offsets

    H, W = detector_shape
    n, h, w = vol.shape
    if nchunks is None:
        nchunks = nb.get_num_threads()
    nchunks = int(max(1, min(nchunks, n)))
    if box is None:
        box = ((0, n), (0, h), (0, w))
    flat_box = np.array([v for b in box for v in b], dtype=np.int64)
    terms = axis_terms(q, vol.shape)
    if method in ("direct", "lines"):
        return _nearest(vol, wtab, *terms, int(H), int(W), nchunks, flat_box, int(count))
    if method not in ("splat", "fixed"):
        raise ValueError(f"unknown method {method!r}; choose one of direct, splat, fixed")
    subx, suby = sub_offsets(q, int(supersample))
    like = np.zeros(1, dtype=np.int64 if method == "fixed" else dtype)
    acc = np.zeros(1, dtype=np.int64 if method == "fixed" else np.float64)
    return _general(vol, wtab, *terms, subx, suby, np.int64(supersample), int(splat == "bilinear"),
                    method == "fixed", int(H), int(W), nchunks, flat_box, int(count), like, acc)


@nb.njit(cache=True, nogil=True)
def _intensity(S, D, lam, out):
    flat = out.reshape(-1)
    for t in range(flat.size):
        d = D[t]
        flat[t] = lam * S[t] / np.float32(d) if d > 0 else np.float32(0.0)


@nb.njit(cache=True, nogil=True)
def _intensity_ratio(S, D, scale, out):
    flat = out.reshape(-1)
    for t in range(flat.size):
        d = np.float64(D[t])
        flat[t] = np.float32(scale * np.float64(S[t]) / d) if d > 0.0 else np.float32(0.0)


def intensity(S: np.ndarray, D: np.ndarray, lam: float, out: np.ndarray, scale: float | None = None) -> None:
    """``out[r, c] = lam * S / D`` in float32, 0 where ``D == 0``; see the Warp ``intensity``."""
    if S.dtype == np.float32 and D.dtype == np.int32 and scale is None:
        _intensity(S, D, np.float32(lam), out)
    else:
        _intensity_ratio(S, D, float(lam if scale is None else scale), out)


@nb.njit(cache=True, nogil=True)
def _box_of(vol, nonzero):
    n, h, w = vol.shape
    lo = np.array([n, h, w], dtype=np.int64)
    hi = np.zeros(3, dtype=np.int64)
    for i in range(n):
        for j in range(h):
            for k in range(w):
                if nonzero[vol[i, j, k]]:
                    lo[0] = min(lo[0], i)
                    hi[0] = max(hi[0], i + 1)
                    lo[1] = min(lo[1], j)
                    hi[1] = max(hi[1], j + 1)
                    lo[2] = min(lo[2], k)
                    hi[2] = max(hi[2], k + 1)
    return lo, hi


def nonzero_box(vol: np.ndarray, weights: np.ndarray) -> tuple:
    """Half-open index box ``((i0, i1), (j0, j1), (k0, k1))`` of the voxels whose weight is non-zero.

    One pass over the volume without a temporary mask; all ``(0, 0)`` when
    every weight is zero.
    """
    lo, hi = _box_of(vol, np.asarray(weights) != 0)
    if hi[0] == 0:
        return ((0, 0), (0, 0), (0, 0))
    return tuple((int(a), int(b)) for a, b in zip(lo, hi))

"""Numba implementation of the C-arm projector: the independent cross-check of :mod:`kernels.cone_warp`.

Same functions and arguments (NumPy arrays instead of Warp arrays), a
different formulation: the slices are split into one chunk per thread, each
chunk splats into a private accumulator, and the private arrays are summed at
the end (no atomics).  The projective map is the same sum of per-axis float64
terms, added in the same order, so nearest bins agree exactly with the Warp
kernels; float32 sums agree to rounding of a different summation order.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["accumulate_lut", "accumulate_attenuation", "finish_lut", "finish_attenuation", "accumulator_size",
           "upload_tables"]


@nb.njit(inline="always", nogil=True)
def _splat(out, r, c, val, H, W, bilinear):
    # out is padded by one pixel on every side, (H + 2) x (W + 2): the 4 bilinear
    # neighbours of any in-range position are then in the array, with no per-corner tests
    Wp = W + 2
    if not bilinear:
        rf = math.floor(r + 0.5)
        cf = math.floor(c + 0.5)
        if rf >= 0.0 and cf >= 0.0 and rf < H and cf < W:
            out[(int(rf) + 1) * Wp + int(cf) + 1] += val
        return
    rf = math.floor(r)
    cf = math.floor(c)
    if rf >= -1.0 and cf >= -1.0 and rf < H and cf < W:
        fr = np.float32(r - rf)
        fc = np.float32(c - cf)
        b = (int(rf) + 1) * Wp + int(cf) + 1
        one = np.float32(1.0)
        top = val * (one - fr)
        bot = val * fr
        out[b] += top * (one - fc)
        out[b + 1] += top * fc
        out[b + Wp] += bot * (one - fc)
        out[b + Wp + 1] += bot * fc


@nb.njit(cache=True, nogil=True)
def _crop_sum(priv, H, W):
    # sum the private padded accumulators and drop the border
    out = np.zeros(H * W, dtype=np.float32)
    Wp = W + 2
    for ch in range(priv.shape[0]):
        for r in range(H):
            for c in range(W):
                out[r * W + c] += priv[ch, (r + 1) * Wp + c + 1]
    return out


@nb.njit(parallel=True, cache=True, nogil=True)
def _lut(gray, wtab, t0, t1, t2, s0, s1, s2, H, W, bilinear, wscale, nchunks):
    n, h, w = gray.shape
    ns, hs = n * s0, h * s1
    sp = np.zeros((nchunks, (H + 2) * (W + 2)), dtype=np.float32)
    dp = np.zeros((nchunks, (H + 2) * (W + 2)), dtype=np.float32)
    per = (ns + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        S = sp[ch]
        D = dp[ch]
        for I in range(ch * per, min(ns, (ch + 1) * per)):
            i = I // s0
            for J in range(hs):
                j = J // s1
                b0 = t0[I, 0] + t1[J, 0]
                b1 = t0[I, 1] + t1[J, 1]
                b2 = t0[I, 2] + t1[J, 2]
                for k in range(w):
                    g = wtab[gray[i, j, k]]
                    for K in range(k * s2, (k + 1) * s2):
                        d = b2 + t2[K, 2]
                        if d <= 0.0:
                            continue
                        inv = 1.0 / d
                        r = (b0 + t2[K, 0]) * inv
                        c = (b1 + t2[K, 1]) * inv
                        fw = np.float32(wscale * inv * inv)
                        _splat(S, r, c, g * fw, H, W, bilinear)
                        _splat(D, r, c, fw, H, W, bilinear)
    return _crop_sum(sp, H, W), _crop_sum(dp, H, W)


@nb.njit(parallel=True, cache=True, nogil=True)
def _attenuation(mu, extents, t0, t1, t2, s0, s1, s2, H, W, bilinear, nchunks):
    n, h, w = mu.shape
    ns, hs = n * s0, h * s1
    ap = np.zeros((nchunks, (H + 2) * (W + 2)), dtype=np.float32)
    per = (ns + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        A = ap[ch]
        for I in range(ch * per, min(ns, (ch + 1) * per)):
            i = I // s0
            for J in range(hs):
                j = J // s1
                line = i * h + j
                b0 = t0[I, 0] + t1[J, 0]
                b1 = t0[I, 1] + t1[J, 1]
                b2 = t0[I, 2] + t1[J, 2]
                for k in range(extents[line, 0], extents[line, 1]):
                    v = mu[i, j, k]
                    if v == 0.0:
                        continue
                    for K in range(k * s2, (k + 1) * s2):
                        d = b2 + t2[K, 2]
                        if d <= 0.0:
                            continue
                        inv = 1.0 / d
                        _splat(A, (b0 + t2[K, 0]) * inv, (b1 + t2[K, 1]) * inv, v * np.float32(inv * inv), H, W,
                               bilinear)
    return _crop_sum(ap, H, W)


def _chunks(ns: int) -> int:
    return int(max(1, min(nb.get_num_threads() * 2, ns)))


def accumulator_size(detector_shape) -> int:
    """Length of the flat accumulators this backend fills: ``H * W`` (the padding stays private)."""
    return int(detector_shape[0]) * int(detector_shape[1])


def accumulate_lut(gray, wtab, tables, supersample, shape, detector_shape, bilinear, wscale, S, D) -> None:
    """Fill flat float32 ``S`` and ``D`` (H * W,) with one view (overwritten); see :mod:`kernels.cone_warp`.

    ``gray`` may be flat or (n, h, w) uint8; ``tables`` NumPy float64 (L, 3).
    """
    n, h, w = shape
    H, W = detector_shape
    s0, s1, s2 = (int(s) for s in supersample)
    s, d = _lut(np.asarray(gray).reshape(n, h, w), wtab, *tables, s0, s1, s2, int(H), int(W), bool(bilinear),
                float(wscale), _chunks(n * s0))
    S[:] = s
    D[:] = d


def accumulate_attenuation(mu, extents, tables, supersample, shape, detector_shape, bilinear, A) -> None:
    """Fill flat float32 ``A`` with one view's ``mu / d**2`` (overwritten); see :mod:`kernels.cone_warp`."""
    n, h, w = shape
    H, W = detector_shape
    s0, s1, s2 = (int(s) for s in supersample)
    A[:] = _attenuation(np.asarray(mu).reshape(n, h, w), extents, *tables, s0, s1, s2, int(H), int(W),
                        bool(bilinear), _chunks(n * s0))


@nb.njit(cache=True, nogil=True)
def _finish_lut(S, D, lam, extra, image):
    for t in range(image.size):
        d = D[t]
        v = lam * S[t] / d if d > 0 else np.float32(0.0)
        e = extra[t]
        if e > 0:
            a = np.float32(1.0) - np.float32(math.exp(-e))
            v = v * (np.float32(1.0) - a) + np.float32(255.0) * a
        image[t] = v


def finish_lut(S, D, lam, detector_shape, extra, image) -> None:
    """``image = lam * S / D`` (0 where ``D == 0``), then the needle composite; all flat float32."""
    _finish_lut(S, D, np.float32(lam), extra, image)


def finish_attenuation(A, scale, detector_shape, extra, image, integral) -> None:
    """``integral = A * scale + extra`` and ``image = exp(-integral)``; all flat float32."""
    np.multiply(A, scale, out=integral)
    integral += extra
    np.exp(-integral, out=image)


def upload_tables(tables, device="cpu") -> tuple:
    """The tables as C-contiguous float64 NumPy arrays (the Numba backend's 'device' is the host)."""
    return tuple(np.ascontiguousarray(t, dtype=np.float64) for t in tables)

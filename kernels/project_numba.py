"""Numba implementation of the projector: the independent cross-check.

Same signature and conventions as :mod:`kernels.project_warp`, but a different
formulation: every voxel's bin is computed directly from three per-axis
tables of exact int64 fixed-point terms (no incremental walk, no run
accumulator), loops run in memory order, and the two cores each fill a private
``(S, D)`` pair that is summed at the end.  Bins therefore agree exactly with
the Warp kernel; ``S`` agrees to float32 rounding of a different summation
order.
"""

from __future__ import annotations

import numba as nb
import numpy as np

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
def _accumulate(vol, wtab, xi, yi, xj, yj, xk, yk, H, W, nchunks):
    n, h, w = vol.shape
    s_priv = np.zeros((nchunks, H * W), dtype=np.float32)
    d_priv = np.zeros((nchunks, H * W), dtype=np.int32)
    xoff = np.int64(H) << FRAC_BITS
    yoff = np.int64(W) << FRAC_BITS
    per = (n + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        sp = s_priv[ch]
        dp = d_priv[ch]
        for i in range(ch * per, min(n, (ch + 1) * per)):
            for j in range(h):
                bx = xi[i] + xj[j] + xoff
                by = yi[i] + yj[j] + yoff
                for k in range(w):
                    tx = bx + xk[k]
                    ty = by + yk[k]
                    if tx < 0 or ty < 0:
                        continue
                    r = tx >> _SHIFT
                    c = ty >> _SHIFT
                    if r >= H or c >= W:
                        continue
                    b = r * W + c
                    sp[b] += wtab[vol[i, j, k]]
                    dp[b] += 1
    S = np.zeros(H * W, dtype=np.float32)
    D = np.zeros(H * W, dtype=np.int32)
    for ch in range(nchunks):
        S += s_priv[ch]
        D += d_priv[ch]
    return S, D


def accumulate(vol: np.ndarray, wtab: np.ndarray, q: np.ndarray, detector_shape: tuple,
               nchunks: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flat ``S`` (float32) and ``D`` (int32) of one view; see :mod:`kernels.project_warp`."""
    H, W = detector_shape
    if nchunks is None:
        nchunks = nb.get_num_threads()
    terms = axis_terms(q, vol.shape)
    return _accumulate(vol, wtab, *terms, int(H), int(W), int(max(1, min(nchunks, vol.shape[0]))))


@nb.njit(cache=True, nogil=True)
def _intensity(S, D, lam, out):
    flat = out.reshape(-1)
    for t in range(flat.size):
        d = D[t]
        flat[t] = lam * S[t] / np.float32(d) if d > 0 else np.float32(0.0)


def intensity(S: np.ndarray, D: np.ndarray, lam: float, out: np.ndarray) -> None:
    """``out[r, c] = lam * S / D`` in float32, 0 where ``D == 0``."""
    _intensity(S, D, np.float32(lam), out)

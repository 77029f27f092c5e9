"""The thesis's Algorithm 1 and 2, literally: a dictionary of lists, a fresh LUT per key.

For small volumes only (pure Python, about a microsecond per voxel and a LUT
build per bin).  It keeps the published method as the yardstick for the
kernels, in its own formulation: plain float64 ``M @ coords`` and
``floor(c + 0.5)`` as the thesis writes them (no fixed point), Algorithm 1
registering every voxel's value under its bin key, Algorithm 2 building
``LUT_p`` with ``p = lam / d`` for each key and summing ``val * LUT_p[val]``.

The kernels bin in exact int64 fixed point (:mod:`synxray.parallel.rotation`); the two
can disagree only for a voxel whose coordinate lies within the fixed-point
error of a bin edge.  Those voxels are counted (``ties``), so a test can
accept the fixed-point bins there and report how many there were.
"""

from __future__ import annotations

import math

import numpy as np

from synxray.kernels.fixed_point import FRAC_BITS

__all__ = ["build_dict", "pixel_values", "project", "tie_window"]


def tie_window(shape) -> float:
    """Distance to a bin edge (voxels) within which float64 and fixed-point bins may differ.

    The fixed-point coordinate is off by at most ``3 * 2**-(FRAC_BITS+1) * max(shape)``
    voxels (:mod:`synxray.parallel.rotation`); float64 adds about 1e-13.  Twice that, plus 1e-12.
    """
    return 2 * 3 * 2.0 ** -(FRAC_BITS + 1) * max(shape) + 1e-12


def _matrix(m) -> np.ndarray:
    m = np.asarray(m)
    if m.dtype.kind != "f" or m.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"project_dict takes the float64 rotation matrix M (3x3 or 4x4), got {m.dtype} {m.shape}")
    return np.asarray(m[:3, :3], dtype=np.float64)


def build_dict(vol: np.ndarray, m: np.ndarray, detector_shape: tuple):
    """Algorithm 1: ``{(row, col): [pixel values]}`` over every voxel on the detector.

    Parameters
    ----------
    vol : ndarray (n, h, w) uint8
    m : ndarray (3, 3) or (4, 4) float64
        ``M = Rx(tx) @ Ry(ty)`` (:func:`synxray.parallel.rotation.rotation_matrix`).
    detector_shape : (H, W)

    Returns
    -------
    table : dict
    dropped : int
        Voxels whose bin misses the detector.
    ties : int
        Voxels within :func:`tie_window` of a bin edge in row or column.
    near_ties : ndarray (H, W) bool
        Bins within one bin of a tie voxel's bin: the only bins where the
        fixed-point kernels may hold other voxels than this reference.
    """
    n, h, w = vol.shape
    H, W = detector_shape
    m = _matrix(m)
    eps = tie_window(vol.shape)
    table: dict = {}
    dropped = 0
    ties = 0
    near = np.zeros((H, W), dtype=bool)
    for i in range(n):
        z = i - (n - 1) / 2.0
        for j in range(h):
            x = j - (h - 1) / 2.0
            for k in range(w):
                y = k - (w - 1) / 2.0
                # c = M @ (x, y, z); bins floor(c + 0.5) on the centred detector
                cr = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + (H - 1) / 2.0 + 0.5
                cc = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + (W - 1) / 2.0 + 0.5
                r = math.floor(cr)
                c = math.floor(cc)
                if min(cr - r, r + 1 - cr, cc - c, c + 1 - cc) < eps:
                    ties += 1
                    near[max(0, r - 1) : max(0, r + 2), max(0, c - 1) : max(0, c + 2)] = True
                if not (0 <= r < H and 0 <= c < W):
                    dropped += 1
                    continue
                key = (r, c)
                val = int(vol[i, j, k])
                if key not in table:
                    table[key] = [val]
                else:
                    table[key].append(val)
    return table, dropped, ties, near


def pixel_values(values: list, lut, lam: float) -> float:
    """Algorithm 2 for one key: build ``LUT_p`` with ``p = lam / d`` and sum ``val * LUT_p[val]``."""
    d = len(values)
    p = lam / d
    lut_p = lut.table(p)  # a fresh table per key, as published
    sumval = 0.0
    for val in values:
        sumval = sumval + val * lut_p[val]
    return sumval


def project(vol: np.ndarray, m: np.ndarray, detector_shape: tuple, lut, lam: float, *, info: bool = False):
    """Image, counts and weight sums of one view by the dictionary method.

    Returns
    -------
    I : ndarray (H, W) float64
        Algorithm 2's pixel values (0 for keys never created).
    D : ndarray (H, W) int64
        ``len(values)`` per key.
    S : ndarray (H, W) float64
        ``sum(val * LUT_1[val])`` per key, so that ``I = lam * S / D``.
    info : dict, only with ``info=True``
        ``{"dropped": voxels off the detector, "ties": voxels at a bin edge,
        "near_ties": (H, W) bool mask of the bins those voxels may fall in}``.
    """
    H, W = detector_shape
    I = np.zeros((H, W), dtype=np.float64)
    D = np.zeros((H, W), dtype=np.int64)
    S = np.zeros((H, W), dtype=np.float64)
    lut1 = lut.table(1.0)
    table, dropped, ties, near = build_dict(vol, m, detector_shape)
    for (r, c), values in table.items():
        I[r, c] = pixel_values(values, lut, lam)
        D[r, c] = len(values)
        S[r, c] = sum(val * lut1[val] for val in values)
    if info:
        return I, D, S, {"dropped": dropped, "ties": ties, "near_ties": near}
    return I, D, S

"""The thesis's Algorithm 1 and 2, literally: a dictionary of lists, a fresh LUT per key.

For small volumes only (pure Python, about a microsecond per voxel and a LUT
build per bin).  It keeps the published method as the yardstick for the
kernels: Algorithm 1 registers every voxel's value under its bin key,
Algorithm 2 builds ``LUT_p`` with ``p = lam / d`` for each key and sums
``val * LUT_p[val]``.  Bins use the SPEC's exact integer rounding
(:func:`synxray.geometry.bin_fixed`).
"""

from __future__ import annotations

import numpy as np

from synxray.geometry import bin_fixed

__all__ = ["build_dict", "pixel_values", "project"]


def build_dict(vol: np.ndarray, q: np.ndarray, detector_shape: tuple) -> dict:
    """Algorithm 1: ``{(row, col): [pixel values]}`` over every voxel on the detector."""
    n, h, w = vol.shape
    H, W = detector_shape
    ii, jj, kk = np.meshgrid(np.arange(n), np.arange(h), np.arange(w), indexing="ij")
    rows, cols = bin_fixed(q, vol.shape, detector_shape, ii.ravel(), jj.ravel(), kk.ravel())
    pixels = vol.ravel().tolist()
    table: dict = {}
    for r, c, val in zip(rows.tolist(), cols.tolist(), pixels):
        if not (0 <= r < H and 0 <= c < W):
            continue
        key = (r, c)
        if key not in table:
            table[key] = [val]
        else:
            table[key].append(val)
    return table


def pixel_values(values: list, lut, lam: float) -> float:
    """Algorithm 2 for one key: build ``LUT_p`` with ``p = lam / d`` and sum ``val * LUT_p[val]``."""
    d = len(values)
    p = lam / d
    lut_p = lut.table(p)  # a fresh table per key, as published
    sumval = 0.0
    for val in values:
        sumval = sumval + val * lut_p[val]
    return sumval


def project(vol: np.ndarray, q: np.ndarray, detector_shape: tuple, lut, lam: float):
    """Image, counts and weight sums of one view by the dictionary method.

    Returns
    -------
    I : ndarray (H, W) float64
        Algorithm 2's pixel values (0 for keys never created).
    D : ndarray (H, W) int64
        ``len(values)`` per key.
    S : ndarray (H, W) float64
        ``sum(val * LUT_1[val])`` per key, so that ``I = lam * S / D``.
    """
    H, W = detector_shape
    I = np.zeros((H, W), dtype=np.float64)
    D = np.zeros((H, W), dtype=np.int64)
    S = np.zeros((H, W), dtype=np.float64)
    lut1 = lut.table(1.0)
    for (r, c), values in build_dict(vol, q, detector_shape).items():
        I[r, c] = pixel_values(values, lut, lam)
        D[r, c] = len(values)
        S[r, c] = sum(val * lut1[val] for val in values)
    return I, D, S

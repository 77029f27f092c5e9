"""The fixed-point convention the binning kernels share (SPEC 2): fractional bits of the matrix."""

from __future__ import annotations

import numpy as np

__all__ = ["FRAC_BITS", "fixed_matrix"]

#: Fractional bits of the fixed-point matrix.
FRAC_BITS = 32


def fixed_matrix(m: np.ndarray) -> np.ndarray:
    """Rows 0 and 1 of the 3x3 part of ``m`` as int64 in units of ``2**-FRAC_BITS``.

    Returns
    -------
    numpy.ndarray, shape (2, 3), int64
        ``q[r, c]`` multiplies the doubled centred coordinate of axis c, where
        c = 0 is x (rows), 1 is y (columns), 2 is z (slices).
    """
    return np.round(np.asarray(m, dtype=np.float64)[:2, :3] * float(1 << FRAC_BITS)).astype(np.int64)

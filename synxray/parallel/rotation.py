"""Rotation matrix and the exact integer binning of SPEC section 2.

Conventions
-----------
Voxel ``(i, j, k)`` = (slice, row, column) of a volume ``[n, h, w]`` has centred
coordinates ``x = j - (h-1)/2``, ``y = k - (w-1)/2``, ``z = i - (n-1)/2`` (voxel
units).  ``M = Rx(tx) @ Ry(ty)`` (Ry first), right-handed, angles in degrees.
At (0, 0) rays run along axis 0.  A voxel goes to detector bin
``row = floor(x' + (H-1)/2 + 0.5)``, ``col = floor(y' + (W-1)/2 + 0.5)``.

Precision
---------
``M`` is built in float64 (cos/sin exact at multiples of 90 degrees) and then
quantised to int64 fixed point with ``FRAC_BITS`` fractional bits.  Every
backend computes ``2 * 2**FRAC_BITS * x'`` exactly in int64 from the integer
doubled coordinates ``2x = 2j - (h-1)``, and the bin with one shift.  So bins
agree bit for bit between Warp (CPU and CUDA), Numba and the dictionary
reference, and an incremental walk along a line is exact.  The price is a
coordinate error of at most ``3 * 2**-(FRAC_BITS+1) * max(n, h, w)`` voxels
(1.8e-7 voxel for 512^3), far below anything the floor can see except at
angles that put a voxel within that distance of a bin edge.
"""

from __future__ import annotations

import math

import numpy as np

from synxray.kernels.fixed_point import FRAC_BITS

__all__ = ["rotation_matrix", "walk_axis", "bin_fixed", "MAX_AXIS"]
#: Largest volume axis the fixed-point range supports (|X| stays below 2**62).
MAX_AXIS = 1 << 20


def _cos_sin(deg: float) -> tuple[float, float]:
    """cos and sin of an angle in degrees, exact at multiples of 90."""
    deg = math.fmod(float(deg), 360.0)
    if deg < 0:
        deg += 360.0
    exact = {0.0: (1.0, 0.0), 90.0: (0.0, 1.0), 180.0: (-1.0, 0.0), 270.0: (0.0, -1.0), 360.0: (1.0, 0.0)}
    if deg in exact:
        return exact[deg]
    r = math.radians(deg)
    return math.cos(r), math.sin(r)


def rotation_matrix(tx: float, ty: float) -> np.ndarray:
    """Homogeneous 4x4 matrix ``M = Rx(tx) @ Ry(ty)`` in float64 (SPEC 2).

    Parameters
    ----------
    tx, ty : float
        Angles in degrees about the row axis (x) and the column axis (y); any
        finite real value, reduced modulo 360.

    Returns
    -------
    numpy.ndarray, shape (4, 4), float64
        Acts on column vectors ``(x, y, z, 1)``.
    """
    if not (math.isfinite(tx) and math.isfinite(ty)):
        raise ValueError(f"angles must be finite numbers of degrees, got ({tx}, {ty})")
    cx, sx = _cos_sin(tx)
    cy, sy = _cos_sin(ty)
    rx = np.array([[1, 0, 0, 0], [0, cx, -sx, 0], [0, sx, cx, 0], [0, 0, 0, 1]], dtype=np.float64)
    ry = np.array([[cy, 0, sy, 0], [0, 1, 0, 0], [-sy, 0, cy, 0], [0, 0, 0, 1]], dtype=np.float64)
    return rx @ ry


def walk_axis(m: np.ndarray) -> int:
    """Volume axis (0 slice, 1 row, 2 column) most aligned with the ray direction.

    The ray direction in volume coordinates is row 2 of M; along that axis
    the detector bin changes least often, so a line walk flushes least.
    """
    # volume axis 0 is z (column 2 of M), 1 is x (column 0), 2 is y (column 1)
    comp = np.abs(np.asarray(m)[2, [2, 0, 1]])
    return int(np.argmax(comp))


def bin_fixed(q: np.ndarray, shape: tuple, detector_shape: tuple, i, j, k):
    """Detector (row, col) of voxels by exact integer arithmetic (NumPy, any broadcastable ints).

    Bins outside the detector are not filtered here; callers drop them.
    """
    n, h, w = shape
    H, W = detector_shape
    x2 = 2 * np.asarray(j, dtype=np.int64) - (h - 1)
    y2 = 2 * np.asarray(k, dtype=np.int64) - (w - 1)
    z2 = 2 * np.asarray(i, dtype=np.int64) - (n - 1)
    X = q[0, 0] * x2 + q[0, 1] * y2 + q[0, 2] * z2
    Y = q[1, 0] * x2 + q[1, 1] * y2 + q[1, 2] * z2
    s = FRAC_BITS + 1
    # floor((X + H * 2**F) / 2**(F+1)); >> on int64 numpy is an arithmetic (floor) shift
    row = (X + (np.int64(H) << FRAC_BITS)) >> s
    col = (Y + (np.int64(W) << FRAC_BITS)) >> s
    return row, col

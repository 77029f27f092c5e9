import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from synxray.kernels.fixed_point import FRAC_BITS, fixed_matrix
from synxray.parallel.rotation import bin_fixed, rotation_matrix, walk_axis


def _rx(t):
    c, s = math.cos(math.radians(t)), math.sin(math.radians(t))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(t):
    c, s = math.cos(math.radians(t)), math.sin(math.radians(t))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@given(st.floats(-720, 720), st.floats(-720, 720))
def test_matrix_is_rx_times_ry(tx, ty):
    m = rotation_matrix(tx, ty)
    np.testing.assert_allclose(m[:3, :3], _rx(tx) @ _ry(ty), atol=1e-12)
    np.testing.assert_allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-12)
    assert m[3].tolist() == [0, 0, 0, 1] and m[:3, 3].tolist() == [0, 0, 0]


@pytest.mark.parametrize("deg", [90, 180, 270, -90, 360, 450, -720])
def test_exact_at_right_angles(deg):
    m = rotation_matrix(deg, 0.0)
    assert set(np.unique(m)) <= {-1.0, 0.0, 1.0}
    assert m[1, 1] == round(math.cos(math.radians(deg)))


def test_ry_applied_first():
    # +x turned by ty = 90 about y goes to -z, then tx = 90 about x takes -z to +y
    p = np.array([1.0, 0, 0, 1])
    q = rotation_matrix(90, 90) @ p
    np.testing.assert_allclose(q[:3], [0, 1, 0], atol=0)


def test_walk_axis_follows_the_rays():
    assert walk_axis(rotation_matrix(0, 0)) == 0
    assert walk_axis(rotation_matrix(0, 90)) == 1  # ray turned onto x = rows
    assert walk_axis(rotation_matrix(90, 0)) == 2  # ray turned onto y = columns


@settings(max_examples=200)
@given(
    st.floats(-400, 400, allow_nan=False),
    st.floats(-400, 400, allow_nan=False),
    st.tuples(st.integers(1, 40), st.integers(1, 40), st.integers(1, 40)),
    st.integers(0, 10**6),
)
def test_fixed_point_bins_match_float64_formula(tx, ty, shape, seed):
    # the SPEC formula evaluated in float64, away from rounding ties
    rng = np.random.default_rng(seed)
    n, h, w = shape
    i, j, k = (rng.integers(0, s, 64) for s in shape)
    H, W = h + 3, w + 1
    m = rotation_matrix(tx, ty)
    x = j - (h - 1) / 2
    y = k - (w - 1) / 2
    z = i - (n - 1) / 2
    xr = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + (H - 1) / 2 + 0.5
    yr = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + (W - 1) / 2 + 0.5
    row, col = bin_fixed(fixed_matrix(m), shape, (H, W), i, j, k)
    tie = 3 * max(shape) * 2.0**-(FRAC_BITS) + 1e-9
    ok = (np.abs(xr - np.round(xr)) > tie) & (np.abs(yr - np.round(yr)) > tie)
    np.testing.assert_array_equal(row[ok], np.floor(xr[ok]))
    np.testing.assert_array_equal(col[ok], np.floor(yr[ok]))

"""The shared value checks (synxray._shared.checks) and the demo's tiling (synxray.parallel.demo)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from synxray._shared.checks import check_number
from synxray.parallel.demo import DEMO_ANGLES, SHEET_COLUMNS, tile, view_filename


@pytest.mark.parametrize("v", [3, 2.5, np.float32(0.75), np.int64(7), np.float64(1e-300)])
def test_check_number_returns_a_float_for_finite_reals(v):
    got = check_number(v, "x must be a positive number", positive=True)
    assert type(got) is float and got == float(v)


@pytest.mark.parametrize(
    "v", [True, False, "1", None, 1 + 0j, np.array([1.0]), math.nan, math.inf, -math.inf, np.float32("nan"), 10**400]
)
def test_check_number_refuses_non_numbers_with_the_callers_message(v):
    # a 400-digit int does not fit a float: one ValueError, not an OverflowError
    with pytest.raises(ValueError, match=r"^x must be a number, got "):
        check_number(v, "x must be a number")


def test_check_number_bounds_are_inclusive_and_positive_is_strict():
    assert check_number(0, "m", lo=0, hi=1) == 0.0 and check_number(1, "m", lo=0, hi=1) == 1.0
    for bad in (-1e-9, 1 + 1e-9):
        with pytest.raises(ValueError, match=r"^m, got "):
            check_number(bad, "m", lo=0, hi=1)
    with pytest.raises(ValueError, match=r"^m, got 0$"):
        check_number(0, "m", positive=True)
    assert check_number(-5, "m") == -5.0  # no range asked: any finite number


def test_tile_places_views_row_by_row_and_leaves_missing_tiles_black():
    views = (np.arange(1, 8, dtype=np.uint8)[:, None, None] * np.ones((7, 2, 3), np.uint8)).astype(np.uint8)
    sheet = tile(views, 5)
    assert sheet.shape == (2 * 2, 5 * 3) and sheet.dtype == np.uint8
    for v in range(7):
        r, c = divmod(v, 5)
        assert (sheet[2 * r : 2 * r + 2, 3 * c : 3 * c + 3] == v + 1).all()
    assert (sheet[2:, 2 * 3 :] == 0).all()  # tiles 7..9 hold no view


def test_demo_angles_fill_the_sheet_and_name_distinct_files():
    assert len(DEMO_ANGLES) == 3 * SHEET_COLUMNS
    assert [ty for _, ty in DEMO_ANGLES[::SHEET_COLUMNS]] == [-30.0, 0.0, 30.0]  # one row per ty
    names = {view_filename(tx, ty) for tx, ty in DEMO_ANGLES}
    assert len(names) == len(DEMO_ANGLES) and view_filename(-60.0, 30.0) == "view_x-060.0_y+030.0.png"

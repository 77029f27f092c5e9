"""Validation rules shared by several layers, each written once: one clear ``ValueError`` per bad value."""

from __future__ import annotations

import math
from numbers import Real

__all__ = ["check_number", "check_window"]


def check_number(v, message: str, *, lo=None, hi=None, positive: bool = False) -> float:
    """``float(v)`` when ``v`` is a finite real number in range; otherwise ``ValueError(f"{message}, got {v!r}")``.

    Parameters
    ----------
    v : object
        The value to check.  Python and NumPy ints and floats pass; ``bool``, strings,
        arrays, NaN, infinities and ints too large for a float do not.
    message : str
        The error's text before ``", got ..."``, e.g. ``"mu_water must be a finite positive number (1/mm)"``.
    lo, hi : float, optional
        Inclusive bounds.
    positive : bool
        Require ``v > 0``.
    """
    ok = not isinstance(v, bool) and isinstance(v, Real)  # NumPy registers its scalars as Real
    if ok:
        try:
            x = float(v)
        except OverflowError:  # an int of hundreds of digits
            ok = False
        else:
            ok = math.isfinite(x) and not (positive and x <= 0)
            ok = ok and (lo is None or x >= lo) and (hi is None or x <= hi)
    if not ok:
        raise ValueError(f"{message}, got {v!r}")
    return x


def check_window(window, units: str) -> tuple[float, float]:
    """``(lo, hi)`` as floats, finite with ``hi > lo``.

    Parameters
    ----------
    window : pair of numbers
        The display or HU window.
    units : str
        How the message names the units, e.g. ``"HU, e.g. (-1000, 1000)"``.
    """
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        raise ValueError(f"window must be (lo, hi) in {units}, got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"window must be (lo, hi) in {units}, finite with hi > lo, got {window!r}")
    return lo, hi

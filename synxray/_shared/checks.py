"""Validation rules shared by several layers, each written once: one clear ``ValueError`` per bad value."""

from __future__ import annotations

import math

__all__ = ["check_window"]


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

"""The thesis's dynamic multi-segment lookup table (SPEC section 4).

The LUT is data: a list of pixel segments ``[lo, hi]`` covering 0..255 and a
value threshold per segment.  Segment k of ``LUT_p`` is
``linspace(V_{k-1} * p, V_k * p, hi - lo + 1)`` with ``V_0 = 0``, so
``LUT_p = p * LUT_1``.  The projector therefore needs only the 256-entry
weight table ``w(g) = g * LUT_1[g]``; a bin's value is ``lam * S / D``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LUT", "THESIS_SEGMENTS", "THESIS_THRESHOLDS", "DEFAULT_LAM"]

#: Pixel segments of the thesis's Table 3 (inclusive bounds).
THESIS_SEGMENTS = ((0, 74), (75, 95), (96, 140), (141, 179), (180, 210), (211, 255))
#: Value thresholds V_k of the thesis's Table 3.
THESIS_THRESHOLDS = (0.13, 0.25, 0.58, 0.83, 1.00, 1.17)
#: Brightness lambda chosen in the thesis (it explored 2.5 to 4.5).
DEFAULT_LAM = 3.6


@dataclass(frozen=True)
class LUT:
    """A multi-segment lookup table.

    Parameters
    ----------
    segments : sequence of (int, int)
        Inclusive gray-value ranges ``(lo, hi)``; together they must cover
        0..255 in order, without gaps or overlaps.
    thresholds : sequence of float
        Value threshold ``V_k`` reached at the top of each segment; finite and
        non-negative.
    """

    segments: tuple = THESIS_SEGMENTS
    thresholds: tuple = THESIS_THRESHOLDS

    def __post_init__(self):
        segs = tuple((int(lo), int(hi)) for lo, hi in self.segments)
        ths = tuple(float(v) for v in self.thresholds)
        if len(segs) == 0:
            raise ValueError("LUT needs at least one segment; pass e.g. segments=[(0, 255)]")
        if len(segs) != len(ths):
            raise ValueError(f"LUT has {len(segs)} segments but {len(ths)} thresholds; give one threshold per segment")
        expect = 0
        for lo, hi in segs:
            if lo != expect or hi < lo:
                raise ValueError(
                    f"LUT segments must cover 0..255 in order without gaps: segment ({lo}, {hi}) "
                    f"should start at {expect} and end at or after its start"
                )
            expect = hi + 1
        if expect != 256:
            raise ValueError(f"LUT segments end at {expect - 1}; the last one must end at 255")
        if not all(np.isfinite(v) and v >= 0 for v in ths):
            raise ValueError(f"LUT thresholds must be finite and non-negative, got {ths}")
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "thresholds", ths)

    def table(self, p: float = 1.0) -> np.ndarray:
        """``LUT_p`` as a float64 array of 256 entries (Eq. 4-5 to 4-7)."""
        out = np.empty(256, dtype=np.float64)
        prev = 0.0
        for (lo, hi), v in zip(self.segments, self.thresholds):
            out[lo : hi + 1] = np.linspace(prev * p, v * p, hi - lo + 1)
            prev = v
        return out

    def weights(self) -> np.ndarray:
        """Weight table ``w(g) = g * LUT_1[g]`` (float64, 256 entries)."""
        return np.arange(256, dtype=np.float64) * self.table(1.0)


def as_lut(lut) -> LUT:
    """Accept ``None`` (thesis table), a :class:`LUT`, or a ``(segments, thresholds)`` pair."""
    if lut is None:
        return LUT()
    if isinstance(lut, LUT):
        return lut
    if isinstance(lut, dict):
        return LUT(**lut)
    if isinstance(lut, (tuple, list)) and len(lut) == 2:
        return LUT(*lut)
    raise TypeError(f"lut must be None, a synxray.LUT or a (segments, thresholds) pair, got {type(lut).__name__}")

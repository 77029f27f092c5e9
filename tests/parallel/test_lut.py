import numpy as np
import pytest

from synxray.parallel.lut import LUT, THESIS_SEGMENTS, THESIS_THRESHOLDS, as_lut


def test_thesis_table_matches_published_segments():
    t = LUT().table(1.0)
    assert t.shape == (256,)
    # Eq. 4-7: the first segment is linspace(0, 0.13, 75)
    np.testing.assert_allclose(t[:75], np.linspace(0.0, 0.13, 75), rtol=0, atol=1e-15)
    # each segment starts at the previous threshold and ends at its own
    prev = 0.0
    for (lo, hi), v in zip(THESIS_SEGMENTS, THESIS_THRESHOLDS):
        assert t[lo] == pytest.approx(prev, abs=1e-15)
        assert t[hi] == pytest.approx(v, abs=1e-15)
        prev = v
    assert np.all(np.diff(t) >= 0)


def test_dynamic_table_scales_with_p():
    lut = LUT()
    np.testing.assert_allclose(lut.table(0.45), 0.45 * lut.table(1.0), rtol=1e-14)


def test_weights_are_gray_times_table():
    w = LUT().weights()
    assert w[0] == 0.0
    assert w[255] == pytest.approx(255 * 1.17)
    assert w[100] == pytest.approx(100 * np.linspace(0.25, 0.58, 45)[100 - 96])


def test_custom_lut_accepted_as_pair_and_dict():
    lut = as_lut(([(0, 127), (128, 255)], [0.5, 1.0]))
    np.testing.assert_allclose(lut.table()[:128], np.linspace(0, 0.5, 128))
    assert as_lut({"segments": [(0, 255)], "thresholds": [2.0]}).table()[255] == 2.0


@pytest.mark.parametrize(
    "segments, thresholds, match",
    [
        ([(0, 100), (102, 255)], [1, 2], "without gaps"),
        ([(0, 100)], [1], "must end at 255"),
        ([(0, 255)], [1, 2], "one threshold per segment"),
        ([(0, 255)], [float("nan")], "finite"),
        ([], [], "at least one segment"),
    ],
)
def test_bad_lut_rejected(segments, thresholds, match):
    with pytest.raises(ValueError, match=match):
        LUT(segments, thresholds)


def test_bad_lut_type():
    with pytest.raises(TypeError, match="lut must be"):
        as_lut(3.0)

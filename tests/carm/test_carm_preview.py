"""The preview policy (synxray.carm.preview) on its own: options, the choice under a budget, the learned times."""

from __future__ import annotations

import numpy as np
import pytest

from synxray.carm import CarmProjector, Geometry
from synxray.carm.preview import PreviewPolicy, preview_options, scaled_detector


def test_options_halve_the_detector_down_to_the_minimum_size():
    assert preview_options(1, 3, (256, 256)) == [(L, f) for L in (1, 2, 3) for f in (1, 2)]
    assert preview_options(0, 1, (512, 300)) == [(L, f) for L in (0, 1) for f in (1, 2)]
    assert preview_options(2, 0, (100, 100)) == [(2, 1)]  # a request under 256 keeps its size
    g = scaled_detector(Geometry(detector_shape=(256, 200), pixel_pitch=(1.0, 1.5)), 2)
    assert g.detector_shape == (128, 100) and g.pixel_pitch == (2.0, 3.0)  # the same field of view


@pytest.mark.parametrize("factor, want", [(2.0, (0, 2)), (8.0, (1, 2))])
def test_an_untried_finer_level_is_predicted_by_the_methods_level_factor(factor, want):
    # (1, 2) fits at 0.1 s; the untried (0, 2) is predicted at 0.2 s (rays, x2) or 0.8 s (a splat, x8) for a
    # budget of 0.5 s: rays try it, a splat stays at level 1 (a 128^2 lut preview at level 0 took seconds)
    pol = PreviewPolicy(factor)
    det = (256, 256)
    opts = preview_options(0, 2, det)
    pol.timing = {(det, (1, 2)): 0.1, (det, (2, 2)): 0.02, (det, (1, 1)): 0.9}
    assert pol.choose(opts, det, 0.5) == want


def test_the_projector_predicts_by_its_method_and_learns_its_own_times():
    hu = np.zeros((32, 32, 32), np.float32)
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(1.0, 1.0))
    assert CarmProjector(hu, model="attenuation", backend="numba").preview_policy.level_factor == 2.0
    lut = CarmProjector(hu, model="lut", backend="numba")
    assert lut.preview_policy.level_factor == 8.0
    pv = lut.preview(g, budget_s=10.0)
    assert lut.preview_policy.estimate((64, 64), (pv.level, 1)) == pytest.approx(pv.seconds)
    with pytest.raises(ValueError, match="level_factor must be a number >= 1"):
        PreviewPolicy(0.5)


@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_a_preview_never_renders_the_native_level_when_a_coarser_one_exists(model):
    # a generous budget would fit level 0 at full size; the preview still stays on level >= 1, while a volume
    # too small for a coarser level previews natively
    hu = np.random.default_rng(0).uniform(-500, 500, (32, 32, 32)).astype(np.float32)
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(1.0, 1.0))
    proj = CarmProjector(hu, model=model, backend="numba")
    assert proj.max_level >= 1
    assert min(L for L, _ in proj.preview_options(g)) == 1
    for _ in range(3):
        pv = proj.preview(g, budget_s=30.0)
        assert pv.level >= 1 and not pv.final
    tiny = CarmProjector(hu[:, :2, :2], model=model, backend="numba")
    assert tiny.max_level == 0 and tiny.preview(g, budget_s=30.0).level == 0


def test_the_time_of_the_coarsest_level_is_not_scaled_by_levels():
    # a lut preview whose every level costs about the same (the new-pose counts dominate: 28 ms at the coarsest
    # level 3, 30 ms at level 2) may try level 1: only the 2 ms above the coarsest level's time scale by 8
    pol = PreviewPolicy(8.0)
    det = (256, 256)
    opts = preview_options(1, 3, det)
    pol.timing = {(det, (3, 1)): 0.028, (det, (2, 1)): 0.030}
    assert pol.choose(opts, det, 0.05) == (1, 1)  # 0.028 + 0.002 * 8 = 0.044 fits 0.05
    assert pol.choose(opts, det, 0.04) == (1, 2)  # 0.044 does not fit 0.04; level 1 at 128^2 (0.011) does
    # without a timed coarsest level the whole time scales, as before
    pol.timing = {(det, (2, 1)): 0.030}
    assert pol.choose(opts, det, 0.05) == (2, 1)


def test_an_option_far_over_budget_decays_slower():
    # each call decays the better over-budget estimates: 3 % for one just over, less the further over it is
    from synxray.carm.preview import DECAY

    pol = PreviewPolicy(8.0)
    det = (256, 256)
    opts = [(1, 1), (2, 1), (3, 1)]
    pol.timing = {(det, (1, 1)): 0.140, (det, (2, 1)): 0.036, (det, (3, 1)): 0.020}
    assert pol.choose(opts, det, 0.035) == (3, 1)
    assert pol.estimate(det, (2, 1)) == pytest.approx(0.036 * DECAY ** (0.035 / 0.036))
    assert pol.estimate(det, (1, 1)) == pytest.approx(0.140 * DECAY**0.25)

"""PreparedVolume: the input kind by dtype (never by value range), the lut air cut in the volume's own window,
and one build shared by every projector and one-shot render of a prepared volume."""

from __future__ import annotations

import numpy as np
import pytest

from synxray.carm import CarmProjector, Geometry, PreparedVolume, render_carm
from synxray.ct.volume import Volume, hu_to_gray

G = Geometry(detector_shape=(20, 24), pixel_pitch=(1.5, 1.5), primary=20.0, secondary=-5.0, sid=200.0, sdd=400.0)


def _hu(shape=(18, 20, 22), seed=0):
    """Air around a body of fat (-150 HU), water and bone."""
    rng = np.random.default_rng(seed)
    hu = np.full(shape, -1000.0, np.float32)
    hu[3:-3, 3:-3, 3:-3] = rng.choice(np.float32([-150.0, -120.0, 0.0, 40.0, 700.0]), size=[n - 6 for n in shape])
    return hu


def test_lut_air_cut_is_taken_in_the_volumes_own_window():
    # a soft-tissue window: fat at -150 HU is gray 6, air and everything below -160 HU gray 0 (weight 0).  The
    # cut at -900 HU is gray 0 in this window, so it removes nothing that has weight: the image equals the uncut
    # one.  Taken in the thesis window instead (gray 13), it would drop the fat.
    hu = _hu()
    win = (-160.0, 240.0)
    vol = Volume(gray=hu_to_gray(hu, win), hu=hu, spacing=(1.0, 1.0, 1.0), meta={"window": win})
    assert 0 < int(hu_to_gray(np.float32(-150.0), win)) < int(hu_to_gray(np.float32(-900.0)))
    cut = render_carm(vol, G, model="lut", air_hu=-900.0, backend="numba").image.numpy()
    full = render_carm(vol, G, model="lut", air_hu=None, backend="numba").image.numpy()
    assert full.max() > 0
    np.testing.assert_array_equal(cut, full)
    # and the thesis window's cut of a plain HU array is unchanged: gray >= 13, the fat (gray 108) kept
    pv = PreparedVolume(hu)
    np.testing.assert_array_equal(pv.keep(-900.0, False, "gray"), pv.gray >= 13)


def test_a_float_array_is_hu_for_every_model_whatever_its_range():
    # HU of soft tissue only (0..200): inside 0..255, it is still HU, so the lut model windows it (SPEC 1)
    rng = np.random.default_rng(1)
    hu = rng.uniform(0.0, 200.0, (12, 14, 16)).astype(np.float32)
    pv = PreparedVolume(hu)
    assert pv.kind == "hu"
    np.testing.assert_array_equal(pv.gray, hu_to_gray(hu))
    a = render_carm(hu, G, model="lut", backend="numba").image.numpy()
    b = render_carm(hu_to_gray(hu), G, model="lut", backend="numba").image.numpy()
    np.testing.assert_array_equal(a, b)
    # and the attenuation model reads the same numbers as HU (mu = 0.02 * (1 + HU / 1000) per mm)
    par = Geometry(detector_shape=(8, 8), pixel_pitch=(1.0, 1.0), projection="parallel")
    flat = np.full((12, 14, 16), 150.0, np.float32)
    p = render_carm(flat, par, model="attenuation", backend="numba").integral.numpy()
    np.testing.assert_allclose(p, 12 * 0.02 * 1.15, rtol=1e-5)  # 12 voxels of 1 mm along the central rays
    # gray in a float dtype is said so
    g = PreparedVolume(np.rint(hu), kind="gray")
    np.testing.assert_array_equal(g.gray, np.rint(hu).astype(np.uint8))


def test_kind_and_spacing_are_checked_in_one_line():
    hu = _hu()
    with pytest.raises(ValueError, match="unknown kind 'mu'; choose one of hu, gray"):
        PreparedVolume(hu, kind="mu")
    vol = Volume(gray=hu_to_gray(hu), hu=hu, spacing=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="kind applies to arrays"):
        PreparedVolume(vol, kind="hu")
    with pytest.raises(TypeError, match="volume dtype complex64 is not supported"):
        PreparedVolume(hu.astype(np.complex64))
    pv = PreparedVolume(hu, spacing=(0.5, 1.0, 1.0))
    with pytest.raises(ValueError, match="spacing is fixed when the volume is prepared"):
        CarmProjector(pv, spacing=(1.0, 1.0, 1.0))
    with pytest.raises(TypeError, match="already a PreparedVolume"):
        PreparedVolume(pv)


@pytest.mark.parametrize(
    "kw",
    [dict(model="lut"), dict(model="attenuation", splat="area"), dict(model="attenuation", lod=1)],
    ids=["lut", "attenuation-splat", "attenuation-ray-L1"],
)
def test_a_prepared_volume_is_built_once_and_renders_as_the_raw_input(device, kw):
    hu = _hu((24, 22, 26))
    pv = PreparedVolume(hu)
    want = render_carm(hu, G, device=device, **kw)
    a = render_carm(pv, G, device=device, **kw)
    held = pv.nbytes()
    p = CarmProjector(pv, device=device, **kw)
    b = p.render(G)
    assert pv.nbytes() == held  # nothing built again
    q = CarmProjector(pv, device=device, **kw)
    assert q.field is p.field  # one field per model and options
    if p.method != "splat":
        assert q.renderer.projector(1) is p.renderer.projector(1)  # one level projector (one upload) per device
    else:
        assert q.renderer.level_state(0).dev["vol"] is p.renderer.level_state(0).dev["vol"]
    for out in (a, b):
        np.testing.assert_array_equal(out.image.cpu().numpy(), want.image.cpu().numpy())
    assert float(want.image.max()) > 0

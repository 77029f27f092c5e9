"""What CarmProjector accepts: bad inputs refused in one line, a Volume's HU, gray and spacing, the air
threshold, body mask and crop against the reference."""

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry
from synxray.carm.needle import Needle
from synxray.carm.projector import CarmProjector, render_carm
from tests.carm.carm_reference import REF_GEOM, cone_reference


def test_bad_inputs_raise_clear_errors(tmp_path):
    hu = np.zeros((4, 4, 4), np.float32)
    g = Geometry(detector_shape=(4, 4))
    with pytest.raises(ValueError, match="unknown model 'xray'"):
        render_carm(hu, g, model="xray")
    with pytest.raises(ValueError, match="unknown splat 'cubic'"):
        render_carm(hu, g, splat="cubic")
    with pytest.raises(ValueError, match="spacing must be 3 positive numbers"):
        render_carm(hu, g, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="supersample must be"):
        render_carm(hu, g, supersample=0)
    with pytest.raises(ValueError, match="unknown backend"):
        render_carm(hu, g, backend="cuda")
    with pytest.raises(ValueError, match="NaN"):
        render_carm(np.full((2, 2, 2), np.nan, np.float32), g, model="attenuation")
    with pytest.raises(ValueError, match="3-D"):
        render_carm(np.zeros((4, 4), np.float32), g, model="attenuation")
    with pytest.raises(TypeError, match="geometry must be"):
        render_carm(hu, {"sid": 1})
    with pytest.raises(ValueError, match="hub and tip must differ"):
        Needle((1, 2, 3), (1, 2, 3))
    with pytest.raises(ValueError, match="tip_length"):
        Needle((0, 0, 0), (0, 0, 1), tip_length=2.0)
    with pytest.raises(ValueError, match="same detector_shape"):
        CarmProjector(hu, backend="numba").sweep([g, Geometry(detector_shape=(5, 4))])
    with pytest.raises(ValueError, match="unknown geometry keys"):
        Geometry.from_dict({"sid": 1.0, "focal": 2.0})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Geometry.load(tmp_path / "bad.json")


def test_volume_input_uses_its_hu_gray_and_spacing():
    from synxray.ct.volume import Volume

    hu = np.full((6, 5, 4), 1000.0, np.float32)  # mu = 0.04 /mm
    vol = Volume(gray=synxray.ct.volume.hu_to_gray(hu), hu=hu, spacing=(2.0, 1.0, 1.0))
    g = Geometry(detector_shape=(5, 4), pixel_pitch=(1.0, 1.0), projection="parallel")
    li = render_carm(vol, g, model="attenuation", backend="numba").integral.numpy()
    np.testing.assert_allclose(li, 0.04 * 6 * 2.0, rtol=1e-5)  # 6 slices of 2 mm
    # the lut model reads the gray values: a uniform volume gives lam * w(g)
    img = render_carm(vol, g, backend="numba").image.numpy()
    np.testing.assert_allclose(img, 3.6 * synxray.LUT().weights()[255], rtol=1e-5)


def _scene(seed=4):
    """A textured body block, a couch slab apart from it, and faint air noise (gray 1..12) around both."""
    rng = np.random.default_rng(seed)
    gray = rng.integers(1, 13, (16, 18, 20)).astype(np.uint8)  # air noise, just above -1000 HU
    gray[rng.random(gray.shape) < 0.5] = 0
    gray[3:12, 4:13, 5:16] = rng.integers(60, 240, (9, 9, 11))  # body
    gray[6:8, 7:9, 8:10] = 0  # enclosed air
    gray[3:12, 15:17, 2:18] = 150  # couch: a slab two rows below the body
    body = np.zeros(gray.shape, bool)
    body[3:12, 4:13, 5:16] = True
    return gray, body


@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_air_threshold_body_mask_and_crop_match_the_reference(backend_device, model):
    backend, device = backend_device
    gray, body = _scene()
    spacing = (1.3, 0.9, 1.1)
    hu = gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000)
    # -900 HU is gray 12.75 (SPEC 1): gray 1..12 is air, the couch is not body
    kept = np.where(body & (gray >= 13), gray, 0).astype(np.uint8)
    mu = np.maximum(0.02 * (1 + hu.astype(np.float64) / 1000), 0) * (body & (gray >= 13))
    want = cone_reference(kept if model == "lut" else mu, REF_GEOM, spacing, (1, 1, 1), "area", model)
    src = gray if model == "lut" else hu
    # the splat's area reference: attenuation would default to the ray-driven kernel
    proj = CarmProjector(
        src, model=model, spacing=spacing, air_hu=-900.0, body=True, device=device, backend=backend, method="splat"
    )
    out = proj.render(REF_GEOM)
    got = (out.image if model == "lut" else out.integral).cpu().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert proj.crop_shape == (9, 9, 11) and proj.voxels_kept == int(np.count_nonzero(kept))
    # without the mask the couch and the noise are there (lut: D counts the whole box in both)
    full = CarmProjector(src, model=model, spacing=spacing, air_hu=None, device=device, backend=backend).render(
        REF_GEOM
    )
    full = (full.image if model == "lut" else full.integral).cpu().numpy()
    assert np.abs(full - got).max() > 0.05 * np.abs(want).max()


def test_auto_air_threshold_follows_the_model_and_splat():
    gray, _ = _scene()
    assert CarmProjector(gray, backend="numba").air_hu == -900.0  # lut, area
    assert CarmProjector(gray, splat="nearest", backend="numba").air_hu is None  # the thesis stays exact
    assert CarmProjector(gray, model="attenuation", backend="numba").air_hu is None
    with pytest.raises(ValueError, match="body=True needs air_hu"):
        CarmProjector(gray, air_hu=None, body=True, backend="numba")
    with pytest.raises(ValueError, match="air_hu must be None, 'auto' or a finite HU value"):
        CarmProjector(gray, air_hu="skip", backend="numba")

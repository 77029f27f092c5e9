"""Latent bugs in the C-arm paths: gray-volume checks, and registration's cleanup and options.

``carm_render._hu_of`` returned early for ``uint8`` input, before the 3-D,
empty and size checks: an empty gray volume rendered a blank image without a
word, and a 2-D one failed deep inside with numpy's AxisError.

``registration.register`` set the caller's resident projector's ``step`` to the
coarse level's and restored it only after the last level, so a registration
that raised (a callback, Ctrl-C, a refused pose) left every later render of that
projector integrating at 4x the step; ``scales=(0, 1)`` divided by zero, and
``step=0`` (or negative) integrated each ray with one sample, silently.
"""

import numpy as np
import pytest

from synxray.carm.geometry import Geometry
from synxray.carm.projector import render_carm
from synxray.carm.rays import RayProjector, raycast
from synxray.carm.registration import register

G = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0), projection="parallel")

RENDERS = {
    "carm-ray-warp": lambda v: render_carm(v, G, model="attenuation", device="cpu"),
    "carm-ray-numba": lambda v: render_carm(v, G, model="attenuation", backend="numba", device="cpu"),
    "carm-splat": lambda v: render_carm(v, G, model="attenuation", method="splat", device="cpu"),
    "raycast-warp": lambda v: raycast(v, G, device="cpu"),
    "raycast-numba": lambda v: raycast(v, G, device="cpu", backend="numba"),
}


@pytest.mark.parametrize("how", sorted(RENDERS))
@pytest.mark.parametrize(
    "shape, match", [((0, 4, 4), "volume is empty"), ((4, 4), "must be 3-D"), ((2, 3, 4, 5), "must be 3-D")]
)
def test_bad_gray_volume_is_refused_by_name(how, shape, match):
    # before the fix: (0, 4, 4) rendered exp(0) = 1 everywhere, (4, 4) raised AxisError, 4-D a broadcast error
    with pytest.raises(ValueError, match=match):
        RENDERS[how](np.zeros(shape, np.uint8))


def test_gray_volume_is_the_inverse_thesis_window():
    # the uint8 branch still converts: gray g is HU g * 2000 / 255 - 1000 (SPEC 1), so 8 voxels of gray 160
    # along a parallel ray give 8 mm * 0.02 * (1 + HU / 1000) = 0.16 * 160 * 2 / 255
    gray = np.full((8, 4, 4), 160, np.uint8)
    got = raycast(gray, G, device="cpu").numpy()
    want = 8 * 0.02 * (160 * 2000.0 / 255.0) / 1000.0
    np.testing.assert_allclose(got[1:3, 1:3], want, rtol=1e-5)
    hu = gray.astype(np.float32) * np.float32(2000.0 / 255.0) - np.float32(1000.0)
    np.testing.assert_array_equal(got, raycast(hu, G, device="cpu").numpy())


class _Stop(Exception):
    pass


def _registration_case():
    hu = np.zeros((12, 12, 12), np.float32)
    hu[3:9, 4:8, 2:10] = 800.0  # a bone block in water
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(0.5, 0.5), projection="parallel", primary=10.0)
    proj = RayProjector(hu, device="cpu")
    return proj, g, proj.integral(g).numpy()


def test_failed_registration_gives_the_projector_its_step_back():
    proj, g, target = _registration_case()
    step0 = proj.step
    assert step0 == 0.5  # half the 1 mm spacing (DEFAULT_STEP)
    seen = []

    def stop(f, it, loss, pose):  # the first evaluation runs on the 4x4-block level, at 4x the step
        seen.append((f, proj.step))
        raise _Stop

    with pytest.raises(_Stop):
        register(None, target, g.with_pose(14.0), projector=proj, scales=(4, 1), callback=stop)
    assert seen == [(4, 4 * step0)]
    assert proj.step == step0  # before the fix: 2.0
    np.testing.assert_array_equal(proj.integral(g).numpy(), target)  # later renders are the same as before


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(scales=(0, 1)), "scales must be integers >= 1"),
        (dict(scales=(2.5, 1)), "scales must be integers >= 1"),
        (dict(step=0.0), "step must be a number of mm"),
        (dict(step=-1.0), "step must be a number of mm"),
    ],
)
def test_bad_scales_and_step_are_refused(kw, match):
    # before the fix: ZeroDivisionError for scale 0; step 0 / -1 ran with one sample per ray
    proj, g, target = _registration_case()
    with pytest.raises(ValueError, match=match):
        register(None, target, g, projector=proj, **kw)

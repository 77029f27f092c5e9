"""Latent bugs: a uint8 gray volume skipped the shape checks of the HU path (attenuation model, ray casting).

``carm_render._hu_of`` returned early for ``uint8`` input, before the 3-D,
empty and size checks: an empty gray volume rendered a blank image without a
word, and a 2-D one failed deep inside with numpy's AxisError.
"""

import numpy as np
import pytest

from synxray.carm import Geometry
from synxray.carm_render import render_carm
from synxray.raycast import raycast

G = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0), projection="parallel")

RENDERS = {
    "carm-ray-warp": lambda v: render_carm(v, G, model="attenuation", device="cpu"),
    "carm-ray-numba": lambda v: render_carm(v, G, model="attenuation", backend="numba", device="cpu"),
    "carm-splat": lambda v: render_carm(v, G, model="attenuation", method="splat", device="cpu"),
    "raycast-warp": lambda v: raycast(v, G, device="cpu"),
    "raycast-numba": lambda v: raycast(v, G, device="cpu", backend="numba"),
}


@pytest.mark.parametrize("how", sorted(RENDERS))
@pytest.mark.parametrize("shape, match", [((0, 4, 4), "volume is empty"), ((4, 4), "must be 3-D"),
                                          ((2, 3, 4, 5), "must be 3-D")])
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

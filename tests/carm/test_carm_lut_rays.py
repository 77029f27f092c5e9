"""The lut model by rays (method="ray"): I = lam * int w(g) ds / chord, against a float64 integral of the
LUT weights and the box chord, on every backend; and against the thesis splat on a smooth volume."""

from __future__ import annotations

import numpy as np
import pytest

from synxray.carm import CarmProjector, Geometry, Needle
from synxray.carm.counts import box_chords
from synxray.carm.geometry import pixel_rays
from synxray.kernels import ray_numpy
from synxray.parallel.lut import DEFAULT_LAM, LUT

SPACING = (1.1, 0.9, 1.0)
GEOMS = [
    Geometry(detector_shape=(20, 22), pixel_pitch=(2.0, 2.0), primary=25.0, secondary=-10.0, sid=300.0, sdd=600.0),
    Geometry(detector_shape=(18, 18), pixel_pitch=(2.2, 2.2), primary=90.0, projection="parallel"),
]


def _gray(shape=(24, 26, 22), seed=0):
    from scipy.ndimage import gaussian_filter

    g = gaussian_filter(np.random.default_rng(seed).uniform(0, 255, shape), 2.0)
    g = (g - g.min()) / (g.max() - g.min()) * 200 + 30
    return np.rint(g).astype(np.uint8)


@pytest.mark.parametrize("g", GEOMS, ids=["cone", "parallel"])
def test_lut_rays_are_the_weights_path_mean_along_each_ray(backend_device, g):
    backend, device = backend_device
    gray = _gray()
    p = CarmProjector(gray, model="lut", method="ray", spacing=SPACING, air_hu=None, backend=backend, device=device)
    img = p.render(g).image.cpu().numpy().astype(np.float64)
    w = LUT().weights()[gray]  # float64 weights of the thesis table
    o, d = pixel_rays(g, gray.shape, SPACING)
    S = ray_numpy.integrate(w, SPACING, o.reshape(-1, 3), d.reshape(-1, 3), "trilinear", 0.05).reshape(img.shape)
    D = box_chords(g, gray.shape, SPACING)
    want = np.where(D > 0, DEFAULT_LAM * S / np.maximum(D, 1e-30), 0.0)
    hit = D > 1.0
    assert hit.sum() > 0.25 * hit.size and want[hit].max() > 50
    np.testing.assert_allclose(img[hit], want[hit], rtol=2e-3)
    np.testing.assert_array_equal(img[D == 0], 0.0)


def test_lut_rays_are_close_to_the_exact_splat_on_a_smooth_volume():
    # the splat's S / D is the same path-length mean, sampled by footprints: inside the silhouette the two agree
    # to a fraction of a gray level on a smooth volume
    gray = _gray((40, 44, 42), seed=2)
    g = Geometry(detector_shape=(48, 48), pixel_pitch=(2.0, 2.0), primary=30.0, secondary=15.0, sid=400.0)
    kw = dict(model="lut", spacing=SPACING, air_hu=None, backend="numba")
    a = np.clip(CarmProjector(gray, counts="exact", **kw).render(g).image.numpy(), 0, 255)
    b = np.clip(CarmProjector(gray, method="ray", **kw).render(g).image.numpy(), 0, 255)
    inner = (box_chords(g, gray.shape, SPACING) > 10.0) & (a < 255)
    rmse = float(np.sqrt(np.mean((a[inner] - b[inner]) ** 2)))
    assert inner.sum() > 200 and a[inner].max() > 100 and rmse < 1.0  # the budget: 1 gray level


def test_lut_rays_blend_the_needle_as_the_splat_does():
    gray = _gray()
    g = GEOMS[0]
    needle = Needle(hub=(5.0, 8.0, 6.0), tip=(20.0, 18.0, 16.0), radius=1.5)
    kw = dict(model="lut", spacing=SPACING, air_hu=None, backend="numba")
    ray = CarmProjector(gray, method="ray", **kw)
    plain, with_needle = ray.render(g).image.numpy(), ray.render(g, needle=needle).image.numpy()
    o, d = pixel_rays(g, gray.shape, SPACING)
    from synxray.carm.needle import needle_chord

    T = np.exp(-needle.mu * needle_chord(needle, o, d))
    assert (T < 0.9).any()
    np.testing.assert_allclose(with_needle, T * plain + (1 - T) * 255.0, rtol=1e-5, atol=1e-3)

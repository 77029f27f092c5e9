"""Ray-driven attenuation kernels (issue 11) against independent float64 references, on every Warp device."""

import math

import numpy as np
import pytest
import torch

from synxray.carm.geometry import Geometry
from synxray.carm.rays import RayProjector, geometry_rays, raycast
from synxray.kernels import ray_numpy

SPACING = (1.1, 0.8, 1.3)


def _rel(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _geoms(shape, spacing):
    ext = np.asarray(shape) * np.asarray(spacing)
    pitch = float(ext.max()) * 1.6 / 12
    cone = Geometry(
        detector_shape=(12, 14),
        pixel_pitch=(pitch, pitch),
        sid=80.0,
        sdd=130.0,
        primary=33.0,
        secondary=-17.0,
        inplane=8.0,
        principal_point=(1.5, -2.0),
    )
    par = Geometry(
        detector_shape=(12, 14),
        pixel_pitch=(pitch * 0.45, pitch * 0.45),
        primary=-61.0,
        secondary=22.0,
        projection="parallel",
        isocenter=(5.0, 4.5, 7.0),
    )
    axis = Geometry(detector_shape=(12, 14), pixel_pitch=(pitch * 0.45, pitch * 0.45), projection="parallel")
    return [cone, par, axis]


def _ellipsoid(shape, spacing, mu=0.03):
    c = [np.arange(n) * s for n, s in zip(shape, spacing)]
    z, y, x = np.meshgrid(*c, indexing="ij")
    ctr = [(n - 1) * s / 2 for n, s in zip(shape, spacing)]
    r = [0.4 * n * s for n, s in zip(shape, spacing)]
    inside = ((z - ctr[0]) / r[0]) ** 2 + ((y - ctr[1]) / (0.8 * r[1])) ** 2 + ((x - ctr[2]) / r[2]) ** 2 <= 1
    return np.where(inside, mu, 0.0).astype(np.float32)


def _random(shape, rng, pad=2):
    mu = np.zeros(shape, np.float32)
    inner = tuple(slice(pad, n - pad) for n in shape)
    mu[inner] = rng.uniform(0.0, 0.05, size=[n - 2 * pad for n in shape]).astype(np.float32)
    return mu


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
@pytest.mark.parametrize("volume", ["random", "ellipsoid", "random-full"])
def test_kernel_matches_float64_reference(device, method, volume):
    rng = np.random.default_rng(7)
    shape = (9, 11, 10)
    if volume == "ellipsoid":
        mu = _ellipsoid(shape, SPACING)
    elif volume == "random":
        mu = _random(shape, rng)  # zero border: the march box is smaller than the volume
    else:
        mu = rng.uniform(0.0, 0.05, size=shape).astype(np.float32)
    for g in _geoms(shape, SPACING):
        proj = RayProjector(mu=mu, spacing=SPACING, method=method, step=0.3, device=device)
        got = proj.integral(g).numpy()
        o, d = geometry_rays(g, shape, SPACING)
        ref = ray_numpy.integrate(mu, SPACING, o.numpy(), d.numpy(), method, 0.3).reshape(g.detector_shape)
        assert (ref > 0).mean() > 0.2, "test geometry misses the volume"
        assert _rel(got, ref) < 1e-4, (g.projection, method, _rel(got, ref))
        assert np.abs(got - ref).max() <= 1e-4 * ref.max()


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_constant_box_chords_are_exact(device, method):
    """A constant volume: every ray's integral is mu times its chord through the voxel-edge box (slab test here)."""
    shape = (6, 7, 8)
    mu0 = 0.02
    mu = np.full(shape, mu0, np.float32)
    lo = -0.5 * np.asarray(SPACING)
    hi = (np.asarray(shape) - 0.5) * np.asarray(SPACING)
    for g in _geoms(shape, SPACING):
        got = RayProjector(mu=mu, spacing=SPACING, method=method, step=0.7, device=device).integral(g).numpy()
        o, d = (x.numpy() for x in geometry_rays(g, shape, SPACING))
        t_in = np.full(len(o), 0.0)
        t_out = np.full(len(o), np.inf)
        for a in range(3):
            with np.errstate(divide="ignore"):
                t1, t2 = (lo[a] - o[:, a]) / d[:, a], (hi[a] - o[:, a]) / d[:, a]
            t_in = np.maximum(t_in, np.minimum(t1, t2))
            t_out = np.minimum(t_out, np.maximum(t1, t2))
        chord = np.clip(t_out - t_in, 0, None).reshape(g.detector_shape)
        assert chord.max() > 0
        np.testing.assert_allclose(got, mu0 * chord, rtol=1e-5, atol=1e-7)


def test_axis_aligned_parallel_rays_sum_columns(device):
    """At pose (0, 0) parallel rays run along axis 0 through voxel centres: the integral is sum(mu) * s0."""
    rng = np.random.default_rng(3)
    shape = (5, 6, 7)
    mu = rng.uniform(0, 0.05, shape).astype(np.float32)
    g = Geometry(detector_shape=(6, 7), pixel_pitch=(SPACING[1], SPACING[2]), projection="parallel")
    for method in ("siddon", "trilinear"):
        got = RayProjector(mu=mu, spacing=SPACING, method=method, step=0.05, device=device).integral(g).numpy()
        # trilinear: the midpoint rule's error at the kinks between voxel centres
        rtol = 1e-5 if method == "siddon" else 1e-4
        np.testing.assert_allclose(got, mu.astype(np.float64).sum(axis=0) * SPACING[0], rtol=rtol)


def test_ellipsoid_physical_chord(device):
    """A finely voxelised ellipsoid: Siddon approaches the analytic chord (loose: voxelisation error)."""
    shape = (40, 40, 40)
    sp = (0.5, 0.5, 0.5)
    mu = _ellipsoid(shape, sp, mu=0.05)
    ctr = np.array([(n - 1) * s / 2 for n, s in zip(shape, sp)])
    r = np.array([0.4 * n * s for n, s in zip(shape, sp)]) * np.array([1.0, 0.8, 1.0])
    g = Geometry(detector_shape=(16, 16), pixel_pitch=(1.2, 1.2), projection="parallel", primary=25.0, secondary=10.0)
    got = RayProjector(mu=mu, spacing=sp, method="siddon", device=device).integral(g).numpy().ravel()
    o, d = (x.numpy() for x in geometry_rays(g, shape, sp))
    # analytic chord of the ellipsoid: solve |(o + t d - c) / r|^2 = 1
    oo, dd = (o - ctr) / r, d / r
    A, B, C = (dd * dd).sum(1), 2 * (oo * dd).sum(1), (oo * oo).sum(1) - 1
    disc = np.clip(B * B - 4 * A * C, 0, None)
    chord = 0.05 * np.sqrt(disc) / A
    assert chord.max() > 0.5
    assert _rel(got, chord) < 0.05  # staircase of a 40^3 voxelisation: 3.3% measured


def test_pixel_samples_is_the_mean_of_a_finer_detector(device):
    """pixel_samples=s equals rendering s times finer pixels and averaging each s x s block."""
    rng = np.random.default_rng(5)
    shape = (8, 9, 10)
    mu = _random(shape, rng, pad=1)
    g = Geometry(
        detector_shape=(5, 6), pixel_pitch=(3.0, 2.5), sid=60.0, sdd=100.0, primary=15.0, principal_point=(0.7, -0.4)
    )
    s = 3
    fine = Geometry(
        detector_shape=(5 * s, 6 * s),
        pixel_pitch=(1.0, 2.5 / s),
        sid=60.0,
        sdd=100.0,
        primary=15.0,
        principal_point=(0.7, -0.4),
    )
    coarse = RayProjector(mu=mu, spacing=SPACING, pixel_samples=s, device=device).integral(g).numpy()
    f = RayProjector(mu=mu, spacing=SPACING, device=device).integral(fine).numpy().astype(np.float64)
    block = f.reshape(5, s, 6, s).mean(axis=(1, 3))
    np.testing.assert_allclose(coarse, block, rtol=1e-5, atol=1e-8)
    one = RayProjector(mu=mu, spacing=SPACING, device=device).integral(g).numpy()
    assert np.abs(one - coarse).max() > 1e-4  # the option changes the image


def test_threads_bit_identical():
    rng = np.random.default_rng(9)
    mu = rng.uniform(0, 0.05, (12, 13, 14)).astype(np.float32)
    g = Geometry(detector_shape=(40, 37), pixel_pitch=(0.6, 0.6), sid=60.0, sdd=100.0, primary=40.0)
    for method in ("siddon", "trilinear"):
        one = RayProjector(mu=mu, method=method, threads=1, device="cpu").integral(g).numpy()
        many = RayProjector(mu=mu, method=method, threads=3, device="cpu").integral(g).numpy()
        assert np.array_equal(one, many)


def test_water_example_and_hu_model(device):
    hu = np.zeros((8, 8, 8), np.float32)
    g = Geometry(detector_shape=(8, 8), pixel_pitch=(1.0, 1.0), projection="parallel")
    img = raycast(hu, g, device=device).numpy()
    np.testing.assert_allclose(img, 0.16, rtol=1e-6)
    # -1000 HU is air (mu 0); +1000 HU doubles water
    hu[:4] = -1000.0
    hu[4:] = 1000.0
    np.testing.assert_allclose(raycast(hu, g, device=device, method="siddon").numpy(), 4 * 0.04, rtol=1e-6)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(sid=float("nan")), "sid must be finite"),
        (dict(sid=0.0), "sid must be > 0"),
        (dict(sdd=-5.0), "sdd must be > 0"),
        (dict(primary=float("inf")), "primary must be finite"),
    ],
)
def test_bad_geometry_rejected(bad, match):
    with pytest.raises(ValueError, match=match):
        Geometry(**bad)


def test_bad_pose_tensors_rejected():
    from synxray.carm.pose import Pose, render

    g = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0), sid=50.0, sdd=80.0)
    proj = RayProjector(mu=np.ones((4, 4, 4), np.float32) * 0.01, device="cpu")
    base = Pose.from_geometry(g, proj.shape, proj.spacing).tensors()
    for k, v, msg in [
        ("primary", math.nan, "primary must be finite"),
        ("sid", -1.0, "sid must be > 0"),
        ("sdd", 0.0, "detector is at or behind the source"),
        ("isocenter", [0.0, math.nan, 0.0], "isocenter must be finite"),
    ]:
        vals = dict(base)
        vals[k] = torch.tensor(v, dtype=torch.float64)
        with pytest.raises(ValueError, match=msg):
            render(proj, Pose(g, **vals))


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(method="cone"), "unknown method"),
        (dict(pixel_samples=0), "pixel_samples"),
        (dict(step=0.0), "step must be"),
    ],
)
def test_bad_options_rejected(kw, match):
    with pytest.raises(ValueError, match=match):
        RayProjector(mu=np.ones((3, 3, 3), np.float32), device="cpu", **kw)


def test_render_carm_method_ray(device):
    """render_carm(model='attenuation', method='ray') is the ray-driven pixel, needle added, exp(-p) the image."""
    from synxray.carm.geometry import pixel_rays
    from synxray.carm.needle import Needle, needle_chord
    from synxray.carm.projector import render_carm

    rng = np.random.default_rng(11)
    hu = rng.uniform(-1000, 1500, (10, 12, 11)).astype(np.float32)
    g = Geometry(detector_shape=(9, 10), pixel_pitch=(2.0, 2.0), sid=60.0, sdd=100.0, primary=25.0)
    mu = np.maximum(0.02 * (1 + hu.astype(np.float64) / 1000), 0)
    # the reference rays are the documented pixel rays (NumPy), not the renderer's own torch mapping
    po, pd = pixel_rays(g, hu.shape, SPACING)
    ref = ray_numpy.integrate(
        mu, SPACING, po.reshape(-1, 3), pd.reshape(-1, 3), "trilinear", 0.5 * min(SPACING)
    ).reshape(9, 10)
    out = render_carm(hu, g, model="attenuation", method="ray", spacing=SPACING, device=device, air_hu=None)
    assert _rel(out.integral.cpu().numpy(), ref) < 1e-4
    np.testing.assert_allclose(out.image.cpu().numpy(), np.exp(-out.integral.cpu().numpy()), rtol=1e-6)
    needle = Needle((2.0, 1.0, 3.0), (9.0, 12.0, 10.0), radius=1.5)
    with_needle = render_carm(
        hu, g, model="attenuation", method="ray", spacing=SPACING, device=device, air_hu=None, needle=needle
    )
    chord = needle.mu * needle_chord(needle, po, pd)
    assert chord.max() > 0.1
    np.testing.assert_allclose((with_needle.integral - out.integral).cpu().numpy(), chord, atol=1e-5)


def test_render_carm_method_ray_rejections():
    from synxray.carm.projector import CarmProjector

    hu = np.zeros((4, 4, 4), np.float32)
    assert (
        CarmProjector(hu, model="lut", method="ray").method == "ray"
    )  # lut by rays (tests/carm/test_carm_lut_rays.py)
    # the default: ray for attenuation (Warp or Numba), the splat as soon as a splat mode is asked for
    assert CarmProjector(hu, model="attenuation").method == "joseph"
    assert CarmProjector(hu, model="attenuation", splat="area").method == "splat"
    assert CarmProjector(hu, model="attenuation", backend="numba").method == "joseph"  # the Numba Joseph kernel
    assert CarmProjector(hu, model="lut").method == "splat"
    with pytest.raises(ValueError, match="unknown method"):
        CarmProjector(hu, model="attenuation", method="siddon")


@pytest.mark.parametrize("projection", ["cone", "parallel"])
def test_carm_method_ray_on_numba_is_the_numba_ray_kernel(projection):
    # backend="numba" with method="ray": the Numba ray kernel (kernels/ray_numba.py), equal to the Warp one
    from synxray.carm.projector import CarmProjector

    hu = np.random.default_rng(5).uniform(-1000, 1500, (20, 18, 22)).astype(np.float32)
    g = Geometry(
        detector_shape=(24, 20),
        pixel_pitch=(1.7, 1.9),
        sid=300.0,
        sdd=500.0,
        primary=25.0,
        secondary=-10.0,
        projection=projection,
    )
    nb = CarmProjector(hu, model="attenuation", method="ray", backend="numba")
    wp_ = CarmProjector(hu, model="attenuation", method="ray", backend="warp", device="cpu")
    assert nb.renderer.projector(0).backend == "numba" and wp_.renderer.projector(0).backend == "warp"
    a, b = nb.render(g).integral.numpy(), wp_.render(g).integral.numpy()
    assert a.max() > 0.3
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("projection", ["cone", "parallel"])
def test_geometry_rays_are_the_documented_pixel_rays(projection):
    """The torch pose -> ray mapping (what the ray kernels and the gradients use) against the NumPy
    :func:`synxray.carm.geometry.pixel_rays` built from ``Geometry.pixel_points``/``source``: an independent
    formulation of the same pose, principal point, in-plane rotation and isocentre."""
    from synxray.carm.geometry import pixel_rays

    shape = (10, 12, 11)
    kw = dict(
        detector_shape=(7, 9),
        pixel_pitch=(1.7, 2.3),
        primary=31.0,
        secondary=-17.0,
        inplane=12.0,
        principal_point=(1.5, -2.0),
        projection=projection,
    )
    for g in (Geometry(sid=70.0, sdd=110.0, **kw), Geometry(sid=70.0, sdd=110.0, isocenter=(4.0, 6.5, 5.0), **kw)):
        o, d = (x.numpy() for x in geometry_rays(g, shape, SPACING))
        po, pd = pixel_rays(g, shape, SPACING)
        np.testing.assert_allclose(d, pd.reshape(-1, 3), atol=1e-12)
        if projection == "cone":
            np.testing.assert_allclose(o, po.reshape(-1, 3), atol=1e-9)
        else:  # origins anywhere on the same line
            off = o - po.reshape(-1, 3)
            np.testing.assert_allclose(
                off - (off * pd.reshape(-1, 3)).sum(-1, keepdims=True) * pd.reshape(-1, 3), 0.0, atol=1e-9
            )

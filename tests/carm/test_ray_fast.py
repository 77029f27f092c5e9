"""In-kernel rays, empty-space skipping and batched views of the ray marcher (issues 22.3, 24.4).

References are independent of the code under test: the float64 NumPy integrator
(:mod:`synxray.kernels.ray_numpy`) along the documented pixel rays of
:func:`synxray.carm.geometry.pixel_rays` (NumPy, from ``Geometry.pixel_points``
and ``Geometry.source``), never the pose table the kernels read.
"""

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.rays import RayProjector, pose_table
from synxray.kernels import ray_numba, ray_numpy, ray_warp

SPACING = (1.1, 0.8, 1.3)
BACKENDS = ["warp", "numba"]


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _phantom():
    hu = synxray.head_phantom(24, hu=True).astype(np.float32)
    return np.maximum(0.02 * (1.0 + hu / 1000.0), 0.0).astype(np.float32)


def _random_margins(shape=(22, 20, 24), seed=3):
    # random mu inside, an air margin of 3-5 voxels around (the skip grid has empty blocks there)
    rng = np.random.default_rng(seed)
    mu = np.zeros(shape, np.float32)
    mu[3:-4, 5:-3, 4:-5] = rng.uniform(0.0, 0.05, (shape[0] - 7, shape[1] - 8, shape[2] - 9))
    return mu


def _sparse(shape=(26, 23, 29), seed=4):
    # isolated single voxels, several on block edges (i = 8, 15, 16 ...): only a one-voxel apron keeps them
    rng = np.random.default_rng(seed)
    mu = np.zeros(shape, np.float32)
    for idx in [(7, 8, 15), (8, 7, 16), (15, 16, 8), (16, 15, 7), (12, 3, 24), (23, 22, 0), (0, 11, 28)]:
        mu[idx] = rng.uniform(0.5, 1.0)
    return mu


def _geoms(shape, spacing, projection):
    ext = float(np.max(np.asarray(shape) * np.asarray(spacing)))
    if projection == "cone":
        return Geometry(
            detector_shape=(12, 14),
            pixel_pitch=(ext * 1.7 / 12,) * 2,
            sid=80.0,
            sdd=130.0,
            primary=33.0,
            secondary=-17.0,
            inplane=8.0,
            principal_point=(1.5, -2.0),
        )
    return Geometry(
        detector_shape=(12, 14),
        pixel_pitch=(ext * 0.9 / 12,) * 2,
        primary=-61.0,
        secondary=22.0,
        inplane=-14.0,
        principal_point=(-0.7, 1.1),
        projection="parallel",
    )


def _reference(mu, spacing, g, s, method, step):
    H, W = g.detector_shape
    fine = Geometry(
        detector_shape=(H * s, W * s),
        pixel_pitch=(g.pixel_pitch[0] / s, g.pixel_pitch[1] / s),
        sid=g.sid,
        sdd=g.sdd,
        primary=g.primary,
        secondary=g.secondary,
        inplane=g.inplane,
        principal_point=g.principal_point,
        isocenter=g.isocenter,
        projection=g.projection,
    )
    o, d = pixel_rays(fine, mu.shape, spacing)
    vals = ray_numpy.integrate(mu.astype(np.float64), spacing, o.reshape(-1, 3), d.reshape(-1, 3), method, step)
    return vals.reshape(H, s, W, s).mean(axis=(1, 3))


def _proj(mu, backend, device, **kw):
    if backend == "numba":
        return RayProjector(mu=mu, spacing=SPACING, backend="numba", **kw)
    return RayProjector(mu=mu, spacing=SPACING, device=device, **kw)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("projection", ["cone", "parallel"])
@pytest.mark.parametrize("samples", [1, 2])
@pytest.mark.parametrize("volume", ["phantom", "random"])
def test_in_kernel_rays_match_float64_reference(device, backend, projection, samples, volume):
    if backend == "numba" and device != "cpu":
        pytest.skip("Numba runs on the CPU only")
    mu = _phantom() if volume == "phantom" else _random_margins()
    g = _geoms(mu.shape, SPACING, projection)
    for method in ("trilinear", "siddon"):
        proj = _proj(mu, backend, device, method=method, pixel_samples=samples)
        got = proj.integral(g).cpu().numpy()
        ref = _reference(mu, SPACING, g, samples, method, proj.step)
        assert ref.max() > 0.2
        # float32 sample positions and a float32 image against float64 throughout
        assert _rel(got, ref) < 3e-6, (method, _rel(got, ref))
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6 * ref.max())


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_skipping_changes_nothing(device, backend, dtype):
    """Skip on (blocks of 2, 3, 4, 8) equals skip off bit for bit; the grid really has empty blocks."""
    if backend == "numba" and device != "cpu":
        pytest.skip("Numba runs on the CPU only")
    for sparse, mu in ((True, _sparse()), (False, _random_margins())):
        mu = mu.astype(dtype)
        for projection in ("cone", "parallel"):
            g = _geoms(mu.shape, SPACING, projection)
            off = _proj(mu, backend, device, skip_block=0).integral(g).cpu().numpy()
            assert off.max() > 0.1
            for b in (2, 3, 4, 8):
                p = _proj(mu, backend, device, skip_block=b)
                np.testing.assert_array_equal(p.integral(g).cpu().numpy(), off)
                if sparse or b == 2:  # the margins are 3-5 voxels: wider blocks all touch the inside
                    assert (ray_warp.skip_grid(mu, b) == 0).mean() > 0.1
            ref = _reference(mu, SPACING, g, 1, "trilinear", p.step)
            assert _rel(off, ref) < 3e-6


def _grid_brute(mu, b):
    n = [-(-s // b) for s in mu.shape]
    out = np.zeros(n, np.float32)
    for idx in np.ndindex(*n):
        sl = tuple(slice(max(i * b - 1, 0), min((i + 1) * b + 1, s)) for i, s in zip(idx, mu.shape))
        out[idx] = mu[sl].max()
    return out


@pytest.mark.parametrize("b", [2, 3, 8])
def test_skip_grid_is_the_block_max_with_its_apron(b):
    rng = np.random.default_rng(1)
    mu = rng.uniform(0, 1, (19, 17, 21)).astype(np.float32) * (rng.uniform(0, 1, (19, 17, 21)) > 0.97)
    np.testing.assert_array_equal(ray_warp.skip_grid(mu, b), _grid_brute(mu, b))


@pytest.mark.parametrize("shape", [(5, 17, 3), (8, 16, 9), (1, 1, 1)])
def test_skip_grid_with_axes_shorter_than_a_block(shape):
    """Axes shorter than a block, exact multiples and a single voxel: the partial-block branch alone."""
    rng = np.random.default_rng(2)
    mu = rng.uniform(0, 1, shape).astype(np.float32) * (rng.uniform(0, 1, shape) > 0.7)
    np.testing.assert_array_equal(ray_warp.skip_grid(mu, 8), _grid_brute(mu, 8))


def test_mu_of_hu_is_the_documented_expression_bit_for_bit():
    """The in-place HU -> mu of the projectors equals max(mu_w * (1 + HU / 1000), 0) in float32, bit for bit."""
    from synxray.carm.volume import mu_of_hu as _mu_of_hu

    rng = np.random.default_rng(3)
    hu = rng.uniform(-2048, 3000, (7, 9, 11)).astype(np.float32)
    hu[0, 0, :3] = [-1000.0, -1001.0, 0.0]
    for mw in (0.02, 0.0193, 1.7):
        ref = np.maximum(np.float32(mw) * (np.float32(1.0) + hu / np.float32(1000.0)), np.float32(0.0))
        got = _mu_of_hu(hu, mw)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, ref)
    assert (_mu_of_hu(hu, 0.02) >= 0).all() and hu[0, 0, 0] == -1000.0  # the input is not modified


def test_a_grid_without_the_apron_would_drop_voxels():
    """The test above has teeth: the block max without its one-voxel apron skips samples that are not zero."""
    mu = _sparse()
    g = _geoms(mu.shape, SPACING, "cone")
    b = 8
    p = RayProjector(mu=mu, spacing=SPACING, device="cpu", skip_block=b)
    good = p.integral(g).numpy()
    n = [-(-s // b) for s in mu.shape]
    bare = np.zeros(n, np.float32)
    for idx in np.ndindex(*n):
        bare[idx] = mu[tuple(slice(i * b, (i + 1) * b) for i in idx)].max()
    assert (bare < ray_warp.skip_grid(mu, b)).any()
    tab = pose_table(g, p.shape, p.spacing)[None]
    out = np.empty(good.size, np.float32)
    ray_numba.integrate_poses(
        mu, SPACING, tab, g.detector_shape, 1, "trilinear", p.step, p.box, out, bare, b, fast=True
    )
    assert np.abs(out.reshape(good.shape) - good).max() > 1e-3 * good.max()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_batched_views_match_the_float64_reference_view_by_view(device, backend, method):
    """One launch of six poses (cone, several rotations, a parallel view): each slice is its own pose's image."""
    if backend == "numba" and device != "cpu":
        pytest.skip("Numba runs on the CPU only")
    mu = _phantom()
    base = _geoms(mu.shape, SPACING, "cone")
    geoms = [
        base.with_pose(a, b, c) for a, b, c in [(0, 0, 0), (30, 10, 5), (-45, -20, 90), (90, 0, 0), (12.5, 33.0, -7.0)]
    ]
    geoms.append(_geoms(mu.shape, SPACING, "parallel"))
    geoms[-1] = Geometry(
        **{k: v for k, v in geoms[-1].to_dict().items() if k not in ("kind", "version")}
        | {"pixel_pitch": base.pixel_pitch}
    )
    proj = _proj(mu, backend, device, method=method, pixel_samples=2)
    stack = proj.sweep(geoms).cpu().numpy()
    assert stack.shape == (len(geoms),) + base.detector_shape
    refs = [_reference(mu, SPACING, g, 2, method, proj.step) for g in geoms]
    for v, ref in enumerate(refs):
        assert ref.max() > 0.2
        assert _rel(stack[v], ref) < 3e-6, (v, _rel(stack[v], ref))
        np.testing.assert_allclose(stack[v], ref, rtol=1e-5, atol=1e-6 * ref.max())
        # each slice belongs to its own pose: every other pose's reference is far off
        assert min(_rel(stack[v], r) for w, r in enumerate(refs) if w != v) > 0.01


@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_warp_and_numba_pose_kernels_agree_and_threads_do_not_matter(method):
    mu = _random_margins()
    geoms = [_geoms(mu.shape, SPACING, p) for p in ("cone", "parallel")]
    geoms = [
        geoms[0],
        geoms[0].with_pose(40.0, -5.0),
        Geometry(
            **{k: v for k, v in geoms[1].to_dict().items() if k not in ("kind", "version")}
            | {"pixel_pitch": geoms[0].pixel_pitch}
        ),
    ]
    runs = {}
    for backend in BACKENDS:
        for t in (1, 2, 3):
            p = RayProjector(
                mu=mu, spacing=SPACING, method=method, pixel_samples=2, backend=backend, threads=t, device="cpu"
            )
            runs[backend, t] = p.sweep(geoms).numpy()
    for backend in BACKENDS:
        for t in (2, 3):
            np.testing.assert_array_equal(runs[backend, t], runs[backend, 1])
    np.testing.assert_allclose(runs["numba", 1], runs["warp", 1], rtol=2e-6, atol=1e-7)


def test_numba_is_the_ray_default_for_attenuation_and_is_accurate():
    """CarmProjector(model='attenuation', backend='numba') casts rays: parallel AP view against float64."""
    from synxray.carm.projector import CarmProjector

    hu = synxray.head_phantom(24, hu=True).astype(np.float32)
    mu = np.maximum(0.02 * (1.0 + hu.astype(np.float64) / 1000.0), 0.0)
    g = Geometry(detector_shape=(20, 20), pixel_pitch=(1.3, 1.3), projection="parallel")
    proj = CarmProjector(hu, model="attenuation", spacing=SPACING, backend="numba", air_hu=None, method="ray")
    assert proj.method == "ray" and proj.renderer.projector(0).backend == "numba"
    got = proj.render(g).integral.numpy()
    ref = _reference(mu, SPACING, g, 1, "trilinear", proj.renderer.projector(0).step)
    assert _rel(got, ref) < 1e-5
    # the default, Joseph rays, against the float64 trilinear field at a fine step
    default = CarmProjector(hu, model="attenuation", spacing=SPACING, backend="numba", air_hu=None)
    assert default.method == "joseph" and default.renderer.projector(0).method == "joseph"
    fine = _reference(mu, SPACING, g, 1, "trilinear", 0.05 * min(SPACING))
    assert _rel(default.render(g).integral.numpy(), fine) < 1e-3
    splat = CarmProjector(hu, model="attenuation", spacing=SPACING, backend="numba", air_hu=None, method="splat")
    assert _rel(splat.render(g).integral.numpy(), ref) > 10 * _rel(got, ref)  # the old default was the splat


def test_pose_table_rays_are_the_documented_pixel_rays():
    shape = (10, 12, 11)
    for projection in ("cone", "parallel"):
        g = _geoms(shape, SPACING, projection)
        t = pose_table(g, shape, SPACING)
        H, W = g.detector_shape
        r, c = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
        o = t[0] + r[..., None] * t[1] + c[..., None] * t[2]
        d = t[3] + r[..., None] * t[4] + c[..., None] * t[5]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        po, pd = pixel_rays(g, shape, SPACING)
        np.testing.assert_allclose(d, pd, atol=1e-12)
        off = o - po
        np.testing.assert_allclose(off - (off * pd).sum(-1, keepdims=True) * pd, 0.0, atol=1e-9)


@pytest.mark.parametrize("bad", [-1, 1, 65, 2.5, True, "8"])
def test_bad_skip_block_rejected(bad):
    with pytest.raises(ValueError, match="skip_block must be 0"):
        RayProjector(mu=np.ones((3, 3, 3), np.float32), device="cpu", skip_block=bad)


def test_numba_integrate_poses_rejects_bad_arrays():
    mu = np.ones((3, 3, 3), np.float32)
    box = (np.zeros(3), np.full(3, 3.0))
    tab = np.zeros((1, 6, 3))
    with pytest.raises(ValueError, match="poses must be"):
        ray_numba.integrate_poses(
            mu, (1, 1, 1), np.zeros((1, 5, 3)), (2, 2), 1, "trilinear", 0.5, box, np.empty(4, np.float32)
        )
    with pytest.raises(ValueError, match="out must be"):
        ray_numba.integrate_poses(mu, (1, 1, 1), tab, (2, 2), 1, "trilinear", 0.5, box, np.empty(4))
    with pytest.raises(ValueError, match="unknown method"):
        ray_numba.integrate_poses(mu, (1, 1, 1), tab, (2, 2), 1, "cone", 0.5, box, np.empty(4, np.float32))

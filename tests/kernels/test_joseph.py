"""Joseph ray kernels (kernels/joseph_numba.py, kernels/joseph_warp.py) against independent references.

References: the float64 NumPy integral of the trilinear field (kernels/ray_numpy.py, the
midpoint rule at a step of 1/50 of the smallest spacing), and for a constant volume the
exact ``mu * chord`` from the float64 box intersection.  Joseph's rule (one bilinear sample
per slab of the dominant axis) is not the trilinear integral, so the comparison on smooth
fields asserts a relative L2 below 1e-3 (measured: 3e-6 to 1e-4 on the fields here); the
Warp kernel is checked against the Numba one on every Warp device present.
"""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from synxray.carm import Geometry
from synxray.carm.rays import pose_table
from synxray.kernels import joseph_numba, ray_numpy

SHAPE = (20, 24, 28)
SPACING = (1.0, 0.8, 1.2)

# (primary, secondary) of cone poses whose central ray is dominated by axis 0, 2, 1, then obliques
AXIS_POSES = {0: (0.0, 0.0), 2: (90.0, 0.0), 1: (0.0, 90.0)}
OBLIQUE_POSES = ((30.0, 20.0), (-45.0, 60.0), (50.0, -40.0))


def smooth(shape, sigma=2.0, seed=0):
    rng = np.random.default_rng(seed)
    field = gaussian_filter(rng.random(shape), sigma, mode="nearest")
    field = (field - field.min()) / max(np.ptp(field), 1e-12)
    return np.ascontiguousarray(0.01 + 0.02 * field, dtype=np.float32)


def full_box(shape):
    return np.zeros(3), np.asarray(shape, dtype=np.float64)


def cone(primary, secondary, det=(16, 16), pitch=3.0):
    return Geometry(
        detector_shape=det, pixel_pitch=(pitch, pitch), sid=150.0, sdd=300.0, primary=primary, secondary=secondary
    )


def rays_of(table, H, W):
    """Origins and unit directions (CT frame mm) of the pixels of one pose table, (H * W, 3) each."""
    r, c = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    r, c = r.reshape(-1, 1), c.reshape(-1, 1)
    o = table[0] + r * table[1] + c * table[2]
    d = table[3] + r * table[4] + c * table[5]
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def reference(mu, spacing, table, H, W):
    o, d = rays_of(table, H, W)
    with np.errstate(invalid="ignore"):  # rays that miss the box (masked out in the reference)
        return ray_numpy.integrate(mu.astype(np.float64), spacing, o, d, "trilinear", 0.02 * min(spacing))


def exact_constant(value, shape, spacing, table, H, W):
    o, d = rays_of(table, H, W)
    sp = np.asarray(spacing, dtype=np.float64)
    t0, t1 = ray_numpy.box_chord(o / sp + 0.5, d / sp, np.zeros(3), np.asarray(shape, dtype=np.float64))
    return value * np.clip(t1 - t0, 0.0, None)


def numba_image(mu, spacing, tables, H, W, box=None, **kw):
    tables = np.asarray(tables, dtype=np.float64).reshape(-1, 6, 3)
    out = np.full(len(tables) * H * W, np.nan, np.float32)
    joseph_numba.integrate_poses(mu, spacing, tables, (H, W), box or full_box(mu.shape), out, **kw)
    return out


def warp_image(mu, spacing, tables, H, W, device, box=None, **kw):
    import warp as wp

    from synxray.kernels import joseph_warp

    tables = np.asarray(tables, dtype=np.float64).reshape(-1, 6, 3)
    out = wp.full(len(tables) * H * W, np.nan, dtype=wp.float32, device=device)
    poses = wp.array(tables, dtype=wp.vec3d, device=device)
    mu_wp = wp.array(mu, dtype=wp.float32, device=device)
    joseph_warp.integrate_poses(mu_wp, spacing, poses, (H, W), box or full_box(mu.shape), out, device=device, **kw)
    return out.numpy()


def rel_l2(a, b):
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


def dominant_axis(table, spacing, r, c):
    d = (table[3] + r * table[4] + c * table[5]) / np.asarray(spacing)
    return int(np.argmax(np.abs(d)))


def parallel_table(o0, ob, oc, d):
    return np.array([o0, ob, oc, d, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)], dtype=np.float64)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_each_dominant_axis_matches_trilinear_integral(axis):
    mu = smooth(SHAPE)
    table = pose_table(cone(*AXIS_POSES[axis]), SHAPE, SPACING)
    assert dominant_axis(table, SPACING, 7.5, 7.5) == axis  # the pose really exercises this axis
    img = numba_image(mu, SPACING, table, 16, 16)
    ref = reference(mu, SPACING, table, 16, 16)
    assert (ref > 0).mean() > 0.5  # most rays cross the volume
    assert rel_l2(img, ref) < 1e-3
    assert np.all(img[ref == 0] == 0)


@pytest.mark.parametrize("pose", OBLIQUE_POSES)
def test_oblique_cone_poses_match_trilinear_integral(pose):
    mu = smooth(SHAPE, seed=1)
    table = pose_table(cone(*pose), SHAPE, SPACING)
    img = numba_image(mu, SPACING, table, 16, 16)
    ref = reference(mu, SPACING, table, 16, 16)
    assert rel_l2(img, ref) < 1e-3
    assert np.abs(img - ref).max() < 5e-3 * ref.max()


def test_rough_field_error_is_bounded_but_not_zero():
    # white noise: Joseph's per-slab sampling differs visibly from the trilinear integral, within a few %
    mu = np.random.default_rng(3).random(SHAPE).astype(np.float32) * 0.02
    table = pose_table(cone(*OBLIQUE_POSES[0]), SHAPE, SPACING)
    err = rel_l2(numba_image(mu, SPACING, table, 16, 16), reference(mu, SPACING, table, 16, 16))
    assert 1e-4 < err < 5e-2


@pytest.mark.parametrize("pose", [AXIS_POSES[0], AXIS_POSES[1], AXIS_POSES[2], *OBLIQUE_POSES])
def test_constant_volume_integrates_to_mu_times_chord(pose):
    mu = np.full(SHAPE, 0.02, np.float32)
    table = pose_table(cone(*pose), SHAPE, SPACING)
    img = numba_image(mu, SPACING, table, 16, 16)
    exact = exact_constant(0.02, SHAPE, SPACING, table, 16, 16)
    assert (exact > 0).any()
    np.testing.assert_allclose(img, exact, rtol=2e-6, atol=2e-6 * exact.max())


def test_parallel_projection_on_faces_edges_and_beyond():
    # rays along axis 0 on a half-voxel grid: outside the volume, exactly on its faces and edges, inside
    shape, sp = (6, 7, 8), (1.0, 1.0, 1.0)
    mu = smooth(shape, sigma=1.5, seed=2)
    H, W = 2 * shape[1] + 3, 2 * shape[2] + 3
    table = parallel_table((-20.0, -1.0, -1.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.5), (1.0, 0.0, 0.0))
    img = numba_image(mu, sp, table, H, W).reshape(H, W)
    ref = reference(mu, sp, table, H, W).reshape(H, W)
    # rows/columns 0 and -1 lie half a voxel beyond the faces: zero; 1 and -2 lie on the faces (u = 0 and n)
    assert np.all(img[[0, -1], :] == 0) and np.all(img[:, [0, -1]] == 0)
    assert np.all(img[1, 1:-1] > 0) and np.all(img[-2, 1:-1] > 0)
    np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-7)  # rays along the axis: exact up to rounding
    const = numba_image(np.full(shape, 0.03, np.float32), sp, table, H, W)
    np.testing.assert_allclose(const, exact_constant(0.03, shape, sp, table, H, W), rtol=2e-6, atol=1e-8)


def test_grazing_rays_enter_through_side_faces():
    # parallel rays tilted 3 degrees from axis 0 graze the faces u_1 = 0 and u_1 = h: partial end slabs
    shape, sp = (30, 10, 10), (1.0, 1.0, 1.0)
    mu = smooth(shape, sigma=2.0, seed=4)
    tilt = np.deg2rad(3.0)
    d = (np.cos(tilt), np.sin(tilt), 0.0)
    H, W = 41, 9
    table = parallel_table((-40.0, -4.0, 0.3), (0.0, 0.35, 0.0), (0.0, 0.0, 1.0), d)
    img = numba_image(mu, sp, table, H, W)
    ref = reference(mu, sp, table, H, W)
    exact = exact_constant(0.02, shape, sp, table, H, W)
    o, dd = rays_of(table, H, W)
    t0, t1 = ray_numpy.box_chord(o + 0.5, dd, np.zeros(3), np.asarray(shape, float))
    enters_side = (t1 > t0) & ((o[:, 1] + 0.5 + t0 * dd[:, 1]) > 1e-9)  # first point not on the u_0 = 0 face
    assert enters_side.sum() > 20
    assert rel_l2(img, ref) < 1e-3
    const = numba_image(np.full(shape, 0.02, np.float32), sp, table, H, W)
    np.testing.assert_allclose(const, exact, rtol=2e-6, atol=2e-6 * exact.max())


def test_rays_starting_inside_the_volume():
    # only t >= 0 counts: rays from points inside the volume integrate from there (a partial first slab)
    mu = smooth(SHAPE, seed=11)
    table = parallel_table((3.3, 2.1, 4.7), (0.0, 1.1, 0.4), (0.9, 0.0, 1.3), (0.6, -0.3, 0.74))
    img = numba_image(mu, SPACING, table, 9, 9)
    ref = reference(mu, SPACING, table, 9, 9)
    assert rel_l2(img, ref) < 1e-3
    const = numba_image(np.full(SHAPE, 0.02, np.float32), SPACING, table, 9, 9)
    exact = exact_constant(0.02, SHAPE, SPACING, table, 9, 9)
    full = exact_constant(0.02, SHAPE, SPACING, table - np.array([table[3] * 100, *np.zeros((5, 3))]), 9, 9)
    assert (exact < full - 0.01).sum() > 40  # most rays start inside: the part behind them is left out
    np.testing.assert_allclose(const, exact, rtol=2e-6, atol=2e-6 * exact.max())


@pytest.mark.parametrize("shape, pitch", [((1, 12, 14), 2.5), ((16, 1, 1), 0.3)])
@pytest.mark.parametrize("pose", [(0.0, 0.0), (90.0, 0.0), (0.0, 90.0), (30.0, 20.0)])
def test_single_voxel_axes(shape, pitch, pose):
    # a 1 x n x n slab and an n x 1 x 1 rod, seen along and across their single-voxel axes.  Oblique
    # rays cross them in one to three slab segments, each sampled once at its midpoint, so the rule's
    # error is larger there (measured 3e-6 to 3e-3; it falls as the square of the in-plane voxel size)
    sp = (1.5, 1.0, 0.9)
    mu = smooth(shape, sigma=3.0, seed=5)
    table = pose_table(cone(*pose, det=(13, 13), pitch=pitch), shape, sp)
    img = numba_image(mu, sp, table, 13, 13)
    ref = reference(mu, sp, table, 13, 13)
    assert (ref > 0).sum() >= 1
    assert rel_l2(img, ref) < 5e-3
    const = numba_image(np.full(shape, 0.02, np.float32), sp, table, 13, 13)
    exact = exact_constant(0.02, shape, sp, table, 13, 13)
    np.testing.assert_allclose(const, exact, rtol=2e-6, atol=2e-6 * exact.max())


def test_support_box_gives_the_full_box_image():
    from synxray.kernels.ray_warp import support_box

    mu = np.zeros((24, 26, 22), np.float32)
    mu[5:17, 6:20, 4:15] = smooth((12, 14, 11), seed=6)
    box = support_box(mu, "trilinear")
    assert (box[0] > 0).all() and (box[1] < mu.shape).all()
    tables = [pose_table(cone(*p), mu.shape, SPACING) for p in (AXIS_POSES[0], AXIS_POSES[2], OBLIQUE_POSES[1])]
    full = numba_image(mu, SPACING, tables, 16, 16)
    clipped = numba_image(mu, SPACING, tables, 16, 16, box=box)
    np.testing.assert_allclose(clipped, full, rtol=1e-5, atol=1e-7)
    empty = numba_image(mu, SPACING, tables, 16, 16, box=(np.zeros(3), np.zeros(3)))
    assert np.all(empty == 0)


def test_orders_threads_and_batches_agree_bit_for_bit():
    mu = smooth(SHAPE, seed=7)
    tables = np.stack([pose_table(cone(*p, det=(19, 23)), SHAPE, SPACING) for p in (AXIS_POSES[1], OBLIQUE_POSES[2])])
    base = numba_image(mu, SPACING, tables, 19, 23, threads=1)
    assert np.isfinite(base).all() and (base > 0).any()
    for kw in (
        {"threads": 2},
        {"threads": 3, "order": "rays"},
        {"order": "rays", "threads": 1},
        {"tile": (4, 64)},
        {"tile": (64, 4), "threads": 2},
        {"tile": (3, 7)},
    ):
        np.testing.assert_array_equal(numba_image(mu, SPACING, tables, 19, 23, **kw), base)
    for v in range(2):  # each view of the batch is the single-view image
        np.testing.assert_array_equal(
            numba_image(mu, SPACING, tables[v], 19, 23), base[v * 19 * 23 : (v + 1) * 19 * 23]
        )


def test_warp_matches_numba_on_every_device(device):
    mu = smooth(SHAPE, seed=8)
    poses = [AXIS_POSES[0], AXIS_POSES[1], AXIS_POSES[2], *OBLIQUE_POSES]
    tables = np.stack([pose_table(cone(*p), SHAPE, SPACING) for p in poses])
    par = Geometry(detector_shape=(16, 16), pixel_pitch=(2.0, 2.0), projection="parallel", primary=20.0, secondary=10.0)
    tables = np.concatenate([tables, pose_table(par, SHAPE, SPACING)[None]])
    assert np.any(tables[-1, 1] != 0) and np.all(tables[-1, 4:] == 0)  # parallel: ob, oc set, db = dc = 0
    ref = numba_image(mu, SPACING, tables, 16, 16)
    box = (np.array([0.5, 0.0, 1.0]), np.array([19.0, 24.0, 27.5]))
    for order in ("tiles", "rays"):
        img = warp_image(mu, SPACING, tables, 16, 16, device, order=order)
        np.testing.assert_allclose(img, ref, rtol=1e-5, atol=1e-6 * ref.max())
    clipped = warp_image(mu, SPACING, tables, 16, 16, device, box=box)
    np.testing.assert_allclose(
        clipped, numba_image(mu, SPACING, tables, 16, 16, box=box), rtol=1e-5, atol=1e-6 * ref.max()
    )
    assert rel_l2(clipped, ref) > 1e-4  # the clip box really removes mu
    for shape in ((1, 12, 14), (16, 1, 1)):
        m = smooth(shape, seed=9)
        t = pose_table(cone(30.0, 20.0, det=(12, 12), pitch=2.5), shape, SPACING)
        np.testing.assert_allclose(
            warp_image(m, SPACING, t, 12, 12, device), numba_image(m, SPACING, t, 12, 12), rtol=1e-5, atol=1e-8
        )


def test_warp_cpu_is_identical_for_any_thread_count_and_order():
    # 19 x 23 pixels: neither kernel's tiles divide the detector (padding threads, partial tiles)
    mu = smooth(SHAPE, seed=10)
    tables = np.stack([pose_table(cone(*p, det=(19, 23)), SHAPE, SPACING) for p in OBLIQUE_POSES])
    base = warp_image(mu, SPACING, tables, 19, 23, "cpu", threads=1)
    assert np.isfinite(base).all() and (base > 0).mean() > 0.5
    for kw in (
        {"threads": 2},
        {"threads": 5},
        {"threads": 1, "order": "rays"},
        {"threads": 3, "order": "rays"},
        {"tile": (4, 64)},
        {"tile": (64, 4), "threads": 2},
        {"tile": (3, 7)},
    ):
        np.testing.assert_array_equal(warp_image(mu, SPACING, tables, 19, 23, "cpu", **kw), base)
    np.testing.assert_array_equal(base, numba_image(mu, SPACING, tables, 19, 23))


def test_bad_arguments_raise_one_clear_error():
    mu = smooth((4, 5, 6))
    table = pose_table(cone(0.0, 0.0, det=(4, 4)), mu.shape, SPACING)[None]
    out = np.empty(16, np.float32)
    box = full_box(mu.shape)
    with pytest.raises(ValueError, match="float32"):
        joseph_numba.integrate_poses(mu.astype(np.float64), SPACING, table, (4, 4), box, out)
    with pytest.raises(ValueError, match="C-contiguous"):
        joseph_numba.integrate_poses(np.asfortranarray(mu), SPACING, table, (4, 4), box, out)
    with pytest.raises(ValueError, match="spacing"):
        joseph_numba.integrate_poses(mu, (1.0, 0.0, 1.0), table, (4, 4), box, out)
    with pytest.raises(ValueError, match=r"\(V, 6, 3\)"):
        joseph_numba.integrate_poses(mu, SPACING, table[:, :5], (4, 4), box, out)
    with pytest.raises(ValueError, match="out must be"):
        joseph_numba.integrate_poses(mu, SPACING, table, (4, 4), box, np.empty(15, np.float32))
    with pytest.raises(ValueError, match="order"):
        joseph_numba.integrate_poses(mu, SPACING, table, (4, 4), box, out, order="slices")


def test_warp_bad_arguments_raise_one_clear_error():
    import warp as wp

    from synxray.kernels import joseph_warp

    mu = smooth((4, 5, 6))
    table = pose_table(cone(0.0, 0.0, det=(4, 4)), mu.shape, SPACING)[None]
    mu_wp = wp.array(mu, device="cpu")
    poses = wp.array(table, dtype=wp.vec3d, device="cpu")
    out = wp.empty(16, dtype=wp.float32, device="cpu")
    box = full_box(mu.shape)
    with pytest.raises(ValueError, match="float32 Warp array"):
        joseph_warp.integrate_poses(wp.array(mu.astype(np.float64), device="cpu"), SPACING, poses, (4, 4), box, out)
    with pytest.raises(ValueError, match="poses must be"):
        joseph_warp.integrate_poses(mu_wp, SPACING, wp.array(table.reshape(-1)), (4, 4), box, out)
    with pytest.raises(ValueError, match="out must be"):
        joseph_warp.integrate_poses(mu_wp, SPACING, poses, (4, 4), box, wp.empty(15, dtype=wp.float32, device="cpu"))
    with pytest.raises(ValueError, match="order"):
        joseph_warp.integrate_poses(mu_wp, SPACING, poses, (4, 4), box, out, order="slices")
    flat_poses = wp.array(table.reshape(-1, 3), dtype=wp.vec3d, device="cpu")  # the (V * 6,) form
    joseph_warp.integrate_poses(mu_wp, SPACING, flat_poses, (4, 4), box, out)
    np.testing.assert_array_equal(out.numpy(), numba_image(mu, SPACING, table, 4, 4))


def test_tile_shape_follows_the_contiguous_axis():
    # a ray along axis 2 (the contiguous one) keeps the square tile; otherwise the tile is long along the
    # detector axis that moves the sample along axis 2
    def shape_for(p):
        g = cone(*p, det=(64, 64))
        return joseph_numba.tile_shape(pose_table(g, SHAPE, SPACING), SHAPE, SPACING, (64, 64))

    assert shape_for(AXIS_POSES[2]) == (joseph_numba.TILE, joseph_numba.TILE)
    for axis in (0, 1):
        tr, tc = shape_for(AXIS_POSES[axis])
        assert tr * tc == joseph_numba.TILE**2 and sorted((tr, tc)) == sorted(joseph_numba.LONG_TILE)
        # which way: the column step must move the ray's sample along axis 2 more than the row step does
        table = pose_table(cone(*AXIS_POSES[axis], det=(64, 64)), SHAPE, SPACING)
        o, d = rays_of(table, 64, 64)
        centre = np.asarray(SHAPE) * np.asarray(SPACING) / 2 - np.asarray(SPACING) / 2
        p = o + ((centre - o) * d).sum(1, keepdims=True) * d
        p = p.reshape(64, 64, 3)
        along_cols = abs(p[32, 33, 2] - p[32, 32, 2]) >= abs(p[33, 32, 2] - p[32, 32, 2])
        assert (tc > tr) == along_cols


def _holed(shape, seed):
    # a smooth field with empty space around it, a hole inside and empty end slabs
    mu = smooth(shape, seed=seed)
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    mu[(y**2 + x**2) > 0.6] = 0
    mu[np.abs(z) > 0.7] = 0
    mu[(y - 0.1) ** 2 + x**2 < 0.05] = 0
    return mu


@pytest.mark.parametrize("block", [4, 8])
def test_empty_space_grid_gives_the_same_image_bit_for_bit(device, block):
    # each ray's slabs clipped to its cells of the max-mu grid above 0: the samples cut off read zeros, and the
    # positions start at the chord's first inner slab either way, so the image is the same, bit for bit
    from synxray.kernels import ray_warp

    shape = (40, 44, 36)
    mu = _holed(shape, seed=3)
    grid = ray_warp.skip_grid(mu, block)
    assert 0.2 < (grid == 0).mean() < 0.8
    poses = [*AXIS_POSES.values(), *OBLIQUE_POSES]
    tables = np.stack([pose_table(cone(*p, det=(23, 29), pitch=2.5), shape, SPACING) for p in poses])
    base = numba_image(mu, SPACING, tables, 23, 29)
    assert (base > 0).mean() > 0.5
    for kw in ({}, {"order": "rays"}, {"tile": (4, 64)}):
        np.testing.assert_array_equal(numba_image(mu, SPACING, tables, 23, 29, grid=grid, block=block, **kw), base)
    import warp as wp

    g = wp.array(grid, dtype=wp.float32, device=device)
    ref = warp_image(mu, SPACING, tables, 23, 29, device)
    for order in ("tiles", "rays"):
        img = warp_image(mu, SPACING, tables, 23, 29, device, order=order, grid=g, block=block)
        np.testing.assert_array_equal(img, ref)
    if device == "cpu":
        np.testing.assert_array_equal(ref, base)

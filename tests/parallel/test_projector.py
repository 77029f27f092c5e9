"""The projector against independent references: the dictionary method, Numba, and closed forms."""

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import synxray
from synxray.kernels import project_dict
from synxray.kernels.fixed_point import fixed_matrix
from synxray.parallel.lut import LUT
from synxray.parallel.projector import COUNT_CACHE
from synxray.parallel.rotation import rotation_matrix

LAM = 3.6


def _random_volume(rng, shape, air=0.3):
    vol = rng.integers(0, 256, shape, dtype=np.uint8)
    vol[rng.random(shape) < air] = 0
    return vol


def _dict_ref(vol, ang, det, lut=None, lam=LAM):
    """The dictionary reference (float64 bins) and its count of bin-edge ties."""
    return project_dict.project(vol, rotation_matrix(*ang), det, lut or LUT(), lam, info=True)


def _assert_bins(D, D_ref, info):
    """D equals the float64 reference outside the bins next to a voxel at a bin edge; there, at most
    2 counts per such voxel differ.  Returns the mask of bins whose contents must agree exactly."""
    D = np.asarray(D)
    moved = int(np.abs(D.astype(np.int64) - D_ref).sum())
    assert moved <= 2 * info["ties"], (moved, info["ties"])
    exact = ~info["near_ties"]
    np.testing.assert_array_equal(D[exact], D_ref[exact])
    return exact


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-30), initial=0.0)


shapes = st.tuples(st.integers(1, 9), st.integers(1, 11), st.integers(1, 10))
angles = st.tuples(st.floats(-400, 400, allow_nan=False), st.floats(-400, 400, allow_nan=False))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=shapes, ang=angles, pad=st.tuples(st.integers(-2, 4), st.integers(-2, 4)), seed=st.integers(0, 2**31))
@example(shape=(1, 1, 2), ang=(1e-05, 0.0), pad=(0, -1), seed=0)
def test_counts_and_sums_match_dictionary_reference(backend_device, shape, ang, pad, seed):
    backend, device = backend_device
    vol = _random_volume(np.random.default_rng(seed), shape)
    det = (max(1, shape[1] + pad[0]), max(1, shape[2] + pad[1]))
    I_ref, D_ref, S_ref, info = _dict_ref(vol, ang, det)
    S, D = synxray.project(vol, ang, backend=backend, device=device, detector_shape=det)
    S, D = S.cpu().numpy(), D.cpu().numpy()
    same = _assert_bins(D, D_ref, info)
    np.testing.assert_allclose(S[same], S_ref[same], rtol=1e-5, atol=1e-5)
    img = synxray.render(vol, ang, backend=backend, device=device, detector_shape=det, lam=LAM).cpu().numpy()
    np.testing.assert_allclose(img[same], I_ref[same], rtol=1e-5, atol=1e-5)
    # every voxel is counted once, on the detector or off it (the reference counts those it drops);
    # a voxel at a bin edge on the detector's border may land on either side in fixed point (found by
    # hypothesis, pinned below: (1, 1, 2) at tx = 1e-5 on a 1 x 1 detector, cos(tx) rounds to exactly 1)
    assert abs(int(D.sum()) + info["dropped"] - vol.size) <= info["ties"]


def _framed(rng, shape, margin):
    """A random volume inside a frame of air: the cropped (extents) passes skip the frame."""
    vol = np.zeros(shape, np.uint8)
    inner = tuple(slice(min(m, s // 3), s - min(m, s // 3)) for m, s in zip(margin, shape))
    vol[inner] = _random_volume(rng, vol[inner].shape, air=0.2)
    return vol


deep = st.sampled_from([(130, 5, 6), (5, 131, 4), (4, 6, 133), (140, 3, 3)])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=deep, ang=angles, margin=st.tuples(*[st.integers(0, 20)] * 3), seed=st.integers(0, 2**31))
def test_deep_and_cropped_volumes_match_dictionary_reference(backend_device, shape, ang, margin, seed):
    # deeper than two 64-voxel slabs along any axis, uncropped (first pass) and cropped to the
    # per-line extents of the non-air voxels (second pass, counts cached)
    backend, device = backend_device
    vol = _framed(np.random.default_rng(seed), shape, margin)
    diag = int(np.ceil(np.linalg.norm(shape))) + 2
    det = (min(diag, 60), min(diag, 150))  # some views crop the detector too
    I_ref, D_ref, S_ref, info = _dict_ref(vol, ang, det)
    proj = synxray.Projector(
        vol, backend=backend, device=device, detector_shape=det, lam=LAM, cache_counts=True, threads=3
    )
    COUNT_CACHE.clear()
    for _ in range(3):
        S, D = (a.cpu().numpy() for a in proj.project(ang))
        same = _assert_bins(D, D_ref, info)
        np.testing.assert_allclose(S[same], S_ref[same], rtol=1e-5, atol=1e-5)
    assert proj._ext is not None  # the last pass was the cropped one


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    shape=st.tuples(st.integers(1, 40), st.integers(1, 48), st.integers(1, 44)), ang=angles, seed=st.integers(0, 2**31)
)
def test_warp_matches_numba_on_larger_volumes(device, shape, ang, seed):
    vol = _random_volume(np.random.default_rng(seed), shape)
    det = (shape[1] + 8, shape[2] + 6)
    Sw, Dw = synxray.project(vol, ang, backend="warp", device=device, detector_shape=det)
    Sn, Dn = synxray.project(vol, ang, backend="numba", detector_shape=det)
    np.testing.assert_array_equal(Dw.cpu().numpy(), Dn.numpy())
    assert _rel(Sw.cpu().numpy(), Sn.numpy()) <= 1e-5


@pytest.mark.parametrize("ang", [(0.0, 0.0), (20.0, -10.0), (37.3, 81.1), (90.0, 0.0), (0.0, -90.0), (135.0, 200.0)])
def test_single_voxel_lands_where_spec_predicts(backend_device, ang):
    backend, device = backend_device
    n, h, w = 7, 9, 12
    H, W = 21, 23
    i, j, k = 5, 2, 9
    vol = np.zeros((n, h, w), np.uint8)
    vol[i, j, k] = 200
    # SPEC 2 in plain float64: centred coordinates, M = Rx Ry, floor(c + 0.5)
    tx, ty = np.radians(ang)
    rx = np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]])
    ry = np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]])
    xr, yr, _ = (rx @ ry) @ np.array([j - (h - 1) / 2, k - (w - 1) / 2, i - (n - 1) / 2])
    row = int(np.floor(xr + (H - 1) / 2 + 0.5))
    col = int(np.floor(yr + (W - 1) / 2 + 0.5))
    S, D = synxray.project(vol, ang, backend=backend, device=device, detector_shape=(H, W))
    S = S.cpu().numpy()
    assert np.count_nonzero(S) == 1
    assert S[row, col] == pytest.approx(200 * LUT().table()[200], rel=1e-6)
    assert D.cpu().numpy().sum() == n * h * w


def test_zero_angles_give_lam_times_mean_weight_along_slices(backend_device):
    backend, device = backend_device
    vol = _random_volume(np.random.default_rng(3), (13, 10, 17))
    w = LUT().weights()
    expect = LAM * w[vol].mean(axis=0)
    img = synxray.render(vol, (0.0, 0.0), backend=backend, device=device)
    np.testing.assert_allclose(img.cpu().numpy(), expect, rtol=1e-6)


@pytest.mark.parametrize("turn", [(360.0, 0.0), (0.0, -360.0), (720.0, 360.0)])
def test_full_turn_gives_same_image(backend_device, turn):
    backend, device = backend_device
    vol = synxray.head_phantom((20, 24, 22))
    base = (23.0, -41.0)
    a = synxray.render(vol, base, backend=backend, device=device)
    b = synxray.render(vol, (base[0] + turn[0], base[1] + turn[1]), backend=backend, device=device)
    # M differs from the unturned one only by float64 rounding of cos/sin; bins are the same here
    np.testing.assert_array_equal(a.cpu().numpy(), b.cpu().numpy())


def test_output_dtype_shape_device(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom((6, 10, 14))
    img = synxray.render(vol, (10.0, 5.0), backend=backend, device=device, detector_shape=(12, 16))
    assert img.dtype == torch.float32 and tuple(img.shape) == (12, 16)
    assert img.device.type == ("cuda" if device.startswith("cuda") else "cpu")
    S, D = synxray.project(vol, (10.0, 5.0), backend=backend, device=device)
    assert S.dtype == torch.float32 and D.dtype == torch.int32 and tuple(S.shape) == (10, 14)
    assert torch.isfinite(img).all() and (img >= 0).all()
    assert float(img.max()) <= LAM * LUT().weights().max() * (1 + 1e-6)


def test_render_shares_memory_with_warp_array(device, monkeypatch):
    import warp as wp

    from synxray.parallel import projector as render_mod

    made = []
    orig = render_mod.Projector._new_output

    def spy(self, shape):
        arr, tensor = orig(self, shape)
        made.append(arr)
        return arr, tensor

    monkeypatch.setattr(render_mod.Projector, "_new_output", spy)
    img = synxray.render(synxray.head_phantom((8, 8, 8)), (5.0, 5.0), backend="warp", device=device)
    (arr,) = made
    assert isinstance(arr, wp.array)
    assert img.data_ptr() == arr.ptr
    # writing through the Warp array is seen by the tensor
    arr.fill_(7.0)
    assert float(img[3, 4]) == 7.0


def test_sweep_keeps_volume_resident_and_matches_single_views(backend_device, monkeypatch):
    backend, device = backend_device
    from synxray.kernels import project_numba, project_warp

    vol = synxray.head_phantom((16, 20, 18))
    seen = []  # data pointer of the volume each kernel call reads
    for mod, name in [
        (project_warp, "accumulate_cpu"),
        (project_warp, "accumulate_blocked"),
        (project_numba, "accumulate"),
    ]:
        real = getattr(mod, name)

        def spy(v, *a, _real=real, **k):
            seen.append(v.ptr if hasattr(v, "ptr") else v.ctypes.data)
            return _real(v, *a, **k)

        monkeypatch.setattr(mod, name, spy)
    proj = synxray.Projector(vol, backend=backend, device=device)
    pairs = [(0.0, 0.0), (15.0, -5.0), (-120.0, 30.0), (90.0, 90.0)]
    views = proj.sweep(pairs)
    assert tuple(views.shape) == (4, 20, 18)
    # every view read the one resident copy: on the CPU the caller's own array (no copy at all)
    assert len(seen) == len(pairs) and len(set(seen)) == 1
    if device == "cpu":
        assert seen[0] == vol.ctypes.data
    for v, a in enumerate(pairs):
        np.testing.assert_array_equal(
            views[v].cpu().numpy(), synxray.render(vol, a, backend=backend, device=device).cpu().numpy()
        )


def test_numba_thread_count_does_not_change_counts():
    from synxray.kernels import project_numba

    vol = _random_volume(np.random.default_rng(5), (17, 15, 13))
    q = fixed_matrix(rotation_matrix(31.0, -12.0))
    S1, D1 = project_numba.accumulate(vol, LUT().weights().astype(np.float32), q, (15, 13), nchunks=1)
    S2, D2 = project_numba.accumulate(vol, LUT().weights().astype(np.float32), q, (15, 13), nchunks=5)
    np.testing.assert_array_equal(D1, D2)
    assert _rel(S2, S1) <= 1e-6


def test_custom_lut_and_lam(backend_device):
    backend, device = backend_device
    vol = _random_volume(np.random.default_rng(9), (5, 6, 7))
    lut = LUT([(0, 127), (128, 255)], [0.5, 1.5])
    I_ref, D_ref, _, info = _dict_ref(vol, (12.0, 34.0), (6, 7), lut, 2.5)
    assert info["ties"] == 0
    img = synxray.render(vol, (12.0, 34.0), lam=2.5, lut=lut, backend=backend, device=device)
    np.testing.assert_allclose(img.cpu().numpy(), I_ref, rtol=1e-5)


@pytest.mark.parametrize("method", ["lines", "direct"])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("ang", [(0.0, 0.0), (23.0, -71.0), (90.0, 45.0), (-200.0, 13.0)])
def test_every_warp_method_and_walk_axis_matches_numba(device, method, axis, ang):
    # the GPU path (run-accumulating walk along the rays) is checked here on whatever device is present
    import warp as wp

    from synxray.kernels import project_numba, project_warp

    vol = _random_volume(np.random.default_rng(11), (14, 19, 16))
    det = (23, 21)
    q = fixed_matrix(rotation_matrix(*ang))
    wt = LUT().weights().astype(np.float32)
    S = wp.zeros(det[0] * det[1], dtype=wp.float32, device=device)
    D = wp.zeros(det[0] * det[1], dtype=wp.int32, device=device)
    project_warp.accumulate(
        wp.array(vol.ravel(), dtype=wp.uint8, device=device),
        wp.array(wt, device=device),
        q,
        vol.shape,
        det,
        axis,
        S,
        D,
        method,
    )
    Sn, Dn = project_numba.accumulate(vol, wt, q, det)
    np.testing.assert_array_equal(D.numpy(), Dn)
    assert _rel(S.numpy(), Sn) <= 1e-5

"""Render modes (SPEC 5): bilinear splat, supersampling, float64 and fixed-point sums, count cache."""

import numpy as np
import pytest

import synxray
from synxray.parallel.lut import LUT
from synxray.parallel.projector import COUNT_CACHE

LAM = 3.6
W = LUT().weights()


def _vol(seed, shape, air=0.3):
    rng = np.random.default_rng(seed)
    v = rng.integers(0, 256, shape, dtype=np.uint8)
    v[rng.random(shape) < air] = 0
    return v


def _reference(vol, angles, det, splat, s, contributions=False):
    """S and D in plain float64 NumPy from SPEC 2 and 5, every sub-voxel explicit."""
    n, h, w = vol.shape
    H, Wd = det
    tx, ty = np.radians(angles)
    rx = np.array([[1, 0, 0], [0, np.cos(tx), -np.sin(tx)], [0, np.sin(tx), np.cos(tx)]])
    ry = np.array([[np.cos(ty), 0, np.sin(ty)], [0, 1, 0], [-np.sin(ty), 0, np.cos(ty)]])
    m = rx @ ry
    off = (2 * np.arange(s) + 1) / (2 * s) - 0.5
    i, j, k, a, b, c = np.meshgrid(np.arange(n), np.arange(h), np.arange(w), off, off, off, indexing="ij")
    x = j + b - (h - 1) / 2
    y = k + c - (w - 1) / 2
    z = i + a - (n - 1) / 2
    xr = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + (H - 1) / 2
    yr = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + (Wd - 1) / 2
    wv = W[vol[i, j, k]].ravel()
    xr, yr = xr.ravel(), yr.ravel()
    S = np.zeros((H, Wd))
    D = np.zeros((H, Wd))
    C = np.zeros((H, Wd))  # sub-voxel contributions per bin (for the fixed-point quantisation bound)
    if splat == "nearest":
        corners = [(np.floor(xr + 0.5), np.floor(yr + 0.5), np.ones_like(xr))]
    else:
        r0, c0 = np.floor(xr), np.floor(yr)
        fr, fc = xr - r0, yr - c0
        corners = [
            (r0 + dr, c0 + dc, (fr if dr else 1 - fr) * (fc if dc else 1 - fc)) for dr in (0, 1) for dc in (0, 1)
        ]
    for r, c, a in corners:
        ok = (r >= 0) & (r < H) & (c >= 0) & (c < Wd)
        np.add.at(S, (r[ok].astype(int), c[ok].astype(int)), a[ok] * wv[ok])
        np.add.at(D, (r[ok].astype(int), c[ok].astype(int)), a[ok])
        np.add.at(C, (r[ok].astype(int), c[ok].astype(int)), (a[ok] > 0).astype(float))
    if contributions:
        return S / s**3, D / s**3, C
    return S / s**3, D / s**3


MODES = [("nearest", 1), ("nearest", 2), ("bilinear", 1), ("bilinear", 3)]


@pytest.mark.parametrize("splat, s", MODES)
@pytest.mark.parametrize("accumulate", ["float32", "float64", "fixed"])
@pytest.mark.parametrize("ang", [(0.0, 0.0), (20.0, -35.0), (45.0, 45.0), (-90.0, 17.0)])
def test_modes_match_float64_numpy_reference(backend_device, splat, s, accumulate, ang):
    backend, device = backend_device
    vol = _vol(1, (6, 9, 7))
    det = (12, 11)
    S_ref, D_ref, C = _reference(vol, ang, det, splat, s, contributions=True)
    S, D = synxray.project(
        vol,
        ang,
        backend=backend,
        device=device,
        detector_shape=det,
        splat=splat,
        supersample=s,
        accumulate=accumulate,
        cache_counts=False,
    )
    S, D = S.cpu().numpy(), D.cpu().numpy()
    if accumulate == "fixed":
        # the quantisation bound per bin: each contribution carries w rounded to 2**-16 (error <= 2**-17)
        # and, bilinear, a splat fraction within 4 units of 2**-16 of exact; sums are exact integers
        frac = 4 * 2.0**-16 if splat == "bilinear" else 0.0
        d_tol = C * frac / s**3
        s_tol = C * (2.0**-17 + W.max() * frac) / s**3 + 1e-12
        if splat == "nearest":
            np.testing.assert_array_equal(D, D_ref)  # sub-voxel counts are exact
        assert np.all(np.abs(D - D_ref) <= d_tol + 1e-12)
        assert np.all(np.abs(S - S_ref) <= s_tol)
    else:
        tol = {"float32": 2e-5, "float64": 1e-9}[accumulate]
        np.testing.assert_allclose(D, D_ref, rtol=tol, atol=tol)
        np.testing.assert_allclose(S, S_ref, rtol=tol, atol=tol * W.max())
    img = (
        synxray.render(
            vol,
            ang,
            backend=backend,
            device=device,
            detector_shape=det,
            splat=splat,
            supersample=s,
            accumulate=accumulate,
            cache_counts=False,
        )
        .cpu()
        .numpy()
    )
    expect = np.where(D_ref > 0, LAM * S_ref / np.where(D_ref > 0, D_ref, 1), 0.0)
    if splat == "bilinear":
        # bins at the rim with a vanishing fraction of one voxel are ill-conditioned ratios
        # (fixed point floors each fraction to 2**-16: relative error ~ contributions / (D * 65536))
        keep = D_ref > (0.1 if accumulate == "fixed" else 1e-3)
        np.testing.assert_allclose(
            img[keep],
            expect[keep],
            rtol=2e-3 if accumulate == "fixed" else 1e-4,
            atol=2e-3 if accumulate == "fixed" else 0,
        )
    else:
        if accumulate == "fixed":  # D exact, S within 2**-17 per voxel: I within lam * 2**-17, plus float32 output
            np.testing.assert_allclose(img, expect, rtol=1e-6, atol=LAM * 2.0**-17)
        else:
            np.testing.assert_allclose(img, expect, rtol=2e-5, atol=1e-4)


@pytest.mark.parametrize("splat, s", MODES)
def test_fixed_is_bit_identical_across_runs_backends_and_threads(device, splat, s):
    from synxray.kernels import project_numba
    from synxray.kernels.fixed_point import fixed_matrix
    from synxray.parallel.rotation import rotation_matrix

    vol = _vol(2, (15, 13, 17))
    kw = dict(splat=splat, supersample=s, accumulate="fixed", cache_counts=False, detector_shape=(19, 21))
    ang = (33.3, -61.7)
    runs = [synxray.project(vol, ang, backend="warp", device=device, **kw) for _ in range(2)]
    runs.append(synxray.project(vol, ang, backend="numba", **kw))
    for S, D in runs[1:]:
        assert np.array_equal(S.cpu().numpy(), runs[0][0].cpu().numpy())
        assert np.array_equal(D.cpu().numpy(), runs[0][1].cpu().numpy())
    q = fixed_matrix(rotation_matrix(*ang))
    wq = np.round(W * 65536).astype(np.int64)
    per_threads = [
        project_numba.accumulate(vol, wq, q, (19, 21), nchunks=t, method="fixed", splat=splat, supersample=s)
        for t in (1, 2, 7)
    ]
    for S, D in per_threads[1:]:
        assert np.array_equal(S, per_threads[0][0]) and np.array_equal(D, per_threads[0][1])


@pytest.mark.parametrize("splat, s", [("nearest", 1), ("bilinear", 1), ("nearest", 2)])
def test_float32_matches_float64_on_2048_deep_rays(backend_device, splat, s):
    backend, device = backend_device
    vol = _vol(3, (2048, 3, 4), air=0.1)
    kw = dict(backend=backend, device=device, splat=splat, supersample=s, cache_counts=False)
    a = synxray.render(vol, (0.0, 0.0), accumulate="float32", **kw).cpu().numpy().astype(np.float64)
    b = synxray.render(vol, (0.0, 0.0), accumulate="float64", **kw).cpu().numpy().astype(np.float64)
    assert np.max(np.abs(a - b) / np.abs(b)) <= 1e-5


@pytest.mark.parametrize("accumulate", ["float32", "float64", "fixed"])
@pytest.mark.parametrize("splat, s", [("nearest", 1), ("bilinear", 1), ("nearest", 2)])
def test_cached_counts_render_is_bit_identical(backend_device, accumulate, splat, s):
    backend, device = backend_device
    if device.startswith("cuda") and accumulate != "fixed":
        pytest.skip("float atomics on a GPU have no fixed order; bit identity is promised for 'fixed' there")
    vol = synxray.head_phantom((18, 22, 20))  # air around the head: the cached pass crops and skips it
    kw = dict(
        backend=backend, device=device, splat=splat, supersample=s, accumulate=accumulate, detector_shape=(26, 24)
    )
    angles = [(0.0, 0.0), (27.0, -13.0), (90.0, 45.0)]
    uncached = synxray.Projector(vol, cache_counts=False, **kw).sweep(angles).cpu().numpy()
    COUNT_CACHE.clear()
    proj = synxray.Projector(vol, cache_counts=True, **kw)
    first = proj.sweep(angles).cpu().numpy()
    again = proj.sweep(angles).cpu().numpy()
    assert COUNT_CACHE.hits == len(angles) and COUNT_CACHE.misses == len(angles)
    assert proj._nonzero_box() != ((0, 18), (0, 22), (0, 20))  # the crop is real
    assert np.array_equal(first, uncached) and np.array_equal(again, uncached)
    # another volume of the same shape and a new LUT reuse the counts too
    other = synxray.Projector(_vol(4, (18, 22, 20)), lut=LUT([(0, 255)], [1.0]), cache_counts=True, **kw)
    ref = synxray.Projector(_vol(4, (18, 22, 20)), lut=LUT([(0, 255)], [1.0]), cache_counts=False, **kw)
    assert np.array_equal(other.sweep(angles).cpu().numpy(), ref.sweep(angles).cpu().numpy())
    assert COUNT_CACHE.hits == 2 * len(angles)


def test_air_threshold_drops_low_values_only(backend_device):
    backend, device = backend_device
    vol = _vol(5, (9, 10, 11), air=0.0)
    t = 40
    img = synxray.render(vol, (10.0, 20.0), backend=backend, device=device, air_threshold=t, cache_counts=False)
    clipped = np.where(vol < t, 0, vol).astype(np.uint8)
    ref = synxray.render(clipped, (10.0, 20.0), backend=backend, device=device, cache_counts=False)
    np.testing.assert_allclose(img.cpu().numpy(), ref.cpu().numpy(), rtol=1e-6)
    full = synxray.render(vol, (10.0, 20.0), backend=backend, device=device, cache_counts=False)
    assert not np.allclose(img.cpu().numpy(), full.cpu().numpy())


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(splat="cubic"), "unknown splat"),
        (dict(accumulate="float16"), "unknown accumulate"),
        (dict(supersample=0), "supersample"),
        (dict(supersample=2.0), "supersample"),
        (dict(air_threshold=-1), "air_threshold"),
    ],
)
def test_bad_modes(kw, match):
    with pytest.raises(ValueError, match=match):
        synxray.render(np.zeros((2, 2, 2), np.uint8), device="cpu", **kw)


def test_fixed_refuses_rays_it_cannot_sum_exactly():
    with pytest.raises(ValueError, match="use float64"):
        synxray.Projector(np.zeros((16384, 1, 1), np.uint8), device="cpu", accumulate="fixed", supersample=4)


@pytest.mark.parametrize("seed", range(4))
def test_nonzero_box_matches_numpy(seed):
    from synxray.kernels.project_numba import nonzero_box

    rng = np.random.default_rng(seed)
    vol = np.zeros((9, 11, 13), np.uint8)
    lo = rng.integers(0, 4, 3)
    hi = lo + rng.integers(1, 5, 3)
    vol[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = rng.integers(1, 256, tuple(hi - lo))
    w = W.copy()
    got = nonzero_box(vol, w)
    nz = w[vol] != 0
    expect = tuple(
        (
            int(np.flatnonzero(nz.any(axis=tuple(b for b in range(3) if b != a)))[0]),
            int(np.flatnonzero(nz.any(axis=tuple(b for b in range(3) if b != a)))[-1]) + 1,
        )
        for a in range(3)
    )
    assert got == expect
    assert nonzero_box(np.zeros((3, 3, 3), np.uint8), w) == ((0, 0), (0, 0), (0, 0))


@pytest.mark.parametrize("backend", ["warp", "numba"])
def test_one_call_render_does_no_extra_pass_and_projector_finds_extents_once(backend, monkeypatch):
    # issue 10 item 4: a count-cache hit must not cost a pass over the volume to find the non-air
    # voxels; a resident projector finds them once (second pass) and keeps them
    from synxray.kernels import project_numba, project_warp

    calls = []
    for mod in (project_numba, project_warp):
        real = mod.line_extents
        monkeypatch.setattr(mod, "line_extents", lambda *a, _r=real, **k: calls.append(1) or _r(*a, **k))
    vol = synxray.head_phantom((20, 24, 22))
    COUNT_CACHE.clear()
    first = synxray.render(vol, (27.0, -13.0), backend=backend, device="cpu")  # fills the count cache
    again = synxray.render(vol, (27.0, -13.0), backend=backend, device="cpu")  # cache hit, new projector
    assert COUNT_CACHE.hits == 1 and calls == []
    assert np.array_equal(first.numpy(), again.numpy())
    proj = synxray.Projector(vol, backend=backend, device="cpu")
    views = [proj.render((27.0, -13.0)).numpy() for _ in range(4)]
    assert len(calls) == 1  # found on the second pass, kept for the others
    for v in views:
        assert np.array_equal(v, first.numpy())


@pytest.mark.parametrize("seed", range(3))
def test_line_extents_of_both_backends_match_numpy(device, seed):
    # each backend finds the non-air voxels of every line with its own kernel; NumPy decides
    import warp as wp

    from synxray.kernels import project_numba, project_warp

    rng = np.random.default_rng(seed)
    vol = rng.integers(0, 256, (7, 9, 13), dtype=np.uint8)
    vol[rng.random(vol.shape) < 0.7] = 0
    vol[2] = 0  # whole empty slice
    nz = W[vol] != 0
    expect = np.zeros(vol.shape[:2] + (2,), np.int32)
    for i, j in np.ndindex(*vol.shape[:2]):
        k = np.flatnonzero(nz[i, j])
        if k.size:
            expect[i, j] = (k[0], k[-1] + 1)
    got_numba = project_numba.line_extents(vol, W, threads=3)
    got_warp = project_warp.line_extents(wp.array(vol.ravel(), dtype=wp.uint8, device=device), W, vol.shape)
    np.testing.assert_array_equal(got_numba, expect)
    np.testing.assert_array_equal(got_warp.numpy().reshape(expect.shape), expect)

"""Numerical stability: extreme angles and shapes, deep rays, empty bins (bounded in time)."""

import numpy as np
import pytest

import synxray
from synxray.kernels import project_dict
from synxray.parallel.lut import LUT
from synxray.parallel.rotation import rotation_matrix

LAM = 3.6
WMAX = LUT().weights().max()
ANGLES = [
    (0.0, 0.0),
    (90.0, 0.0),
    (-90.0, 0.0),
    (0.0, 90.0),
    (0.0, -90.0),
    (180.0, 0.0),
    (360.0, 0.0),
    (1e-7, 0.0),
    (0.0, 1e-7),
    (-720.5, 0.0),
    (1e6, 0.0),
    (1e6, -720.5),
    (90.0, 90.0),
]
SHAPES = [(1, 1, 1), (1, 6, 6), (6, 1, 1), (5, 7, 3), (2, 1, 9)]
MODES = [
    dict(),
    dict(splat="bilinear"),
    dict(supersample=2),
    dict(accumulate="fixed"),
    dict(accumulate="float64", splat="bilinear", supersample=2),
]


@pytest.mark.parametrize("mode", MODES, ids=lambda m: "-".join(f"{k}={v}" for k, v in m.items()) or "default")
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_extreme_angles_and_shapes(backend_device, shape, mode):
    backend, device = backend_device
    vol = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    diag = int(np.ceil(np.sqrt(sum(s * s for s in shape)))) + 3
    det = (diag, diag)  # every voxel lands on the detector at any angle
    proj = synxray.Projector(vol, backend=backend, device=device, detector_shape=det, cache_counts=False, **mode)
    views = proj.sweep(ANGLES).cpu().numpy()
    assert np.isfinite(views).all()
    assert views.min() >= 0.0 and views.max() <= LAM * WMAX * (1 + 1e-6)
    for a in ANGLES:
        S, D = proj.project(a)
        S, D = S.cpu().numpy(), D.cpu().numpy()
        # nothing is lost off the detector, nothing is counted twice
        assert D.sum() == pytest.approx(vol.size, rel=1e-6)
        # empty bins stay exactly zero
        img = proj.render(a).cpu().numpy()
        assert np.all(img[D == 0] == 0.0) and np.all(S[D == 0] == 0.0)
        if not mode:
            _, D_ref, _, info = project_dict.project(vol, rotation_matrix(*a), det, LUT(), LAM, info=True)
            # float64 and fixed-point bins differ only for voxels at a bin edge (reported by the reference)
            assert np.abs(D.astype(np.int64) - D_ref).sum() <= 2 * info["ties"], info


def test_huge_angles_reduce_modulo_360(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom((10, 12, 14))
    a = synxray.render(vol, (1e6, -720.5), backend=backend, device=device).cpu().numpy()
    b = synxray.render(vol, (1e6 % 360, -0.5), backend=backend, device=device).cpu().numpy()
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "mode, bound",
    [
        (dict(), 1e-5),
        (dict(accumulate="float64"), 1e-12),
        (dict(accumulate="fixed"), 2.0**-17 / 0.05),  # each w rounded to 2**-16; mean w here >= 0.05
    ],
)
@pytest.mark.parametrize("angles", [(0.0, 0.0), (0.0, 3.0)])
def test_2048_deep_maximal_volume(backend_device, mode, bound, angles):
    # random values along 2048-deep rays: a voxel in the wrong bin, a lost run or a float32 drift shows
    backend, device = backend_device
    rng = np.random.default_rng(2048)
    vol = rng.integers(40, 256, (2048, 3, 3), dtype=np.uint8)
    det = (5, 5)
    img = (
        synxray.render(vol, angles, backend=backend, device=device, detector_shape=det, cache_counts=False, **mode)
        .cpu()
        .numpy()
        .astype(np.float64)
    )
    I_ref, D_ref, _, info = project_dict.project(vol, rotation_matrix(*angles), det, LUT(), LAM, info=True)
    assert info["ties"] == 0 and (D_ref[1:4, 1:4] > 0).all()
    hit = D_ref > 0
    assert np.all(img[~hit] == 0.0)
    assert np.max(np.abs(img[hit] - I_ref[hit]) / I_ref[hit]) <= max(bound, 2 * np.finfo(np.float32).eps)


@pytest.mark.parametrize(
    "mode, rtol",
    [(dict(splat="bilinear"), 1e-5), (dict(supersample=4, accumulate="fixed"), 1e-4), (dict(supersample=2), 1e-5)],
)
def test_2048_deep_other_modes_at_zero_angles(backend_device, mode, rtol):
    # at (0, 0) with H = h, W = w every voxel (and sub-voxel) centre maps into its own column's bin:
    # the image is the float64 mean of w along each column, though the values vary along the ray
    backend, device = backend_device
    vol = np.random.default_rng(7).integers(40, 256, (2048, 3, 3), dtype=np.uint8)
    img = synxray.render(vol, (0.0, 0.0), backend=backend, device=device, cache_counts=False, **mode).cpu().numpy()
    expect = LAM * LUT().weights()[vol].mean(axis=0)
    np.testing.assert_allclose(img, expect, rtol=rtol)


def test_all_air_volume_gives_zero_image(backend_device):
    backend, device = backend_device
    img = synxray.render(np.zeros((7, 8, 9), np.uint8), (12.0, 34.0), backend=backend, device=device)
    assert float(img.abs().max()) == 0.0

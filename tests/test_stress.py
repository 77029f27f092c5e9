"""Numerical stability: extreme angles and shapes, deep rays, empty bins (bounded in time)."""

import numpy as np
import pytest

import synxray
from synxray.kernels import project_dict
from synxray.geometry import fixed_matrix, rotation_matrix
from synxray.lut import LUT

LAM = 3.6
WMAX = LUT().weights().max()
ANGLES = [(0.0, 0.0), (90.0, 0.0), (-90.0, 0.0), (0.0, 90.0), (0.0, -90.0), (180.0, 0.0), (360.0, 0.0),
          (1e-7, 0.0), (0.0, 1e-7), (-720.5, 0.0), (1e6, 0.0), (1e6, -720.5), (90.0, 90.0)]
SHAPES = [(1, 1, 1), (1, 6, 6), (6, 1, 1), (5, 7, 3), (2, 1, 9)]
MODES = [dict(), dict(splat="bilinear"), dict(supersample=2), dict(accumulate="fixed"),
         dict(accumulate="float64", splat="bilinear", supersample=2)]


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
            _, D_ref, _ = project_dict.project(vol, fixed_matrix(rotation_matrix(*a)), det, LUT(), LAM)
            np.testing.assert_array_equal(D, D_ref)


def test_huge_angles_reduce_modulo_360(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom((10, 12, 14))
    a = synxray.render(vol, (1e6, -720.5), backend=backend, device=device).cpu().numpy()
    b = synxray.render(vol, (1e6 % 360, -0.5), backend=backend, device=device).cpu().numpy()
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("mode, bound", [
    (dict(), 1e-5),
    (dict(accumulate="float64"), 1e-12),
    (dict(accumulate="fixed"), 2.0**-16 / WMAX),  # w quantised to 2**-16
    (dict(accumulate="fixed", supersample=4), 2.0**-16 / WMAX),
    (dict(splat="bilinear"), 1e-5),
])
@pytest.mark.parametrize("angles", [(0.0, 0.0), (0.0, 3.0)])
def test_2048_deep_maximal_volume(backend_device, mode, bound, angles):
    backend, device = backend_device
    vol = np.full((2048, 3, 3), 255, np.uint8)
    img = synxray.render(vol, angles, backend=backend, device=device, detector_shape=(5, 5),
                         cache_counts=False, **mode).cpu().numpy().astype(np.float64)
    expect = LAM * WMAX
    hit = img > 0
    assert hit[1:4, 1:4].all()
    # every non-empty bin is the mean of identical values: exactly lam * w(255) up to the stated bound
    assert np.max(np.abs(img[hit] - expect)) / expect <= max(bound, 2 * np.finfo(np.float32).eps)


def test_all_air_volume_gives_zero_image(backend_device):
    backend, device = backend_device
    img = synxray.render(np.zeros((7, 8, 9), np.uint8), (12.0, 34.0), backend=backend, device=device)
    assert float(img.abs().max()) == 0.0

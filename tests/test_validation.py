"""Bad input gets one clear error naming the problem."""

import numpy as np
import pytest
import torch

import synxray


@pytest.mark.parametrize(
    "vol, exc, match",
    [
        (np.zeros((4, 4), np.uint8), ValueError, "must be 3-D"),
        (np.zeros((2, 2, 2, 2), np.uint8), ValueError, "must be 3-D"),
        (np.zeros((0, 4, 4), np.uint8), ValueError, "empty"),
        (np.full((2, 2, 2), np.nan, np.float32), ValueError, "NaN/inf"),
        (np.full((2, 2, 2), np.inf), ValueError, "NaN/inf"),
        (np.full((2, 2, 2), 300.0), ValueError, "outside the gray range"),
        (np.full((2, 2, 2), -5, np.int16), ValueError, "outside the gray range"),
        (np.zeros((2, 2, 2), bool), TypeError, "not supported"),
        (np.zeros((2, 2, 2), np.complex64), TypeError, "not supported"),
        (np.array([[["a"]]]), TypeError, "not supported"),
    ],
)
def test_bad_volume(vol, exc, match):
    with pytest.raises(exc, match=match):
        synxray.render(vol, (0, 0), device="cpu")


def test_unknown_backend_lists_valid():
    with pytest.raises(ValueError, match="warp, numba"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), backend="cupy")


def test_unknown_device_lists_present():
    with pytest.raises(ValueError, match="devices present: cpu"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), device="tpu:3")


def test_numba_on_gpu_rejected():
    with pytest.raises(ValueError, match="runs on device 'cpu' only"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), backend="numba", device="cuda:0")


@pytest.mark.parametrize("det, exc", [((0, 5), ValueError), ((5, -1), ValueError), ((5,), TypeError), ((2.5, 3), TypeError), ("ab", TypeError)])
def test_bad_detector_shape(det, exc):
    with pytest.raises(exc, match="detector_shape"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), device="cpu", detector_shape=det)


@pytest.mark.parametrize("ang, exc", [((float("nan"), 0), ValueError), ((0, float("inf")), ValueError), ((1,), TypeError), (("a", 0), TypeError)])
def test_bad_angles(ang, exc):
    with pytest.raises(exc, match="angles"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), ang, device="cpu")


@pytest.mark.parametrize("lam", [-1.0, float("nan"), "3"])
def test_bad_lam(lam):
    with pytest.raises(ValueError, match="lam"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), lam=lam, device="cpu")


def test_float_and_torch_volumes_are_rounded_gray():
    vol = np.random.default_rng(0).integers(0, 255, (4, 5, 6)).astype(np.uint8)
    a = synxray.render(vol, (10, 20), device="cpu")
    b = synxray.render(vol.astype(np.float64) + 0.2, (10, 20), device="cpu")
    c = synxray.render(torch.from_numpy(vol.astype(np.int32)), (10, 20), device="cpu")
    np.testing.assert_array_equal(a.numpy(), b.numpy())
    np.testing.assert_array_equal(a.numpy(), c.numpy())


def test_empty_sweep_rejected():
    with pytest.raises(ValueError, match="at least one"):
        synxray.Projector(np.zeros((2, 2, 2), np.uint8), device="cpu").sweep([])

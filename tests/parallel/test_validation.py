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


@pytest.mark.parametrize(
    "det, exc",
    [((0, 5), ValueError), ((5, -1), ValueError), ((5,), TypeError), ((2.5, 3), TypeError), ("ab", TypeError)],
)
def test_bad_detector_shape(det, exc):
    with pytest.raises(exc, match="detector_shape"):
        synxray.render(np.zeros((2, 2, 2), np.uint8), device="cpu", detector_shape=det)


@pytest.mark.parametrize(
    "ang, exc",
    [((float("nan"), 0), ValueError), ((0, float("inf")), ValueError), ((1,), TypeError), (("a", 0), TypeError)],
)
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


def _maxrss_mib():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@pytest.mark.parametrize("backend", ["warp", "numba"])
def test_huge_detector_refused_before_allocating(backend):
    # 40000 x 40000 bins is legal for the kernels' indices but needs tens of GiB
    before = _maxrss_mib()
    with pytest.raises(
        ValueError, match=r"detector of 40000 rows x 40000 columns needs about \d+\.\d GiB, more than the limit"
    ):
        synxray.Projector(np.zeros((2, 2, 2), np.uint8), backend=backend, device="cpu", detector_shape=(40000, 40000))
    assert _maxrss_mib() - before < 200  # nothing of that size was touched


def test_huge_sweep_refused_before_allocating(monkeypatch):
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", str(64 * 2**20))
    proj = synxray.Projector(np.zeros((2, 2, 2), np.uint8), device="cpu", detector_shape=(512, 512))
    with pytest.raises(ValueError, match="over 100 views needs about"):
        proj.sweep([(0.0, 0.0)] * 100)
    assert proj.sweep([(0.0, 0.0)] * 2).shape == (2, 512, 512)


def test_cli_huge_detector_is_one_line_exit_2(capsys):
    from synxray.cli import main

    rc = main(["render", "phantom:16", "-o", "/nonexistent-dir/x.png", "--detector", "40000", "40000"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "needs about" in err[0] and "limit" in err[0]


def test_no_cuda_driver_warning_on_a_cpu_render():
    # Warp prints "no CUDA driver" from native code at init on CPU-only machines; a CPU render must not show it
    import subprocess
    import sys

    code = "import numpy as np, synxray; synxray.render(np.zeros((3, 3, 3), np.uint8), backend='warp', device='cpu')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "CUDA driver" not in out.stderr, out.stderr

"""Shared fixtures: every test that takes ``device`` runs on each Warp device present.

CUDA entries are skipped with a reason when no GPU is present; set
``SYNXRAY_TEST_DEVICES`` (comma separated) to restrict the list.
"""

import os

import pytest

import synxray

_DEVICES = os.environ.get("SYNXRAY_TEST_DEVICES", "cpu,cuda:0").split(",")


def _require(device):
    if device not in synxray.warp_devices():
        pytest.skip(f"Warp device {device!r} not present on this machine")
    return device


@pytest.fixture(params=_DEVICES)
def device(request):
    """A Warp device alias present on this machine."""
    return _require(request.param)


@pytest.fixture(params=[("warp", d) for d in _DEVICES] + [("numba", "cpu")], ids=lambda p: f"{p[0]}-{p[1]}")
def backend_device(request):
    """Every (backend, device) pair that can run here."""
    backend, device = request.param
    return backend, _require(device)


@pytest.fixture
def one_torch_thread():
    """One intra-op torch thread for the SR tests: on the shared 2-core machine two spinning
    OpenMP threads made tiny convolutions 15x slower (1.5 s against 0.1 s per tiny TTSR step)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)

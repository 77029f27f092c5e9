"""Shared fixtures: every test that takes ``device`` runs on each Warp device present.

CUDA entries are skipped with a reason when no GPU is present; set
``SYNXRAY_TEST_DEVICES`` (comma separated) to restrict the list.

Where the suite writes:

- Compiled kernels go to the project's one compile cache, the same folder the command line and
  the library use (:func:`synxray.kernels.cache_dir`: ``$SYNXRAY_KERNEL_CACHE`` or
  ``~/.cache/synxray/kernels``), so a kernel compiled by a test run is not compiled again by
  ``synxray carm`` and the other way round.  ``import synxray`` sets it up, before Warp or Numba
  is imported.
- The example CT and radiographs (113 MB) are read from the one documented cache,
  ``$SYNXRAY_CACHE`` or ``~/.cache/synxray`` (``synxray fetch-example`` writes there), fetched at
  most once, not once per run.
- Everything else goes to pytest's temporary folder, which ``pyproject.toml`` removes after a run
  that passed and keeps for the last run only (``tmp_path_retention_*``).  Hypothesis keeps its
  example database in ``<system temp>/synxray-tests-<uid>/hypothesis`` instead of ``./.hypothesis``.
"""

import os
import tempfile
from pathlib import Path

import pytest

_TMP_CACHES = Path(tempfile.gettempdir()) / f"synxray-tests-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
try:
    from hypothesis.configuration import set_hypothesis_home_dir

    set_hypothesis_home_dir(_TMP_CACHES / "hypothesis")
except ImportError:  # hypothesis is in the test extra; without it its tests are not collected
    pass

import synxray  # noqa: E402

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

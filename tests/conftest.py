"""Shared fixtures: every test that takes ``device`` runs on each Warp device present.

CUDA entries are skipped with a reason when no GPU is present; set
``SYNXRAY_TEST_DEVICES`` (comma separated) to restrict the list.

Where the suite writes (issue 26): only under temporary folders.

- ``$SYNXRAY_CACHE`` (the example CT and radiographs, 113 MB) points into pytest's temporary
  folder for the session (:func:`example_cache`), fetched at most once per run, never into
  ``~/.cache/synxray``.
- Warp's kernel cache (``WARP_CACHE_PATH``) and Numba's (``NUMBA_CACHE_DIR``) go to
  ``<system temp>/synxray-tests-<uid>/``, set here before either library is imported.  They hold
  compiled kernels only, keyed by the kernels' source, so they are kept between runs: compiling
  every Warp kernel again costs minutes on two cores.  A variable the user has set is kept.
- Hypothesis keeps its example database in the same temporary folder instead of ``./.hypothesis``.
"""

import os
import tempfile
from pathlib import Path

import pytest

_TMP_CACHES = Path(tempfile.gettempdir()) / f"synxray-tests-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
os.environ.setdefault("WARP_CACHE_PATH", str(_TMP_CACHES / "warp"))
os.environ.setdefault("NUMBA_CACHE_DIR", str(_TMP_CACHES / "numba"))
try:
    from hypothesis.configuration import set_hypothesis_home_dir

    set_hypothesis_home_dir(_TMP_CACHES / "hypothesis")
except ImportError:  # hypothesis is in the test extra; without it its tests are not collected
    pass

import synxray  # noqa: E402  (after the cache variables: Warp and Numba read them on import)


@pytest.fixture(scope="session", autouse=True)
def example_cache(tmp_path_factory):
    """``$SYNXRAY_CACHE`` in pytest's temporary folder for the whole run (subprocesses inherit it)."""
    old = os.environ.get("SYNXRAY_CACHE")
    path = tmp_path_factory.mktemp("synxray-cache")
    os.environ["SYNXRAY_CACHE"] = str(path)
    yield path
    if old is None:
        os.environ.pop("SYNXRAY_CACHE", None)
    else:
        os.environ["SYNXRAY_CACHE"] = old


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

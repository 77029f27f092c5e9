"""Compute kernels of synxray.

``project_warp``  NVIDIA Warp kernels (CPU and CUDA, device is a parameter).
``project_numba`` the Numba implementation with the same signature: the
                  independent cross-check of the Warp kernels.
``project_dict``  the thesis's Algorithm 1 and 2, literally, for small volumes.

Warp and Numba bin in the exact integer fixed point of :mod:`synxray.parallel.rotation`
(SPEC 2), each by its own formulation; the dictionary reference bins in plain
float64 and reports the voxels at a bin edge.  ``threads`` runs CPU kernels over
fixed partitions on several threads.

Compiled kernels are cached in one folder for the whole project, :func:`cache_dir`:
``$SYNXRAY_KERNEL_CACHE``, else ``~/.cache/synxray/kernels``, with Warp's cache in
``warp/`` and Numba's in ``numba/``.  Importing this package sets ``WARP_CACHE_PATH``
and ``NUMBA_CACHE_DIR`` there (a value the user has set is kept), which must happen
before Warp initialises and before Numba is imported: ``synxray/__init__.py`` imports
this package first for that reason.  So the command line, the library and the test
suite share one compile, and nothing is written into the source tree (Numba's
default would be ``__pycache__`` beside each kernel file).
"""

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir() -> Path:
    """The compiled-kernel cache root: ``$SYNXRAY_KERNEL_CACHE`` or ``~/.cache/synxray/kernels``."""
    env = os.environ.get("SYNXRAY_KERNEL_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "synxray" / "kernels"


def _set_cache_environment() -> None:
    root = cache_dir()
    os.environ.setdefault("WARP_CACHE_PATH", str(root / "warp"))
    os.environ.setdefault("NUMBA_CACHE_DIR", str(root / "numba"))


_set_cache_environment()

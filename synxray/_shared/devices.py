"""Backend and device selection, validated by string (one place for both)."""

from __future__ import annotations

import functools
import os
import sys
import tempfile
import threading

__all__ = ["BACKENDS", "warp_devices", "resolve", "is_cpu"]

BACKENDS = ("auto", "warp", "numba")
#: Backend that ``"auto"`` picks on the CPU: the faster one in bench/RESULTS.md.
CPU_BACKEND = "numba"


_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"
_held_notes: list[str] = []


_init_lock = threading.Lock()


def _wp():
    with _init_lock:  # the first call may come from several threads at once
        return _wp_init()


@functools.lru_cache(maxsize=1)
def _wp_init():
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    # Warp's native init prints "no CUDA driver" to stderr on every CPU-only machine; hold that
    # line back (it is shown when a CUDA device is asked for) and pass anything else through
    text = _capture_stderr(wp.init)
    for line in text.splitlines(keepends=True):
        if _NO_DRIVER in line:
            _held_notes.append(line.strip())
        else:
            sys.stderr.write(line)
    return wp


def _capture_stderr(fn) -> str:
    """Run ``fn()`` with file descriptor 2 sent to a temporary file; return what was written."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        fn()
        return ""
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            fn()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        return tmp.read().decode("utf-8", "replace")


def warp_devices() -> list[str]:
    """Aliases of the Warp devices present (``"cpu"``, ``"cuda:0"``, ...)."""
    return [d.alias for d in _wp().get_devices()]


def is_cpu(device) -> bool:
    """Whether the Warp ``device`` is the CPU.

    The projectors decide between their host path (partitions on threads,
    NumPy views of Warp arrays) and their device-resident path (one launch,
    results kept on the device) by this one call, so that
    ``tests/_shared/test_device_resident.py`` can run the device-resident path on the
    CPU device with a spy on every host transfer.
    """
    return _wp().get_device(device).is_cpu


def resolve(backend: str, device) -> tuple[str, str]:
    """Validate a ``(backend, device)`` pair and fill in the default device.

    ``backend="auto"`` becomes ``"warp"`` on a CUDA device (asked for, or
    present when ``device`` is None) and :data:`CPU_BACKEND` on the CPU.
    ``device=None`` picks Warp's preferred device (the first GPU if any, else
    the CPU) for ``backend="warp"`` and ``"cpu"`` for ``backend="numba"``.
    ``"cuda"`` means ``"cuda:0"``.
    """
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if device is not None and not isinstance(device, str):
        device = str(device)  # accepts torch.device and warp.Device
    if backend == "auto":
        if device is None:
            backend = "warp" if any(d.startswith("cuda") for d in warp_devices()) else CPU_BACKEND
        else:
            backend = CPU_BACKEND if device == "cpu" else "warp"
    if backend == "numba":
        if device not in (None, "cpu"):
            raise ValueError(
                f"backend 'numba' runs on device 'cpu' only, not {device!r}; use backend='warp' for {device!r}"
            )
        return backend, "cpu"
    valid = warp_devices()
    if device is None:
        return backend, str(_wp().get_preferred_device().alias)
    if device == "cuda":
        device = "cuda:0"
    if device not in valid:
        why = f" ({_held_notes[0]})" if device.startswith("cuda") and _held_notes else ""
        raise ValueError(f"unknown or absent device {device!r}{why}; devices present: {', '.join(valid)}")
    return backend, device

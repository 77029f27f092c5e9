"""Atomic file writes: the one helper every synxray writer goes through.

A write goes to a temporary file in the destination folder, is flushed and
``fsync``-ed, then renamed over the final name with :func:`os.replace`, and
the folder is ``fsync``-ed where the platform allows it.  A reader therefore
finds the old file or the complete new one, never a torn one, whether the
writer is killed (SIGKILL, Ctrl-C) or the machine loses power after the call
returned.

The final file gets the mode a plain ``open(path, "w")`` would give,
``0o666 & ~umask`` (``mkstemp`` creates 0600; keeping that would hide outputs
from the group and other users).  An existing file's mode is kept.

Writers of many small files (a dataset task, a sweep block) pass
``durable=False`` and call :func:`sync_files` once for the batch: the rename
is just as atomic, and one file-system flush (``syncfs`` on Linux) replaces
an ``fsync`` per file, which costs about 10 ms each on this machine's disk.

On any exception, ``KeyboardInterrupt`` included, the temporary file is
removed.  Only a SIGKILL can leave one behind; its name starts with ``.`` and
ends with :data:`TMP_SUFFIX`, so :func:`sweep_temporaries` can clear it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = [
    "TMP_SUFFIX",
    "write_atomic",
    "write_bytes",
    "write_text",
    "write_json",
    "write_npy",
    "write_image",
    "open_atomic",
    "sweep_temporaries",
    "umask_mode",
    "deferred_interrupt",
    "sync_files",
]

#: Suffix of temporary files (never a final name).
TMP_SUFFIX = ".part"


def umask_mode() -> int:
    """``0o666 & ~umask``: the mode a newly created regular file gets."""
    # os.umask can only be read by setting it; restore at once (one thread
    # changing it briefly is harmless: the value is put back unchanged)
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync_dir(folder: Path) -> None:
    # makes the rename itself durable; not supported on Windows or some
    # network file systems, where the rename is still atomic
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def open_atomic(path, mode: str = "wb", *, durable: bool = True):
    """Context manager yielding a file object whose content replaces ``path`` on success.

    Parameters
    ----------
    path : str or os.PathLike
        Final file name; missing parent folders are created.
    mode : {"wb", "w"}
        Binary or text (UTF-8, ``\\n`` line ends).
    durable : bool
        ``fsync`` the file before the rename and the folder after it.  False
        skips both (still atomic against a killed process); the caller then
        calls :func:`sync_files` for the batch.

    Notes
    -----
    If the body raises (any ``BaseException``), ``path`` is untouched and the
    temporary file is removed.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"open_atomic mode must be 'wb' or 'w', got {mode!r}")
    path = Path(os.fspath(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        final_mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        final_mode = umask_mode()
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=TMP_SUFFIX, dir=path.parent)
    done = False
    try:
        kw = {} if mode == "wb" else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            if durable:
                os.fsync(fh.fileno())
        os.chmod(tmp, final_mode)
        os.replace(tmp, path)
        done = True
    finally:
        if not done:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    if durable:
        _fsync_dir(path.parent)


def write_atomic(path, writer: Callable[[BinaryIO], None], *, durable: bool = True) -> Path:
    """Write ``path`` atomically through ``writer(fh)``, which writes bytes to the binary file ``fh``.

    Returns the final path.  ``durable`` as in :func:`open_atomic`.
    """
    path = Path(os.fspath(path))
    with open_atomic(path, "wb", durable=durable) as fh:
        writer(fh)
    return path


def _syncfs():
    # libc syncfs(2): flush one file system (Linux); None where absent
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return libc.syncfs
    except (OSError, AttributeError):
        return None


def sync_files(paths) -> None:
    """Make files written with ``durable=False`` (and their renames) durable.

    One ``syncfs`` per file system on Linux, else an ``fsync`` of every file
    and of every folder holding one.
    """
    paths = [Path(os.fspath(p)) for p in paths]
    if not paths:
        return
    fn = _syncfs() if sys.platform.startswith("linux") else None
    if fn is not None:
        seen = set()
        for p in paths:
            dev = p.parent.stat().st_dev
            if dev in seen:
                continue
            seen.add(dev)
            fd = os.open(p.parent, os.O_RDONLY)
            try:
                if fn(fd) != 0:
                    fn = None  # fall back below
                    break
            finally:
                os.close(fd)
        if fn is not None:
            return
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    for d in {p.parent for p in paths}:
        _fsync_dir(d)


def write_bytes(path, data: bytes, *, durable: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return write_atomic(path, lambda fh: fh.write(data), durable=durable)


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path, obj, *, indent: int | None = 1, sort_keys: bool = True) -> Path:
    """Write ``obj`` as JSON (NaN/inf refused, trailing newline) atomically."""
    return write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n")


def write_npy(path, array, *, durable: bool = True) -> Path:
    """Write ``array`` as a ``.npy`` file atomically (no pickled objects)."""
    arr = np.asanyarray(array)
    return write_atomic(path, lambda fh: np.save(fh, arr, allow_pickle=False), durable=durable)


def write_image(path, image, format: str, *, durable: bool = True) -> Path:
    """Write a 2-D array with Pillow (``format`` "PNG" or "TIFF") atomically.

    ``image`` is passed to ``PIL.Image.fromarray`` unchanged (uint8 for an
    8-bit PNG, float32 for a float TIFF).
    """
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(image))
    buf = io.BytesIO()
    img.save(buf, format=format)  # encode first: an encoder error never touches the folder
    return write_bytes(path, buf.getvalue(), durable=durable)


def sweep_temporaries(folder, recursive: bool = True) -> int:
    """Remove temporary files left by killed writers under ``folder``; returns how many.

    Only names this module creates (``.NAME.XXXX.part``) are removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    n = 0
    for p in (folder.rglob if recursive else folder.glob)("." + "*" + TMP_SUFFIX):
        if p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                n += 1
    return n


@contextlib.contextmanager
def deferred_interrupt():
    """Hold Ctrl-C (SIGINT) back while a group of writes that belong together runs.

    Used where several files must agree (a view and the index naming it): a
    SIGINT during the block is remembered and raised as ``KeyboardInterrupt``
    when the block ends, so it never falls between them.  Only effective in
    the main thread (where Python runs signal handlers); elsewhere a no-op.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hits = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: hits.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
    if hits:
        raise KeyboardInterrupt

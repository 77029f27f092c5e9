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
an ``fsync`` per file.

Only a regular file (or nothing) is ever replaced: :func:`check_target` refuses a
final name that is a folder, a device, a FIFO or a socket, a symbolic link that
leads out of its folder (or to anything but a regular file), and names inside the
system's ``/dev`` (other than ``/dev/shm``), ``/proc`` and ``/sys``.  Commands call it
on their outputs before any work; :func:`open_atomic` calls it again before it
creates the temporary file.

On any exception, ``KeyboardInterrupt`` included, the temporary file is
removed.  Only a SIGKILL can leave one behind; its name starts with ``.`` and
ends with :data:`TMP_SUFFIX`, so :func:`sweep_temporaries` can clear it.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import signal
import stat
import sys
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = [
    "TMP_SUFFIX",
    "UnsafeTarget",
    "check_target",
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


class UnsafeTarget(OSError, ValueError):
    """An output name that an atomic write must not replace; ``str`` is the one-line reason.

    Both an ``OSError`` (callers that report failed writes catch it) and a ``ValueError``
    (a bad argument, the command line's one-line error).
    """


#: System folders no output may be written into (``/dev/shm`` is ordinary shared memory).
SYSTEM_FOLDERS = ("/dev", "/proc", "/sys")
_SYSTEM_EXCEPT = ("/dev/shm",)


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _in_system_folder(folder: Path) -> str | None:
    real = os.path.realpath(folder)
    for top in SYSTEM_FOLDERS:
        if (real == top or real.startswith(top + "/")) and not any(
            real == ex or real.startswith(ex + "/") for ex in _SYSTEM_EXCEPT
        ):
            return top
    return None


def check_target(path, what: str = "output") -> Path:
    """Refuse a final name that an atomic write must not replace; returns it as a ``Path``.

    Accepted: a name that does not exist yet, an existing regular file, or a symbolic
    link to a regular file in the same folder (the link is replaced, not its target).
    Nothing is created or changed.

    Parameters
    ----------
    path : str or os.PathLike
        The final file name.
    what : str
        How messages name it (``"-o"``, ``"--write-geometry"``).

    Raises
    ------
    UnsafeTarget
        For a folder, device, FIFO or socket at ``path``, a link leading out of its
        folder or to anything but a regular file, or a name inside :data:`SYSTEM_FOLDERS`.
    """
    path = Path(os.fspath(path))
    if not path.name or path.name in (".", ".."):
        raise UnsafeTarget(f"{what} {path} names a folder, not a file; give a file name")
    parent = path.parent
    top = _in_system_folder(parent)
    if top is not None:
        raise UnsafeTarget(f"{what} {path} is inside the system folder {top}; write outputs elsewhere")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise UnsafeTarget(f"{what} {path} cannot be checked ({exc.strerror or exc}); choose another path") from None
    if stat.S_ISLNK(st.st_mode):
        target = Path(os.path.realpath(path))
        if target.parent != Path(os.path.realpath(parent)):
            raise UnsafeTarget(
                f"{what} {path} is a symbolic link out of its folder (to {target}); refused: pass the real path "
                "or remove the link"
            )
        try:
            tst = os.stat(path)
        except OSError:
            return path  # a dangling link in its own folder: the write replaces the link
        if not stat.S_ISREG(tst.st_mode):
            raise UnsafeTarget(f"{what} {path} is a link to {_kind(tst.st_mode)}; only regular files are replaced")
        return path
    if not stat.S_ISREG(st.st_mode):
        fix = "; name a file inside it" if stat.S_ISDIR(st.st_mode) else "; only regular files are replaced"
        raise UnsafeTarget(f"{what} {path} is {_kind(st.st_mode)}{fix}")
    return path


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


#: errno values of a full or read-only file system, which the OS reports without the file's name on a write
_FULL = (errno.ENOSPC, errno.EROFS, errno.EDQUOT)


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

    Raises
    ------
    UnsafeTarget
        Before anything is created, where :func:`check_target` refuses ``path``.

    Notes
    -----
    If the body raises (any ``BaseException``), ``path`` is untouched and the
    temporary file is removed.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"open_atomic mode must be 'wb' or 'w', got {mode!r}")
    path = check_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        final_mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        final_mode = umask_mode()
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=TMP_SUFFIX, dir=path.parent)
    done = False
    try:
        kw = {} if mode == "wb" else {"encoding": "utf-8", "newline": "\n"}
        try:
            with os.fdopen(fd, mode, **kw) as fh:
                yield fh
                fh.flush()
                if durable:
                    os.fsync(fh.fileno())
            os.chmod(tmp, final_mode)
            os.replace(tmp, path)
        except OSError as exc:
            if exc.errno in _FULL and not exc.filename:  # write() and fsync() name no file: say which one
                raise OSError(
                    exc.errno, f"{exc.strerror} while writing {path}; free some space or write elsewhere", str(path)
                ) from None
            raise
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

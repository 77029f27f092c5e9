"""One build per dataset folder: a lock file naming its owner, and orphan checks for workers.

``DIR/.work/lock`` holds the owner's host, PID and process start time (JSON).
It is created with ``O_CREAT | O_EXCL``, so two builds starting together
cannot both get it.  A lock whose owner no longer runs (same host, PID gone
or reused by a process that started later) is stale: the next build takes it
over and says so.  A lock from another host is never taken over, since its
owner cannot be checked from here.

Workers are told their driver's PID and check it before every write and from
a watcher thread, so a worker whose driver was killed (SIGKILL leaves no
chance to clean up) exits within :data:`WATCH_SECONDS` instead of rendering
on into a folder another build may own.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
from pathlib import Path

__all__ = ["BuildLock", "FolderBusy", "process_alive", "start_orphan_watch", "orphaned", "WATCH_SECONDS"]

#: How often a worker checks that its driver still runs (seconds).
WATCH_SECONDS = 0.5


class FolderBusy(ValueError):
    """Another running build holds the folder."""


def _start_time(pid: int):
    # field 22 of /proc/PID/stat: start time in clock ticks since boot (Linux); None elsewhere
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    try:
        return int(text.rsplit(")", 1)[1].split()[19])
    except (IndexError, ValueError):
        return None


def process_alive(pid: int, start_time=None) -> bool:
    """Whether process ``pid`` runs (not a zombie), and is the one that started at ``start_time`` if given."""
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by someone else
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        if state in ("Z", "X"):
            return False
    except (OSError, IndexError):
        pass
    if start_time is not None:
        now = _start_time(pid)
        if now is not None and now != start_time:
            return False  # the PID was reused
    return True


class BuildLock:
    """The lock of one dataset folder; use as a context manager or call :meth:`acquire`/:meth:`release`.

    Parameters
    ----------
    path : path
        Lock file (``DIR/.work/lock``).
    log : callable, optional
        Receives the one-line note when a stale lock is taken over.
    """

    def __init__(self, path, log=None):
        self.path = Path(path)
        self.log = log
        self.held = False

    def _mine(self) -> dict:
        return {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "start_time": _start_time(os.getpid()),
            "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }

    def _read(self):
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None

    def acquire(self) -> BuildLock:
        """Take the lock.

        Raises
        ------
        FolderBusy
            If a running build (or one on another host) holds it.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        body = (json.dumps(self._mine()) + "\n").encode()
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                owner = self._read()
                if owner is None:  # being written by a build that just started, or torn: look again
                    time.sleep(0.2)
                    owner = self._read()
                if owner is not None and owner.get("host") != socket.gethostname():
                    raise FolderBusy(
                        f"{self.path.parent.parent} is locked by a build on host {owner.get('host')} "
                        f"(PID {owner.get('pid')}); wait for it, or delete {self.path} if it is gone"
                    ) from None
                if owner is not None and process_alive(owner.get("pid", -1), owner.get("start_time")):
                    if owner.get("pid") == os.getpid():
                        raise FolderBusy(f"{self.path.parent.parent} is already being built by this process") from None
                    raise FolderBusy(
                        f"{self.path.parent.parent} is being built by another process (PID "
                        f"{owner.get('pid')}, since {owner.get('since')}); wait for it to finish or "
                        "stop it, then rerun"
                    ) from None
                who = f"PID {owner.get('pid')}" if owner else "an unreadable owner"
                if self.log:
                    self.log(f"taking over a stale build lock of {who}, which no longer runs")
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
                continue
            try:
                try:
                    os.write(fd, body)
                    os.fsync(fd)
                finally:
                    os.close(fd)
            except BaseException as exc:
                # a full disk (ENOSPC) or a read-only remount: leave no empty lock for the next build to doubt
                with contextlib.suppress(OSError):
                    self.path.unlink()
                if isinstance(exc, OSError):
                    raise OSError(
                        f"cannot write the build lock {self.path}: {exc.strerror or exc}; free space or "
                        "choose another output folder"
                    ) from None
                raise
            self.held = True
            return self
        raise FolderBusy(f"could not take the build lock {self.path}; another build keeps taking it")

    def release(self) -> None:
        """Remove the lock if this process holds it."""
        if self.held:
            owner = self._read()
            if owner is None or owner.get("pid") == os.getpid():
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


_PARENT: dict = {}


def orphaned() -> bool:
    """True in a worker whose driver process has died (always False in the driver)."""
    pid = _PARENT.get("pid")
    return pid is not None and (os.getppid() != pid or not process_alive(pid))


def start_orphan_watch(parent_pid: int) -> None:
    """In a worker: remember the driver's PID and exit the process soon after the driver dies."""
    _PARENT["pid"] = int(parent_pid)

    def watch():
        while True:
            time.sleep(WATCH_SECONDS)
            if orphaned():
                os._exit(3)  # no cleanup: the driver's successor sweeps temporary files

    threading.Thread(target=watch, name="synxray-orphan-watch", daemon=True).start()

"""One build per folder (issue 15 item 2); the SIGKILL-and-resume test is in test_dataset_build.py."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from synxray.cli import main
from synxray.datasets.lock import BuildLock, FolderBusy, _start_time, process_alive

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc to list children")

ARGS = [
    "--ct",
    "phantom:48",
    "phantom:40",
    "--patient",
    "a",
    "b",
    "--image-size",
    "64",
    "--crop-size",
    "16",
    "--limit",
    "3",
    "--test-groups",
    "1",
    "--seed",
    "5",
    "--quiet",
]


def _tree(root):
    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _children(pid):
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _write_lock(root, pid, start_time):
    work = Path(root) / ".work"
    work.mkdir(parents=True)
    (work / "lock").write_text(
        json.dumps(
            {"host": socket.gethostname(), "pid": pid, "start_time": start_time, "since": "2026-01-01T00:00:00Z"}
        )
    )


def test_a_running_build_holds_the_folder(tmp_path, capsys):
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        out = tmp_path / "busy"
        _write_lock(out, other.pid, _start_time(other.pid))
        before = _tree(out)
        assert main(["dataset", "refsr", *ARGS, "--workers", "1", "-o", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"being built by another process (PID {other.pid}" in err[0]
        assert _tree(out) == before  # nothing written into the folder the other build holds
    finally:
        other.kill()
        other.wait()


def test_stale_lock_is_taken_over_with_a_message(tmp_path, capsys):
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    out = tmp_path / "stale"
    _write_lock(out, gone.pid, None)
    assert main(["dataset", "refsr", *ARGS, "--workers", "1", "-o", str(out)]) == 0
    assert f"taking over a stale build lock of PID {gone.pid}" in capsys.readouterr().err
    assert main(["dataset", "verify", str(out)]) == 0
    assert not (out / ".work").exists()


def test_reused_pid_is_stale_and_lock_is_exclusive(tmp_path):
    me = os.getpid()
    assert process_alive(me) and process_alive(me, _start_time(me))
    assert not process_alive(me, (_start_time(me) or 0) + 12345)  # same PID, another start: a reused PID
    lock = BuildLock(tmp_path / ".work" / "lock").acquire()
    with pytest.raises(FolderBusy, match="already being built by this process"):
        BuildLock(tmp_path / ".work" / "lock").acquire()
    lock.release()
    assert not (tmp_path / ".work" / "lock").exists()

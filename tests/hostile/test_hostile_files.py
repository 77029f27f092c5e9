"""Hostile files: outputs that name what is not a regular file, damaged resume state, stale locks.

Command-line refusals run ``synxray`` in a child process (:mod:`tests.hostile.hostile_child`): exit code 2,
one line, no traceback, nothing written, peak RSS under 1 GB within 10 s.  The resume cases run
in-process (they render) and compare the recovered dataset with a clean build byte for byte.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import uuid
from pathlib import Path

import numpy as np
import pytest

from synxray._shared import atomic
from synxray.cli import main
from tests.hostile.hostile_child import assert_refused, run_cli, tree


def _char_device(path: Path) -> bool:
    """A character device node like /dev/full at ``path``; False where this user may not make one."""
    try:
        os.mknod(path, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    except (PermissionError, OSError):
        return False
    return True


# ---------------------------------------------------------------------------------------------------------------
# atomic writes replace only regular files
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["folder", "fifo", "link-out", "link-to-fifo", "device"])
def test_render_output_that_is_not_a_regular_file_is_refused_before_work(tmp_path, kind):
    out = tmp_path / "out.png"
    outside = tmp_path.parent / f"outside-{uuid.uuid4().hex}.png"
    needle = {
        "folder": "is an existing folder",
        "fifo": "is a FIFO (named pipe); only regular files are replaced",
        "link-out": "is a symbolic link out of its folder",
        "link-to-fifo": "is a link to a FIFO (named pipe)",
        "device": "is a character device; only regular files are replaced",
    }[kind]
    if kind == "folder":
        out.mkdir()
    elif kind == "fifo":
        os.mkfifo(out)
    elif kind == "link-out":
        outside.write_bytes(b"someone else's file")
        out.symlink_to(outside)
    elif kind == "link-to-fifo":
        os.mkfifo(tmp_path / "pipe")
        out.symlink_to("pipe")
    elif not _char_device(out):
        pytest.skip("this user cannot create a device node (mknod needs CAP_MKNOD)")
    before = os.lstat(out)
    try:
        child = run_cli(["render", "phantom:8", "-o", out.name], cwd=tmp_path)
        assert_refused(child, "output out.png", needle)
        after = os.lstat(out)
        assert (after.st_mode, after.st_ino, after.st_rdev) == (before.st_mode, before.st_ino, before.st_rdev)
        if kind == "link-out":
            assert outside.read_bytes() == b"someone else's file"
        assert not list(tmp_path.glob(".*.part"))
    finally:
        outside.unlink(missing_ok=True)


def test_carm_write_geometry_on_a_device_node_is_refused_and_the_node_stays(tmp_path):
    dev = tmp_path / "FULL"
    if not _char_device(dev):
        pytest.skip("this user cannot create a device node (mknod needs CAP_MKNOD)")
    before = tree(tmp_path)
    child = run_cli(["carm", "phantom:16", "-o", "c.png", "--write-geometry", dev.name], cwd=tmp_path)
    assert_refused(child, "--write-geometry FULL is a character device")
    assert stat.S_ISCHR(os.lstat(dev).st_mode) and os.lstat(dev).st_rdev == os.makedev(1, 7)
    assert tree(tmp_path) == before and not (tmp_path / "c.png").exists()


def test_an_output_in_the_system_device_folder_is_refused(tmp_path):
    name = Path("/dev") / f"synxray-test-{uuid.uuid4().hex}.png"
    try:
        child = run_cli(["render", "phantom:8", "-o", str(name)], cwd=tmp_path)
        assert_refused(child, f"output {name} is inside the system folder /dev")
        assert not name.exists()
    finally:
        name.unlink(missing_ok=True)


def test_sr_infer_to_an_existing_folder_is_refused_before_inference(tmp_path):
    (tmp_path / "out.png").mkdir()
    # no checkpoint at all: the output is checked first, so the refusal cannot come from loading it
    child = run_cli(["sr", "infer", "--checkpoint", "missing.pt", "--lr", "x.png", "-o", "out.png"], cwd=tmp_path)
    assert_refused(child, "-o out.png is a folder; name a file inside it")
    assert list((tmp_path / "out.png").iterdir()) == []


def test_open_atomic_refuses_before_creating_anything_and_follows_a_same_folder_link(tmp_path):
    os.mkfifo(tmp_path / "pipe")
    with pytest.raises(atomic.UnsafeTarget, match="is a FIFO"):
        atomic.write_text(tmp_path / "pipe", "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]  # no temporary file either
    err = atomic.UnsafeTarget("x")
    assert isinstance(err, OSError) and isinstance(err, ValueError)  # both kinds of caller catch it
    # a link to a regular file in the same folder: the link is replaced by the new file, the target kept
    (tmp_path / "target.txt").write_text("old")
    (tmp_path / "link.txt").symlink_to("target.txt")
    atomic.write_text(tmp_path / "link.txt", "new")
    assert not (tmp_path / "link.txt").is_symlink() and (tmp_path / "link.txt").read_text() == "new"
    assert (tmp_path / "target.txt").read_text() == "old"
    assert atomic.check_target(tmp_path / "fresh.txt") == tmp_path / "fresh.txt"  # a new name is fine
    assert atomic.check_target("/dev/shm/synxray-ok.npy").name == "synxray-ok.npy"  # shared memory is not /dev


# ---------------------------------------------------------------------------------------------------------------
# dataset resume: damaged parts, damaged finished datasets, stale locks
# ---------------------------------------------------------------------------------------------------------------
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
    "6",
    "--block",
    "1",
    "--test-groups",
    "1",
    "--seed",
    "5",
    "--quiet",
    "--workers",
    "1",
]


def _interrupted_build(out: Path, monkeypatch, after: int = 3) -> None:
    """A build stopped (as by Ctrl-C) after ``after`` tasks: their parts stay, the rest is to do."""
    import synxray.datasets as ds
    from synxray.datasets.generate import build

    done = []

    def stop(seconds, views):
        done.append(views)
        if len(done) == after:
            raise KeyboardInterrupt

    monkeypatch.setattr(ds, "build", lambda *a, **k: build(*a, **{**k, "on_task": stop}))
    assert main(["dataset", "refsr", *ARGS, "-o", str(out)]) == 130
    monkeypatch.undo()
    assert len(list((out / ".work" / "parts").glob("*.jsonl"))) == after


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "ds"
    assert main(["dataset", "refsr", *ARGS, "-o", str(out)]) == 0
    return out


@pytest.mark.parametrize("damage", ["json", "truncated", "image"])
def test_a_damaged_part_is_named_set_aside_and_its_task_redone(tmp_path, monkeypatch, capsys, clean, damage):
    out = tmp_path / "ds"
    _interrupted_build(out, monkeypatch)
    part = out / ".work" / "parts" / "t00000.jsonl"
    if damage == "json":
        part.write_text('{"files": {"hr": nope}}\n')
        why = "line 1 is not valid JSON: Expecting value"
    elif damage == "truncated":
        part.write_bytes(part.read_bytes()[:-40])
        why = "line "  # the cut last line no longer parses
    else:
        rel = json.loads(part.read_text().splitlines()[0])["files"]["input"]
        png = out / rel
        png.write_bytes(png.read_bytes()[:-1] + b"\x00")
        why = f"{rel} does not match its recorded sha256"
    capsys.readouterr()
    assert main(["dataset", "refsr", *ARGS, "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert ".work/parts/t00000.jsonl is damaged (" in err and why in err and "its task runs again" in err
    assert "moved to .work/damaged/t00000.jsonl.0" in err
    assert main(["dataset", "verify", str(out)]) == 0
    assert tree(out) == tree(clean)  # recovered byte for byte: the redone task wrote what a clean build writes


def test_rerunning_a_damaged_finished_dataset_says_so_instead_of_nothing_to_do(tmp_path, clean):
    out = tmp_path / "ds"
    shutil.copytree(clean, out)
    rel = sorted(p.relative_to(out).as_posix() for p in out.rglob("*.png"))[0]
    data = bytearray((out / rel).read_bytes())
    data[-20] ^= 0xFF
    (out / rel).write_bytes(bytes(data))
    before = tree(out)
    child = run_cli(["dataset", "refsr", *ARGS, "-o", "ds"], cwd=tmp_path)
    assert_refused(child, "is a finished dataset, but 1 of its files do not match", rel, "synxray dataset verify ds")
    assert "already complete" not in child.out
    assert tree(out) == before


def test_a_full_disk_while_taking_the_lock_leaves_no_lock(tmp_path, monkeypatch):
    from synxray.datasets import lock as lock_mod

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(lock_mod.os, "fsync", full)
    path = tmp_path / ".work" / "lock"
    with pytest.raises(OSError, match=r"cannot write the build lock .*\.work/lock: No space left on device"):
        lock_mod.BuildLock(path).acquire()
    monkeypatch.undo()
    assert not path.exists()  # nothing for the next build to doubt
    held = lock_mod.BuildLock(path).acquire()
    assert json.loads(path.read_text())["pid"] == os.getpid()
    held.release()


def test_a_lock_of_a_dead_process_with_a_reused_pid_is_reclaimed(tmp_path, capsys):
    from synxray.datasets.lock import BuildLock, _start_time

    if _start_time(os.getpid()) is None:
        pytest.skip("needs /proc/PID/stat start times (Linux)")
    path = tmp_path / ".work" / "lock"
    path.parent.mkdir(parents=True)
    # this very PID, but a start time it never had: the owner that wrote it is gone, its PID reused
    owner = {"host": os.uname().nodename, "pid": os.getpid(), "start_time": _start_time(os.getpid()) - 1}
    path.write_text(json.dumps({**owner, "since": "2026-01-01T00:00:00Z"}))
    notes = []
    lock = BuildLock(path, log=notes.append).acquire()
    assert notes == [f"taking over a stale build lock of PID {os.getpid()}, which no longer runs"]
    assert json.loads(path.read_text())["start_time"] == _start_time(os.getpid())
    lock.release()


def test_library_image_writes_into_a_system_folder_are_refused():
    with pytest.raises(atomic.UnsafeTarget, match="inside the system folder /proc"):
        atomic.write_image("/proc/synxray.png", np.zeros((4, 4), np.uint8), "PNG")

"""synxray._shared.atomic: killed writers leave the old or the new file, modes follow the umask."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

from synxray._shared import atomic

OLD = b"old content\n"

# child: writes the target through the helper in 1 MiB chunks, announcing the first chunk
_CHILD = r"""
import importlib.util, sys, time
# load the module by file: importing the synxray package (torch, warp) would dominate the run time
spec = importlib.util.spec_from_file_location("atomic", sys.argv[4])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
write_atomic = mod.write_atomic
path, n_chunks, pause = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
def writer(fh):
    for i in range(n_chunks):
        fh.write(bytes([65 + i % 26]) * (1 << 20))
        if i == 0:
            fh.flush()
            print("writing", flush=True)
        time.sleep(pause)
write_atomic(path, writer)
print("done", flush=True)
"""


def _new_content(n_chunks):
    return b"".join(bytes([65 + i % 26]) * (1 << 20) for i in range(n_chunks))


def _run_child(path, n_chunks, pause):
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), str(n_chunks), str(pause), atomic.__file__],
        stdout=subprocess.PIPE,
        text=True,
    )


def test_sigkill_mid_write_leaves_old_file(tmp_path):
    target = tmp_path / "big.bin"
    target.write_bytes(OLD)
    child = _run_child(target, 40, 0.05)
    assert child.stdout.readline().strip() == "writing"
    # the temporary file exists and holds part of the new content: this is the torn state a plain write leaves
    time.sleep(0.2)
    parts = [p for p in tmp_path.iterdir() if p.name.endswith(atomic.TMP_SUFFIX)]
    assert len(parts) == 1 and 0 < parts[0].stat().st_size < 40 << 20
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    assert target.read_bytes() == OLD
    assert atomic.sweep_temporaries(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.bin"]


def test_sigkill_at_random_times_never_tears(tmp_path):
    # a few kills spread over the write and the rename: each leaves exactly the old or the new bytes
    n = 8
    new = _new_content(n)
    seen = set()
    for delay in (0.0, 0.15, None):  # None: after the child reports the write done
        target = tmp_path / f"f{delay}.bin"
        target.write_bytes(OLD)
        child = _run_child(target, n, 0.04)
        assert child.stdout.readline().strip() == "writing"
        if delay is None:
            assert child.stdout.readline().strip() == "done"
        else:
            time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        got = target.read_bytes()
        assert got in (OLD, new), f"torn file after kill at +{delay}s: {len(got)} bytes"
        seen.add(got == new)
    assert seen == {True, False}  # a kill during the write kept the old bytes; after it, the new ones


@pytest.mark.parametrize("exc", [KeyboardInterrupt, RuntimeError])
def test_exception_in_writer_keeps_old_file_and_removes_temporary(tmp_path, exc):
    target = tmp_path / "x.json"
    target.write_bytes(OLD)

    def writer(fh):
        fh.write(b"{half")
        raise exc("stop")

    with pytest.raises(exc):
        atomic.write_atomic(target, writer)
    assert target.read_bytes() == OLD
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_new_files_honour_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        ref = tmp_path / "plain.txt"
        with open(ref, "w") as fh:  # what the OS gives a plain new file
            fh.write("x")
        outs = [
            atomic.write_bytes(tmp_path / "a.bin", b"1"),
            atomic.write_text(tmp_path / "b.txt", "t"),
            atomic.write_json(tmp_path / "c.json", {"a": 1}),
            atomic.write_npy(tmp_path / "d.npy", np.zeros(3)),
            atomic.write_image(tmp_path / "e.png", np.zeros((4, 5), np.uint8), "PNG"),
        ]
    finally:
        os.umask(old)
    want = ref.stat().st_mode & 0o777
    assert want == 0o666 & ~mask
    for p in outs:
        assert p.stat().st_mode & 0o777 == want, p.name


def test_existing_file_keeps_its_mode(tmp_path):
    target = tmp_path / "k.txt"
    target.write_text("a")
    os.chmod(target, 0o640)
    atomic.write_text(target, "b")
    assert target.read_text() == "b" and target.stat().st_mode & 0o777 == 0o640


def test_contents_round_trip(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(np.load(atomic.write_npy(tmp_path / "a.npy", a)), a)
    img = (np.arange(20, dtype=np.uint8) * 12).reshape(4, 5)
    with Image.open(atomic.write_image(tmp_path / "i.png", img, "PNG")) as im:
        np.testing.assert_array_equal(np.asarray(im), img)
    f = np.linspace(0, 1, 20, dtype=np.float32).reshape(4, 5)
    with Image.open(atomic.write_image(tmp_path / "i.tif", f, "TIFF")) as im:
        np.testing.assert_array_equal(np.asarray(im), f)
    assert json.loads(atomic.write_json(tmp_path / "j.json", {"b": [1, 2]}).read_text()) == {"b": [1, 2]}
    with pytest.raises(ValueError):
        atomic.write_json(tmp_path / "n.json", {"x": float("nan")})
    assert not (tmp_path / "n.json").exists()
    assert atomic.write_text(tmp_path / "sub" / "t.txt", "é\n").read_bytes() == "é\n".encode()


def test_npy_refuses_object_arrays(tmp_path):
    with pytest.raises(ValueError):
        atomic.write_npy(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object))
    assert not list(tmp_path.iterdir())


def test_fsync_is_called_before_rename(tmp_path, monkeypatch):
    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    atomic.write_bytes(tmp_path / "s.bin", b"abc")
    assert calls[:2] == ["fsync", "replace"]
    assert calls.count("fsync") >= 1


def test_batch_writes_skip_fsync_until_sync_files(tmp_path, monkeypatch):
    calls = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    paths = [atomic.write_bytes(tmp_path / "b" / f"{i}.bin", bytes([i]) * 10, durable=False) for i in range(5)]
    assert calls == []  # no per-file flush
    atomic.sync_files(paths)
    assert [p.read_bytes() for p in paths] == [bytes([i]) * 10 for i in range(5)]
    # on Linux one syncfs covers the batch; elsewhere every file and the folder are fsync-ed
    if atomic._syncfs() is None or not sys.platform.startswith("linux"):
        assert len(calls) == 6
    else:
        assert calls == []


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_a_full_or_read_only_disk_names_the_file_and_leaves_nothing(tmp_path, code):
    target = tmp_path / "out" / "view.png"

    def writer(fh):
        fh.write(b"partial")
        raise OSError(code, os.strerror(code))  # what write() raises: no file name

    with pytest.raises(OSError) as e:
        atomic.write_atomic(target, writer)
    assert e.value.errno == code and str(target) in str(e.value) and "write elsewhere" in str(e.value)
    assert list((tmp_path / "out").iterdir()) == []  # no partial file, no temporary

"""Hostile input (issue 23): crafted headers, memory bombs, corrupted caches, nonsense numbers.

Bomb cases run in a child process under ``RLIMIT_AS`` and a timeout (:func:`_run_limited`):
a regression that allocates what a header claims dies there with MemoryError (or is killed),
and the test fails without taking the machine down.  Every case checks the one-line refusal.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest

from synxray.cli import main

# the child's address-space cap: imports of torch, numba and warp need ~3 GiB of mappings
AS_LIMIT = 6 * 2**30
CHILD_TIMEOUT = 240


def _run_limited(argv, env_extra=None, tmp=None):
    """``synxray ARGV`` in a child under RLIMIT_AS; returns (exit code, stderr lines).

    ``SYNXRAY_MEMORY_LIMIT`` is 2 GiB unless ``env_extra`` sets it ("" = the default, half of memory).
    """
    code = textwrap.dedent(f"""
        import resource, sys
        resource.setrlimit(resource.RLIMIT_AS, ({AS_LIMIT}, {AS_LIMIT}))
        from synxray.cli import main
        sys.exit(main({list(argv)!r}))
    """)
    env = {**os.environ, "SYNXRAY_MEMORY_LIMIT": str(2 * 2**30), **(env_extra or {})}
    env = {k: v for k, v in env.items() if v != ""}
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=CHILD_TIMEOUT, env=env, cwd=tmp
    )
    lines = [ln for ln in p.stderr.splitlines() if ln.strip() and "elapsed" not in ln]
    return p.returncode, lines


def _one_line_refusal(rc, lines, *needles):
    assert rc == 2, f"exit {rc}, stderr: {lines[-5:]}"
    assert "Traceback" not in "\n".join(lines), lines
    assert any(all(n in ln for n in needles) for ln in lines), lines


# ---------------------------------------------------------------------------------------------------------------
# 1. memory bombs: the claimed size is checked before anything is allocated
# ---------------------------------------------------------------------------------------------------------------
def _dicom_bomb(folder: Path, rows=65535, cols=65535, n=2):
    from tests.ct.ct_factory import ct_slice, write

    for i in range(n):
        ds = ct_slice(np.zeros((2, 2)), position=(0.0, 0.0, 2.0 * i), instance=i + 1)
        ds.Rows, ds.Columns = rows, cols  # the header claims 8 GiB per slice; the file holds 8 bytes of pixels
        write(ds, folder / f"s{i}.dcm")
    return folder


def test_dicom_header_claiming_65535_squared_is_refused_before_allocating(tmp_path):
    folder = _dicom_bomb(tmp_path / "bomb")
    rc, err = _run_limited(["render", str(folder), "-o", str(tmp_path / "x.png")])
    _one_line_refusal(rc, err, "series", "65535 rows x 65535 columns", "needs about", "GiB")


def test_dicom_header_claiming_more_pixels_than_the_file_holds_is_refused(tmp_path):
    from synxray import load_ct

    folder = _dicom_bomb(tmp_path / "small", rows=300, cols=300)  # 180 KB claimed, 8 bytes stored
    with pytest.raises(ValueError, match=r"the header claims 300 rows x 300 columns .* truncated or corrupt"):
        load_ct(folder)


def _nifti1(path: Path, dims, datatype=4, bitpix=16, data=b""):
    """A NIfTI-1 single file: 348-byte header, 4 bytes of extension flag, then ``data``."""
    hdr = bytearray(348)
    struct.pack_into("<i", hdr, 0, 348)
    struct.pack_into("<8h", hdr, 40, len(dims), *dims, *([1] * (7 - len(dims))))
    struct.pack_into("<hh", hdr, 70, datatype, bitpix)
    struct.pack_into("<8f", hdr, 76, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<f", hdr, 108, 352.0)  # vox_offset
    struct.pack_into("<f", hdr, 112, 1.0)  # scl_slope
    struct.pack_into("<h", hdr, 252, 1)  # qform_code
    struct.pack_into("<f", hdr, 280, 1.0)  # srow_x
    struct.pack_into("<f", hdr, 300, 1.0)  # srow_y
    struct.pack_into("<f", hdr, 320, 1.0)  # srow_z
    hdr[344:348] = b"n+1\0"
    raw = bytes(hdr) + b"\0\0\0\0" + data
    path.write_bytes(raw)
    return path


@pytest.mark.parametrize("side", [800, 32767])
def test_nifti_header_claiming_a_huge_volume_is_refused(tmp_path, side):
    f = _nifti1(tmp_path / "bomb.nii", (side, side, side), data=b"\0" * 16)  # 368 bytes in all
    assert f.stat().st_size == 368
    if side == 800:  # 5 GB of copies fit half of this machine's memory: the file-size check refuses it
        rc, err = _run_limited(["render", str(f), "-o", str(tmp_path / "x.png")], {"SYNXRAY_MEMORY_LIMIT": str(2**40)})
        _one_line_refusal(rc, err, "bomb.nii: the header claims 800x800x800 voxels", "truncated or corrupt")
    else:
        rc, err = _run_limited(["render", str(f), "-o", str(tmp_path / "x.png")])
        _one_line_refusal(rc, err, "bomb.nii", "32767x32767x32767 voxels needs about", "TiB")


def test_nifti_header_claiming_more_than_the_file_holds_is_refused(tmp_path):
    from synxray import load_ct

    f = _nifti1(tmp_path / "short.nii", (40, 40, 40), data=b"\0" * 100)
    with pytest.raises(ValueError, match=r"short.nii: the header claims 40x40x40 voxels .* truncated or corrupt"):
        load_ct(f)


def test_npy_header_claiming_a_huge_array_is_refused(tmp_path):
    f = tmp_path / "bomb.npy"
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000, 100000), }"
    header += " " * (117 - len(header)) + "\n"
    f.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + b"\0" * 64)
    rc, err = _run_limited(["render", str(f), "-o", str(tmp_path / "x.png")])
    _one_line_refusal(rc, err, "bomb.npy", "needs about", "PiB")


def _png_bomb(path: Path, side=20000):
    """A valid 8-bit gray PNG of side x side zeros, a few hundred KB (deflate of zero rows)."""
    row = b"\0" * (side + 1)
    comp = zlib.compressobj(9)
    data = b"".join(comp.compress(row) for _ in range(side)) + comp.flush()

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", data) + chunk(b"IEND", b""))
    return path


@pytest.fixture(scope="module")
def png_bomb(tmp_path_factory):
    return _png_bomb(tmp_path_factory.mktemp("bomb") / "bomb.png")


def test_png_decompression_bomb_in_register_is_one_line(tmp_path, png_bomb):
    from synxray.carm.geometry import Geometry

    g = tmp_path / "g.json"
    Geometry(detector_shape=(20000, 20000), pixel_pitch=(0.1, 0.1)).save(g)
    rc, err = _run_limited(
        ["register", "phantom:16", str(png_bomb), "--geometry", str(g), "-o", str(tmp_path / "o.json")]
    )
    _one_line_refusal(rc, err, "bomb.png")


def test_png_decompression_bomb_in_dataset_xray_is_one_line(tmp_path, png_bomb):
    import shutil

    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(png_bomb, images / "a.png")
    shutil.copy(png_bomb, images / "b.png")
    rc, err = _run_limited(["dataset", "xray", "--images", str(images), "-o", str(tmp_path / "ds"), "--quiet"])
    _one_line_refusal(rc, err, "a.png")
    assert not (tmp_path / "ds" / ".work").exists()  # item 6: a failed run leaves no empty .work folder


def test_read_image_refuses_a_bomb_under_the_memory_limit(monkeypatch, png_bomb):
    from synxray._shared.images import open_image_header

    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", str(2**20))
    with pytest.raises(ValueError, match="bomb.png"):
        open_image_header(png_bomb)


def test_sr_inference_memory_estimate_refuses_a_large_lr(monkeypatch):
    import torch

    from synxray.sr.archs import build_network
    from synxray.sr.evaluate import infer, infer_memory

    # the estimate against the measured peak of bench/sr_infer_memory.py (1.16 GiB for 128x128 with 512x512)
    est = infer_memory((128, 128), (512, 512))
    assert 1.0 * 2**30 < est < 1.5 * 2**30
    # terms by hand for a 1024 x 1024 LR: P = 16 Mi output pixels
    P, Pr = 16 * 1024 * 1024, 512 * 512
    assert (
        est
        < infer_memory((1024, 1024), (512, 512))
        == pytest.approx(3072 * P + 768 * Pr + 9216 * (1024 * 1024 + Pr / 16) + 4 * (Pr / 16) * 1024)
    )
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", str(2**30))
    with torch.device("meta"):
        net = build_network({"type": "TTSR"})
    with pytest.raises(
        ValueError,
        match=r"1024 rows x 1024 columns LR .* needs about 57\.4 GiB, more than the "
        r"limit of 1\.0 GiB .*tiles",
    ):
        infer(net, np.zeros((1024, 1024), np.uint8), np.zeros((512, 512), np.uint8))


def test_physics_blur_and_scatter_are_estimated_before_the_kernel(tmp_path, capsys):
    out = tmp_path / "b.png"
    assert main(["carm", "phantom:16", "-o", str(out), "--model", "physics", "--energy", "60", "--blur", "1e5"]) == 2
    err = capsys.readouterr().err
    assert "detector blur of 256x256 pixels padded by 400000 x 400000 needs about 18.6 TiB" in err
    assert main(["carm", "phantom:16", "-o", str(out), "--model", "physics", "--energy", "60", "--blur", "1e9"]) == 2
    assert "blur sigma 1e+09 pixels is out of range" in capsys.readouterr().err
    assert (
        main(
            [
                "carm",
                "phantom:16",
                "-o",
                str(out),
                "--model",
                "physics",
                "--energy",
                "60",
                "--scatter",
                "0.5",
                "--scatter-sigma",
                "1e300",
            ]
        )
        == 2
    )
    assert "scatter kernel_sigma_mm 1e+300 is out of range" in capsys.readouterr().err
    assert not out.exists()


# ---------------------------------------------------------------------------------------------------------------
# 8. sizes in messages, the environment variables every command honours
# ---------------------------------------------------------------------------------------------------------------
def test_sizes_below_a_mib_are_printed_in_bytes(monkeypatch):
    from synxray._shared.memory import check_memory, format_bytes

    assert format_bytes(1) == "1 bytes" and format_bytes(1023) == "1023 bytes"
    assert format_bytes(1536) == "1.5 KiB" and format_bytes(3 * 2**20) == "3.0 MiB"
    assert format_bytes(2**50 * 20) == "20.0 PiB"
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", "1.5")
    with pytest.raises(ValueError, match=r"needs about 1000 bytes, more than the limit of 1 bytes \(SYNXRAY_MEMORY"):
        check_memory(1000, "x")
    with pytest.raises(ValueError, match=r"needs about an unbounded amount"):
        check_memory(float("inf"), "x")


def test_register_honours_the_memory_limit_and_names_a_bad_threads_variable(tmp_path, monkeypatch, capsys):
    from synxray.carm.geometry import Geometry

    g = tmp_path / "g.json"
    Geometry(detector_shape=(64, 64), pixel_pitch=(4.0, 4.0)).save(g)
    x = tmp_path / "x.npy"
    np.save(x, np.zeros((64, 64)))
    args = ["register", "phantom:16", str(x), "--geometry", str(g), "-o", str(tmp_path / "o.json")]
    monkeypatch.setenv("SYNXRAY_THREADS", "abc")
    assert main(args) == 2
    assert "$SYNXRAY_THREADS must be an integer" in capsys.readouterr().err
    monkeypatch.delenv("SYNXRAY_THREADS")
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", "100000")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "registering on a detector of 64 rows x 64 columns" in err and "limit of 97.7 KiB" in err
    assert not (tmp_path / "o.json").exists()


def test_carm_honours_the_count_cache_variable(monkeypatch, capsys, tmp_path):
    import synxray
    from synxray.carm.geometry import Geometry

    monkeypatch.setenv("SYNXRAY_COUNT_CACHE_MB", "abc")
    assert main(["carm", "phantom:16", "-o", str(tmp_path / "c.png")]) == 2
    assert "$SYNXRAY_COUNT_CACHE_MB must be a size in MiB" in capsys.readouterr().err
    vol = synxray.load_ct("phantom:16")
    g = Geometry(detector_shape=(32, 32), pixel_pitch=(1.0, 1.0))
    monkeypatch.setenv("SYNXRAY_COUNT_CACHE_MB", "0")  # 0 caches nothing
    from synxray._shared.cache import COUNT_CACHE

    p = synxray.CarmProjector(vol, model="lut", backend="numba", splat="nearest")
    p.clear_cache()
    carm_keys = lambda: [k for k in COUNT_CACHE.keys() if k[0] == "carm"]  # noqa: E731
    a = p.render(g).image
    assert carm_keys() == []
    monkeypatch.setenv("SYNXRAY_COUNT_CACHE_MB", "64")
    b = p.render(g).image
    assert len(carm_keys()) == 1 and np.array_equal(a.numpy(), b.numpy())
    p.clear_cache()


# ---------------------------------------------------------------------------------------------------------------
# 3. cached examples: hashes verified on reuse, stale temporaries removed
# ---------------------------------------------------------------------------------------------------------------
from tests.ct.test_fetch import fake  # noqa: E402,F401  (the local-wheel fixture)


def test_a_flipped_byte_in_a_cached_example_is_caught_and_fetched_again(tmp_path, fake):  # noqa: F811
    from synxray.ct import examples as fetch

    folder = fetch.fetch_example("fake-dir", cache=tmp_path)
    f = folder / "1-001.dcm"
    good = f.read_bytes()
    st = f.stat()
    f.write_bytes(bytes([good[0] ^ 0xFF]) + good[1:])  # same size
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))  # and the same mtime
    notes = []
    assert fetch.fetch_example("fake-dir", cache=tmp_path, log=notes.append) == folder
    assert f.read_bytes() == good and len(fake) == 2  # downloaded again
    assert any("incomplete" in n for n in notes)


def test_a_stale_temporary_fetch_folder_is_removed(tmp_path, fake):  # noqa: F811
    from synxray.ct import examples as fetch

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / ".fake-dir.abc123"
    (stale / "wheel").mkdir(parents=True)
    (stale / "wheel" / "big.whl").write_bytes(b"x" * 1000)
    import socket

    (stale / ".owner").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    live = tmp_path / ".fake-dir.live42"
    live.mkdir()
    (live / ".owner").write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
    fetch.fetch_example("fake-dir", cache=tmp_path)
    assert not stale.exists() and live.exists()  # a running fetch's folder is left alone
    assert not [p for p in tmp_path.glob(".fake-dir.*") if p != live]

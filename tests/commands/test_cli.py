import shutil
import subprocess
import sys

import numpy as np
from PIL import Image

from synxray.cli import main


def test_demo_writes_contact_sheet_and_views(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--size", "24", "--device", "cpu"]) == 0
    sheet = np.asarray(Image.open(out / "contact_sheet.png"))
    assert sheet.shape == (3 * 24, 5 * 24) and sheet.dtype == np.uint8
    views = sorted(out.glob("view_*.png"))
    assert len(views) == 15
    centre = np.asarray(Image.open(out / "view_x+000.0_y+000.0.png"))
    np.testing.assert_array_equal(sheet[24:48, 48:72], centre)
    assert centre.std() > 5  # the phantom shows structure, not a flat image
    assert not list(out.glob("*.tmp*")) and not list(out.glob("tmp*"))


def test_demo_bad_backend_exits_2(tmp_path, capsys):
    import pytest

    with pytest.raises(SystemExit) as exc:  # --backend takes choices: argparse refuses it with demo's usage
        main(["demo", "-o", str(tmp_path / "x"), "--backend", "nope"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("usage: synxray demo") and "invalid choice: 'nope'" in err[-1], err
    assert "Traceback" not in "\n".join(err)
    assert not (tmp_path / "x").exists()


def test_demo_output_is_a_file_exits_2(tmp_path, capsys):
    f = tmp_path / "file.png"
    f.write_bytes(b"x")
    assert main(["demo", "-o", str(f), "--size", "8"]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_installed_entry_point_runs(tmp_path):
    exe = shutil.which("synxray")
    cmd = [exe] if exe else [sys.executable, "-m", "synxray.cli"]
    r = subprocess.run(
        cmd + ["demo", "-o", str(tmp_path / "d"), "--size", "16", "--device", "cpu"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "d" / "contact_sheet.png").exists()


def _synxray_cmd():
    exe = shutil.which("synxray")
    return [exe] if exe else [sys.executable, "-m", "synxray.cli"]


def test_ctrl_c_during_sweep_exits_130_with_complete_outputs(tmp_path):
    import signal
    import time

    out = tmp_path / "sw"
    p = subprocess.Popen(
        _synxray_cmd()
        + [
            "sweep",
            "phantom:24",
            "-o",
            str(out),
            "--x",
            "-170",
            "170",
            "1",
            "--y",
            "0",
            "0",
            "1",
            "--block",
            "1",
            "--device",
            "cpu",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while time.time() < deadline and len(list(out.glob("view_*.png"))) < 3:
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert err.strip().splitlines()[-1].startswith("synxray sweep: interrupted")
    views = sorted(x.name for x in out.glob("view_*.png"))
    assert 3 <= len(views) < 341  # stopped part way
    lines = (out / "angles.csv").read_text().splitlines()
    assert lines[0] == "file,tx_deg,ty_deg"
    assert sorted(ln.split(",")[0] for ln in lines[1:]) == views  # the index names exactly the views on disk
    for name in views:
        with Image.open(out / name) as im:
            assert im.size == (24, 24)
    assert not [x for x in out.iterdir() if x.name.endswith(".part")]


def test_ctrl_c_during_a_dataset_build_stops_workers_and_keeps_it_resumable(tmp_path):
    import os
    import signal
    import time

    from synxray.cli import main as cli_main
    from synxray.datasets.lock import process_alive
    from tests.datasets.test_dataset_lock import _children

    # A loaded machine can starve this polling loop until the whole build is done, so the group is
    # frozen (SIGSTOP) the moment 3 parts exist and the interrupt is delivered while it is frozen; if
    # the build still finished first, the precondition was not met and a 4x larger build is tried.
    def group_signal(sig):
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:  # the build already exited and was reaped
            pass

    for limit in ("40", "160"):
        out = tmp_path / f"ds{limit}"
        args = [
            "dataset",
            "refsr",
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
            limit,
            "--block",
            "1",
            "--test-groups",
            "2",
            "--quiet",
        ]
        p = subprocess.Popen(
            _synxray_cmd() + args + ["--workers", "2", "-o", str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        parts = out / ".work" / "parts"
        deadline = time.time() + 240
        while time.time() < deadline and p.poll() is None and not (parts.is_dir() and len(list(parts.iterdir())) >= 3):
            time.sleep(0.02)
        group_signal(signal.SIGSTOP)
        if p.poll() is None and not (out / "dataset.json").exists():
            break
        group_signal(signal.SIGCONT)
        p.communicate(timeout=120)
    kids = _children(p.pid)
    group_signal(signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    group_signal(signal.SIGCONT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("synxray dataset: interrupted")
    assert len(kids) >= 2
    time.sleep(1.0)
    assert not [k for k in kids if process_alive(k)]
    assert not (out / "dataset.json").exists() and not list(out.rglob("*.part"))
    for png in out.rglob("*.png"):
        Image.open(png).load()
    assert cli_main(args + ["--workers", "1", "-o", str(out)]) == 0
    assert cli_main(["dataset", "verify", str(out)]) == 0


def test_every_output_honours_the_umask(tmp_path):
    import os

    old = os.umask(0o027)
    try:
        assert main(["render", "phantom:12", "-o", str(tmp_path / "r" / "v.png"), "--backend", "numba"]) == 0
        assert main(["render", "phantom:12", "-o", str(tmp_path / "r" / "v.tif"), "--backend", "numba"]) == 0
        assert main(["render", "phantom:12", "-o", str(tmp_path / "r" / "v.npy"), "--backend", "numba"]) == 0
        assert main(["demo", "-o", str(tmp_path / "demo"), "--size", "12", "--backend", "numba"]) == 0
        assert (
            main(
                [
                    "sweep",
                    "phantom:12",
                    "-o",
                    str(tmp_path / "sw"),
                    "--x",
                    "0",
                    "10",
                    "10",
                    "--y",
                    "0",
                    "0",
                    "1",
                    "--backend",
                    "numba",
                ]
            )
            == 0
        )
        assert (
            main(
                [
                    "dataset",
                    "refsr",
                    "--ct",
                    "phantom:24",
                    "--image-size",
                    "32",
                    "--crop-size",
                    "8",
                    "--limit",
                    "1",
                    "--test-groups",
                    "1",
                    "--workers",
                    "1",
                    "--quiet",
                    "-o",
                    str(tmp_path / "ds"),
                ]
            )
            == 0
        )
    finally:
        os.umask(old)
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) > 30
    bad = {
        str(p.relative_to(tmp_path)): oct(p.stat().st_mode & 0o777) for p in files if p.stat().st_mode & 0o777 != 0o640
    }
    assert not bad  # 0o666 & ~0o027, as a plain open() would give

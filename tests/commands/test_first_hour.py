"""A new user's first hour (issue 26): no silent commands, no torch for ``--help``, no grid
artefacts at the defaults, one line for the namespace-package trap."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from synxray._shared.progress import Progress, format_seconds, heartbeat, stage

INTERVAL = 0.5  # seconds between progress lines in these tests (SYNXRAY_PROGRESS_INTERVAL)


def _timed_lines(cmd, env, cwd, timeout=120):
    """Run ``cmd``; returns ``(rc, [(seconds since the 'start' marker, line), ...])`` of stderr+stdout."""
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)
    lines, t0 = [], None
    deadline = time.monotonic() + timeout
    for line in p.stdout:
        now = time.monotonic()
        if line.startswith("start"):
            t0 = now
        elif t0 is not None:
            lines.append((now - t0, line.rstrip("\n")))
        assert now < deadline, "the command ran too long"
    return p.wait(timeout=10), lines


def _gaps(times, end):
    ts = [0.0, *times, end]
    return [b - a for a, b in zip(ts, ts[1:])]


# a CLI command whose one stage takes 3 s and prints nothing: the heartbeat must speak for it
_SLOW_DEMO = textwrap.dedent("""
    import sys, time
    import synxray.ct.phantom as phantom
    real = phantom.smooth_phantom
    def slow(size):
        time.sleep(3.0)  # a fake slow stage: no output of its own
        return real(size)
    phantom.smooth_phantom = slow
    from synxray.cli import main
    print("start", flush=True)
    t = time.monotonic()
    rc = main(["demo", "-o", sys.argv[1], "--size", "16", "--backend", "numba"])
    print(f"end {time.monotonic() - t:.3f}", flush=True)
    sys.exit(rc)
""")


def test_a_slow_silent_stage_still_prints_progress(tmp_path):
    env = dict(os.environ, SYNXRAY_PROGRESS_INTERVAL=str(INTERVAL), PYTHONUNBUFFERED="1")
    rc, lines = _timed_lines([sys.executable, "-c", _SLOW_DEMO, str(tmp_path / "d")], env, tmp_path)
    assert rc == 0, lines
    texts = [text for _, text in lines]
    assert texts[-1].startswith("end "), lines
    # the fake stage is silent for 3 s (six intervals): the heartbeat names it, again and again,
    # with an elapsed time that runs on; without the heartbeat no such line exists
    beats = [text for text in texts if text.startswith("synxray demo: building the head phantom")]
    assert len(beats) >= 3 and all(b.endswith(" elapsed") for b in beats), lines
    secs = [int(b.rsplit(", ", 1)[1].split()[0].split(":")[-1]) for b in beats]  # "0:ss elapsed"
    assert secs == sorted(secs) and secs[-1] > secs[0], beats  # not one burst: it spoke on through the stage
    wrote = next(i for i, text in enumerate(texts) if text.startswith("wrote "))
    assert max(i for i, text in enumerate(texts) if text in beats) < wrote, lines  # while the stage ran


def test_progress_lines_come_every_interval_with_an_eta_while_a_step_is_slow():
    out = io.StringIO()
    bar = Progress(4, "train", "step", file=out, tty=False, every=0.2)
    bar.update()
    time.sleep(1.1)  # one slow step: five intervals without an update
    bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) >= 5, lines
    assert all(line.startswith("train: ") and "elapsed" in line for line in lines)
    # after 1 of 4 steps in ~0.0 s, then ~1.1 s: the ETA of a line mid-step is (4 - 1) steps * elapsed / 1
    mid = [line for line in lines if line.startswith("train: 1/4 steps (25.0%)")]
    assert mid and all("ETA" in line for line in mid), lines
    assert lines[-1].startswith("train: 2/4 steps (50.0%)")


def test_progress_eta_and_time_format():
    bar = Progress(10, "x", "img", file=io.StringIO(), tty=False, every=60)
    bar._t0 -= 30.0  # 30 s elapsed
    assert bar.eta() is None  # nothing done yet: no rate
    bar.update(3)
    assert bar.eta() == pytest.approx(7 * 30.0 / 3, rel=0.01)
    bar.close()
    assert format_seconds(59.6) == "1:00" and format_seconds(3725) == "1:02:05" and format_seconds(None) == "?"
    resumed = Progress(10, "x", "img", initial=8, file=io.StringIO(), tty=False, every=60)
    resumed._t0 -= 10.0
    resumed.update(1)  # 1 new unit in 10 s, 1 left: the units done before the resume do not count
    assert resumed.eta() == pytest.approx(10.0, rel=0.01)
    resumed.close()


def test_heartbeat_is_quiet_while_the_command_prints(capsys):
    with heartbeat("synxray x", every=0.3):
        stage("counting", expected_s=100.0)
        for _ in range(10):
            print("busy", file=sys.stderr)
            time.sleep(0.1)
        time.sleep(0.8)  # now silent for more than two intervals
    err = capsys.readouterr().err.splitlines()
    beats = [line for line in err if line.startswith("synxray x: counting")]
    assert err[:10] == ["busy"] * 10 and beats, err
    assert all("ETA 1:" in b for b in beats), beats  # expected 100 s, about 1 s in
    assert threading.active_count() >= 1 and not [t for t in threading.enumerate() if t.name.startswith("heartbeat")]


def test_help_imports_no_torch():
    code = (
        "import sys; from synxray.cli import _parser; _parser(); "
        "print(sorted(m for m in ('torch', 'warp', 'numba') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_misspelt_option_gets_the_subcommands_usage_and_a_suggestion():
    from synxray.cli import main

    for argv in (["render", "--veiw", "ap"], ["render", "phantom:8", "-o", "x.png", "--veiw", "ap"]):
        r = subprocess.run([sys.executable, "-m", "synxray.cli", *argv], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2
        assert r.stderr.startswith("usage: synxray render "), r.stderr
        assert "did you mean --view" in r.stderr.splitlines()[-1], r.stderr
    with pytest.raises(SystemExit) as exc:
        main(["render", "phantom:8", "-o", "x.png", "--splat", "cubic"])
    assert exc.value.code == 2


def test_render_lists_splat_and_backend_choices(capsys):
    from synxray.cli import main

    with pytest.raises(SystemExit):
        main(["render", "--help"])
    out = capsys.readouterr().out
    assert "--splat {nearest,bilinear,area}" in out and "--backend {auto,warp,numba}" in out


def test_the_folder_that_holds_the_clone_gives_one_line(tmp_path):
    """``cd ..`` from a clone named synxray: Python takes the clone folder for a namespace package."""
    (tmp_path / "synxray").mkdir()  # a folder named synxray without __init__.py, like the clone
    code = (
        "import sys, synxray\n"
        "ns = getattr(synxray, '__file__', None) is None\n"
        "print('namespace' if ns else 'package', flush=True)\n"
        "if ns:\n"
        "    from synxray.cli import main\n"
        "    sys.exit(main(['demo', '-o', 'd']))\n"
        "print(synxray.head_phantom(8).shape)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    if r.stdout.startswith("namespace"):  # an editable install: the trap is real, and detected
        assert r.returncode == 2
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "the folder that holds the clone" in err[0] and "cd into the clone" in err[0], err
        assert not (tmp_path / "d").exists()
    else:  # a regular install wins over the folder: nothing to detect
        assert r.returncode == 0 and "(8, 8, 8)" in r.stdout, (r.stdout, r.stderr)


# ------------------------------------------------------------------ no grid artefacts at the defaults


def _holes(img: np.ndarray) -> int:
    """Zero-count pixels inside the body's footprint (the filled region of non-zero pixels)."""
    from scipy import ndimage

    body = img > 0
    return int((ndimage.binary_fill_holes(body) & ~body).sum())


def test_sweep_default_has_no_dot_holes_at_tx90_ty15(tmp_path):
    from PIL import Image

    from synxray.cli import main

    common = ["phantom:128", "--x", "90", "90", "1", "--y", "15", "15", "1", "--backend", "numba"]
    assert main(["sweep", *common, "-o", str(tmp_path / "default")]) == 0
    assert main(["sweep", *common, "-o", str(tmp_path / "thesis"), "--splat", "nearest"]) == 0
    default = np.asarray(Image.open(tmp_path / "default" / "view_x+090.0_y+015.0.png"))
    thesis = np.asarray(Image.open(tmp_path / "thesis" / "view_x+090.0_y+015.0.png"))
    assert (default > 0).sum() > 0.2 * default.size  # the head is in the view
    assert _holes(thesis) > 100  # the check sees the thesis's dot holes ...
    assert _holes(default) == 0  # ... and the default has none


def test_demo_default_has_no_moire_rings(tmp_path):
    """The binary phantom's staircase edges draw rings: high-frequency energy inside the skull of
    the (0, 0) view.  The default's partial-volume phantom has a fraction of it."""
    from PIL import Image
    from scipy import ndimage

    from synxray.cli import main

    def ring_energy(folder):
        img = np.asarray(Image.open(folder / "view_x+000.0_y+000.0.png")).astype(np.float64)
        inside = ndimage.binary_erosion(img > 120, iterations=6)  # inside the skull, away from its rim
        hp = img - ndimage.uniform_filter(img, 5)
        return float(np.abs(hp[inside]).mean()), int(inside.sum())

    assert main(["demo", "-o", str(tmp_path / "default"), "--size", "128", "--backend", "numba"]) == 0
    assert main(["demo", "-o", str(tmp_path / "thesis"), "--size", "128", "--backend", "numba", "--thesis"]) == 0
    (e_default, n_default), (e_thesis, n_thesis) = ring_energy(tmp_path / "default"), ring_energy(tmp_path / "thesis")
    assert n_default > 2000 and n_thesis > 2000
    assert e_default < 0.5 * e_thesis, (e_default, e_thesis)


def test_misspelt_subcommand_gets_a_suggestion(capsys):
    from synxray.cli import main

    for argv, want in ((["rendr"], "render"), (["sr", "trian"], "train"), (["dataset", "refrs"], "refsr")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        last = capsys.readouterr().err.splitlines()[-1]
        assert "invalid choice" in last and (f"did you mean {want}?" in last or f"maybe you meant '{want}'" in last), (
            last
        )


def test_no_suggestion_points_at_an_unrelated_option(capsys):
    from synxray.cli import main

    # carm has no --size (the detector size is in the geometry): the nearest option names, --view
    # and --seed, share only the dashes and a letter or two, so no option is suggested
    with pytest.raises(SystemExit) as exc:
        main(["carm", "phantom:8", "-o", "x.png", "--size", "-256"])
    assert exc.value.code == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert "unrecognized arguments: --size -256" in last and "did you mean" not in last, last
    with pytest.raises(SystemExit):
        main(["carm", "phantom:8", "-o", "x.png", "--modle", "lut"])
    assert "did you mean --model (not --modle)?" in capsys.readouterr().err


def test_one_compile_cache_outside_the_source_tree(tmp_path):
    """``import synxray`` points Warp's and Numba's caches at ``$SYNXRAY_KERNEL_CACHE`` before either
    loads: a Numba kernel compiled then lands there, and nothing new appears in the source tree."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    before = {p: p.stat().st_mtime_ns for d in ("kernels", "synxray") for p in (root / d).rglob("*.nb[ic]")}
    env = {k: v for k, v in os.environ.items() if k not in ("WARP_CACHE_PATH", "NUMBA_CACHE_DIR")}
    env["SYNXRAY_KERNEL_CACHE"] = str(tmp_path / "kc")
    code = textwrap.dedent("""
        import numpy as np
        import synxray
        from synxray._shared.devices import warp_devices
        from synxray.ct.load import _window_kernel
        import warp
        warp_devices()  # initialises Warp
        print(warp.config.kernel_cache_dir)
        out = np.zeros(4, np.uint8)
        _window_kernel()(np.array([-1000.0, 0.0, 500.0, 3000.0], np.float32), -1000.0, 255.0 / 2000.0, out)
        print(out.tolist())
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    warp_dir, values = r.stdout.split("\n")[:2]
    assert Path(warp_dir).resolve().is_relative_to((tmp_path / "kc" / "warp").resolve()), warp_dir
    assert values == "[0, 128, 191, 255]", values  # rint((hu + 1000) * 255 / 2000), clipped
    assert sorted((tmp_path / "kc" / "numba").rglob("*.nbi")), "Numba cached nothing in the kernel cache"
    after = {p: p.stat().st_mtime_ns for d in ("kernels", "synxray") for p in (root / d).rglob("*.nb[ic]")}
    assert {p for p, t in after.items() if before.get(p) != t} == set(), "Numba wrote into the source tree"

"""``synxray render`` and ``synxray sweep`` through ``main([...])``, and the installed entry point."""

import csv
import shutil
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import synxray
from synxray.cli import main
from synxray.commands.sweep import grid
from synxray.ct.load import load_ct, phantom_volume
from tests.ct.ct_factory import ct_slice, write, write_series

RNG = np.random.default_rng(11)


def reference(vol, angles=(0.0, 0.0), **kw):
    return synxray.render(vol, angles=angles, backend="numba", **kw).numpy()


def test_render_png_tif_npy_match_the_library(tmp_path, capsys):
    ref = reference(phantom_volume(24), (20.0, -10.0))
    for suffix in (".png", ".tif", ".npy"):
        out = tmp_path / f"v{suffix}"
        assert main(["render", "phantom:24", "-o", str(out), "--angles", "20", "-10", "--backend", "numba"]) == 0
        assert f"wrote {out} (24 rows x 24 columns" in capsys.readouterr().out
        if suffix == ".npy":
            np.testing.assert_array_equal(np.load(out), ref)
        elif suffix == ".tif":
            np.testing.assert_array_equal(np.asarray(Image.open(out)), ref)
        else:
            np.testing.assert_array_equal(np.asarray(Image.open(out)), np.clip(ref, 0, 255).astype(np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.npy", "v.png", "v.tif"]


def test_render_invert_lam_detector_and_view(tmp_path):
    vol = phantom_volume(20, view="ap")
    out = tmp_path / "a.png"
    assert (
        main(
            [
                "render",
                "phantom:20",
                "-o",
                str(out),
                "--view",
                "ap",
                "--invert",
                "--lam",
                "1.8",
                "--detector",
                "30",
                "26",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    ref = reference(vol, lam=1.8, detector_shape=(30, 26))
    img = np.asarray(Image.open(out))
    assert img.shape == (30, 26)
    np.testing.assert_array_equal(img, (255 - np.clip(ref, 0, 255)).astype(np.uint8))
    # lam scales I linearly (I = lam * S / D): half of the default 3.6
    full = reference(vol, detector_shape=(30, 26))
    np.testing.assert_allclose(ref, full / 2, rtol=1e-5, atol=1e-4)


def test_render_dicom_series_ap(tmp_path):
    hu = np.rint(RNG.uniform(-1000, 1500, size=(4, 6, 8)))
    write_series(tmp_path / "ct", hu, order=[1, 3, 0, 2])
    out = tmp_path / "ap.npy"
    assert (
        main(
            ["render", str(tmp_path / "ct"), "-o", str(out), "--view", "ap", "--resample", "none", "--backend", "numba"]
        )
        == 0
    )
    vol = load_ct(tmp_path / "ct", view="ap", resample=None)
    assert vol.shape == (6, 4, 8)
    np.testing.assert_array_equal(np.load(out), reference(vol))


def test_render_npy_with_spacing_and_insert(tmp_path):
    a = RNG.integers(0, 256, size=(3, 5, 5)).astype(np.uint8)
    np.save(tmp_path / "g.npy", a)
    out = tmp_path / "g.npy.out.npy"
    assert main(["render", str(tmp_path / "g.npy"), "-o", str(out), "--insert", "2", "--backend", "numba"]) == 0
    np.testing.assert_array_equal(np.load(out), reference(load_ct(tmp_path / "g.npy", insert=2)))
    out2 = tmp_path / "iso.npy"
    assert (
        main(
            [
                "render",
                str(tmp_path / "g.npy"),
                "-o",
                str(out2),
                "--spacing",
                "2",
                "1",
                "1",
                "--backend",
                "numba",
                "--angles",
                "0",
                "90",
            ]
        )
        == 0
    )
    got = np.load(out2)
    # 2 mm slices resampled to 1 mm: 5 slices, so the side view spans 5 bins along the slice axis
    spaced = load_ct(tmp_path / "g.npy", spacing=(2, 1, 1))
    assert spaced.shape == (5, 5, 5)
    np.testing.assert_array_equal(got, reference(spaced, (0.0, 90.0)))
    plain = reference(load_ct(tmp_path / "g.npy"), (0.0, 90.0))  # 1 mm default: 3 slices
    assert np.count_nonzero(plain.any(axis=1)) == 3 and np.count_nonzero(got.any(axis=1)) == 5


def _bad_input(tmp_path, case):
    """(argv INPUT, output path) for one bad-input case."""
    hu = np.rint(RNG.uniform(-1000, 1000, size=(3, 4, 4)))
    src, out = tmp_path / "in", tmp_path / "out" / "x.png"
    if case == "missing":
        src = tmp_path / "nope"
    elif case == "empty":
        src.mkdir()
    elif case == "not_dicom":
        src.mkdir()
        (src / "readme.txt").write_text("not an image")
    elif case == "single_slice":
        write_series(src, hu[:1])
    elif case == "mixed_series":
        write_series(src, hu, series_uid="1.2.3.1", names=["a0.dcm", "a1.dcm", "a2.dcm"])
        write_series(src, hu, series_uid="1.2.3.2", names=["b0.dcm", "b1.dcm", "b2.dcm"])
    elif case == "truncated":
        files = write_series(src, hu)
        files[2].write_bytes(files[2].read_bytes()[:-40])
    elif case == "unequal":
        write_series(src, hu)
        write(ct_slice(np.zeros((4, 6)), position=(0, 0, 50.0)), src / "wide.dcm")
    elif case == "nan_npy":
        a = hu.copy()
        a[0, 0, 0] = np.nan
        src = tmp_path / "v.npy"
        np.save(src, a)
    elif case in ("unwritable", "output_is_folder", "bad_suffix"):
        src = tmp_path / "v.npy"
        np.save(src, hu)
        if case == "unwritable":
            (tmp_path / "blocker").write_text("a file where a folder should be")
            out = tmp_path / "blocker" / "x.png"
        elif case == "output_is_folder":
            out = tmp_path / "out.png"
            out.mkdir()
        else:
            out = tmp_path / "out" / "x.bmp"
    elif case == "view_without_orientation":
        src = tmp_path / "v.npy"
        np.save(src, hu)
    return src, out


BAD = {
    "missing": "does not exist",
    "empty": "empty folder",
    "not_dicom": "no DICOM image files",
    "single_slice": "single image",
    "mixed_series": "2 DICOM series.*--series",
    "truncated": "truncated or corrupt",
    "unequal": "unequal slice sizes",
    "nan_npy": "NaN",
    "unwritable": "is a file, not a folder",
    "output_is_folder": "existing folder",
    "bad_suffix": "unknown image type",
    "view_without_orientation": "patient orientation",
}


@pytest.mark.parametrize("case", list(BAD))
def test_render_bad_input_exits_2_with_one_line(tmp_path, capsys, case):
    import re

    src, out = _bad_input(tmp_path, case)
    argv = ["render", str(src), "-o", str(out), "--backend", "numba"]
    if case == "view_without_orientation":
        argv += ["--view", "ap"]
    assert main(argv) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("synxray render: error: ") and re.search(BAD[case], lines[0]), lines[0]
    assert "Traceback" not in cap.err and cap.out == ""
    if case not in ("output_is_folder",):
        assert not out.exists()
    leftovers = [p for p in tmp_path.rglob("*") if p.name.endswith(".part") or p.name == "x.png"]
    assert leftovers == []


def test_sweep_grid_inclusive():
    assert grid(-120, 120, 5, "x")[:2] == [-120, -115] and len(grid(-120, 120, 5, "x")) == 49
    assert len(grid(-30, 30, 5, "y")) == 13  # 49 x 13 = 637 views, the thesis's C-arm grid
    assert grid(0, 1, 0.25, "x") == [0, 0.25, 0.5, 0.75, 1.0]
    assert grid(10, 0, -5, "x") == [10, 5, 0]
    assert grid(0, 0.9, 0.5, "x") == [0, 0.5]


def test_sweep_writes_every_view_once(tmp_path, capsys):
    out = tmp_path / "sw"
    assert (
        main(
            [
                "sweep",
                "phantom:16",
                "-o",
                str(out),
                "--x",
                "-10",
                "10",
                "5",
                "--y",
                "-5",
                "5",
                "5",
                "--backend",
                "numba",
                "--block",
                "4",
                "--format",
                "npy",
            ]
        )
        == 0
    )
    angles = [(x, y) for x in (-10, -5, 0, 5, 10) for y in (-5, 0, 5)]
    rows = list(csv.DictReader(open(out / "angles.csv")))
    assert [(float(r["tx_deg"]), float(r["ty_deg"])) for r in rows] == angles
    assert len(list(out.glob("view_*.npy"))) == 15
    ref = (
        synxray.Projector(phantom_volume(16), backend="numba", splat="bilinear").sweep(angles).numpy()
    )  # sweep's default
    for r, want in zip(rows, ref):
        np.testing.assert_array_equal(np.load(out / r["file"]), want)
    assert (out / "view_x-010.0_y+005.0.npy").exists()
    cap = capsys.readouterr()
    assert "wrote 15 views (5 x 3, 16 rows x 16 columns, npy)" in cap.out and "15/15" in cap.err  # the progress bar


def test_sweep_png_invert(tmp_path):
    out = tmp_path / "sw"
    assert (
        main(
            [
                "sweep",
                "phantom:12",
                "-o",
                str(out),
                "--x",
                "0",
                "0",
                "1",
                "--y",
                "0",
                "30",
                "30",
                "--backend",
                "numba",
                "--invert",
                "--splat",
                "nearest",
            ]
        )
        == 0
    )
    img = np.asarray(Image.open(out / "view_x+000.0_y+030.0.png"))
    ref = reference(phantom_volume(12), (0.0, 30.0))
    np.testing.assert_array_equal(img, (255 - np.clip(ref, 0, 255)).astype(np.uint8))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--x", "0", "10", "-5", "--y", "0", "0", "1"], "STEP must be non-zero and point from START to STOP"),
        (["--x", "0", "10", "0", "--y", "0", "0", "1"], "STEP must be non-zero"),
        (["--x", "0", "0", "1", "--y", "0", "0", "1", "--block", "0"], "--block"),
    ],
)
def test_sweep_bad_grid_exits_2(tmp_path, capsys, argv, match):
    assert main(["sweep", "phantom:8", "-o", str(tmp_path / "o")] + argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]
    assert not (tmp_path / "o").exists()


def test_sweep_output_is_a_file_and_bad_input(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["sweep", "phantom:8", "-o", str(tmp_path / "f"), "--x", "0", "0", "1", "--y", "0", "0", "1"]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert (
        main(
            ["sweep", str(tmp_path / "missing"), "-o", str(tmp_path / "o"), "--x", "0", "0", "1", "--y", "0", "0", "1"]
        )
        == 2
    )
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main(["render", "phantom:5000", "-o", str(tmp_path / "p.png")]) == 2
    assert "out of range" in capsys.readouterr().err


def test_installed_entry_point_renders(tmp_path):
    exe = shutil.which("synxray")
    cmd = [exe] if exe else [sys.executable, "-m", "synxray.cli"]
    out = tmp_path / "e.png"
    r = subprocess.run(
        cmd + ["render", "phantom:16", "-o", str(out), "--view", "lateral", "--backend", "numba"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(
        np.asarray(Image.open(out)), np.clip(reference(phantom_volume(16, view="lateral")), 0, 255).astype(np.uint8)
    )
    bad = subprocess.run(
        cmd + ["render", str(tmp_path / "none"), "-o", str(tmp_path / "n.png")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr


def test_render_bad_phantom_size_says_what_is_wrong(tmp_path, capsys):
    assert main(["render", "phantom:abc", "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "phantom size must be an integer" in err[0] and "does not exist" not in err[0]


def test_render_missing_geometry_file_is_one_clear_line(tmp_path, capsys):
    assert main(["render", "phantom:8", "-o", str(tmp_path / "x.png"), "--geometry", str(tmp_path / "g.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0] and "[Errno" not in err[0]
    assert not (tmp_path / "x.png").exists()


def test_render_geometry_without_angles_uses_the_file_pose(tmp_path):
    from synxray.carm.geometry import Geometry

    gpath = tmp_path / "g.json"
    g = Geometry(detector_shape=(20, 22), pixel_pitch=(2.0, 2.0), sid=300.0, sdd=500.0).with_pose(35.0, -15.0)
    gpath.write_text(g.to_json())
    base = ["phantom:16", "--geometry", str(gpath), "--backend", "numba"]
    assert main(["render", *base, "-o", str(tmp_path / "file.npy")]) == 0
    assert main(["render", *base, "-o", str(tmp_path / "pose.npy"), "--angles", "35", "-15"]) == 0
    assert main(["render", *base, "-o", str(tmp_path / "zero.npy"), "--angles", "0", "0"]) == 0
    file_pose, pose, zero = (np.load(tmp_path / f"{n}.npy") for n in ("file", "pose", "zero"))
    assert file_pose.shape == (20, 22)
    np.testing.assert_array_equal(file_pose, pose)
    assert np.abs(file_pose - zero).max() > 1.0


def test_render_reports_rows_and_columns(tmp_path, capsys):
    assert (
        main(["render", "phantom:12", "-o", str(tmp_path / "x.png"), "--detector", "14", "10", "--backend", "numba"])
        == 0
    )
    out = capsys.readouterr().out
    assert "(14 rows x 10 columns" in out
    with Image.open(tmp_path / "x.png") as im:
        assert im.size == (10, 14)  # PIL: (width, height)

"""Building datasets end to end on the phantom: files, determinism, verify, resume, errors.

Small images (64 px views, 16 px crops) and ``--limit`` keep every build to a
few seconds.  Patches are checked against renders made here with
:class:`synxray.Projector` and cut with plain slicing.
"""

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import synxray
from synxray.cli import main
from synxray.datasets.lock import process_alive
from synxray.datasets.sources import fit_volume
from tests.datasets.test_dataset_lock import _children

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
    "--test-groups",
    "3",
    "--seed",
    "7",
    "--quiet",
]


def _build(out, *extra, kind="refsr", args=ARGS):
    return main(["dataset", kind, *args, *extra, "-o", str(out)])


def _records(root):
    return [json.loads(line) for line in (Path(root) / "manifest.jsonl").read_text().splitlines()]


def _png(path):
    return np.asarray(Image.open(path))


def _tree(root):
    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("refsr") / "ds"
    assert _build(out, "--workers", "1") == 0
    return out


def test_counts_files_and_verify(built, capsys):
    recs = _records(built)
    train = [r for r in recs if r["split"] == "train"]
    test = [r for r in recs if r["split"] == "test"]
    assert len(train) == 6 * 5 and len(test) == 3
    assert sorted({r["pair"] for r in train}) == list(range(6))
    assert len(list((built / "train" / "input").glob("*.png"))) == 30
    assert len(list((built / "train" / "ref").glob("*.png"))) == 30
    assert len(list((built / "test").glob("*.png"))) == 15
    assert {r["source"]["patient"] for r in train} == {"a"}  # b (the last named) is held out
    header = json.loads((built / "dataset.json").read_text())
    assert header["config"]["held_out"] == "b" and not (built / ".work").exists()
    capsys.readouterr()
    assert main(["dataset", "verify", str(built)]) == 0
    assert "ok, refsr dataset, 33 records, 75 files" in capsys.readouterr().out


def test_patches_are_crops_of_independent_renders(built):
    """Input and reference patches equal the same box cut from views rendered here by another implementation.

    The build renders with Warp; the views here come from a fresh Numba projector per view (its own kernels,
    no state shared with the build), so equality checks the angles, box, splat mode and look end to end.
    Float sums in another order may round a pixel by one gray level, no more.
    """
    recs = _records(built)
    vols = {
        "phantom:48": fit_volume(synxray.head_phantom(48), (1, 1, 1), 64),
        "phantom:40": fit_volume(synxray.head_phantom(40), (1, 1, 1), 64),
    }
    header = json.loads((built / "dataset.json").read_text())
    assert [s["fitted_shape"] for s in header["sources"]] == [list(v.shape) for v in vols.values()]
    cfg = header["config"]
    assert cfg["backend"] == "warp" and cfg["splat"] == "bilinear"  # the recipe default, recorded

    def view(ct, angles):
        img = synxray.Projector(
            vols[ct], backend="numba", detector_shape=(64, 64), splat="bilinear", cache_counts=False
        ).render(angles)
        return (255 - np.rint(np.clip(img.numpy(), 0, 255))).astype(np.uint8)

    def close(got, want):
        d = np.abs(got.astype(int) - want.astype(int))
        assert d.max() <= 1 and (d > 0).mean() < 0.02, (d.max(), (d > 0).mean())

    checked = 0
    for r in recs:
        if r["split"] != "train" or r["crop"] > 1:
            continue
        top, left, h, w = r["box"]
        inp, ref = view(r["source"]["ct"], r["input_angles"]), view(r["source"]["ct"], r["ref_angles"])
        close(_png(built / r["files"]["input"]), inp[top : top + h, left : left + w])
        close(_png(built / r["files"]["ref"]), ref[top : top + h, left : left + w])
        checked += 1
    assert checked == 12
    g = next(r for r in recs if r["split"] == "test")
    close(_png(built / g["files"]["ref_L3"]), view(g["source"]["ct"], g["refs"][2]["angles"]))
    # a nearest-splat render differs visibly: the comparison above can tell the modes apart
    near = (
        synxray.Projector(vols[g["source"]["ct"]], backend="numba", detector_shape=(64, 64), splat="nearest")
        .render(g["refs"][2]["angles"])
        .numpy()
    )
    near8 = (255 - np.rint(np.clip(near, 0, 255))).astype(np.uint8)
    assert np.abs(near8.astype(int) - _png(built / g["files"]["ref_L3"]).astype(int)).max() > 1


def test_fitted_volume_keeps_every_view_on_the_detector():
    """Corners of the fitted box, rotated by SPEC 2's M at many angles, bin inside 64 x 64."""
    vol = fit_volume(synxray.head_phantom((40, 56, 48)), (1.5, 1.0, 1.0), 64)
    n, h, w = vol.shape
    assert abs(n / h - 60 / 56) < 0.06 and abs(w / h - 48 / 56) < 0.06  # spacing honoured, isotropic pitch
    rng = np.random.default_rng(0)
    corners = np.array(
        [
            [j - (h - 1) / 2, k - (w - 1) / 2, i - (n - 1) / 2]
            for i in (0, n - 1)
            for j in (0, h - 1)
            for k in (0, w - 1)
        ]
    )
    for tx, ty in rng.uniform(-180, 180, size=(200, 2)):
        cx, sx, cy, sy = (
            math.cos(math.radians(tx)),
            math.sin(math.radians(tx)),
            math.cos(math.radians(ty)),
            math.sin(math.radians(ty)),
        )
        rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
        ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
        p = corners @ (rx @ ry).T
        rows, cols = np.floor(p[:, 0] + 31.5 + 0.5), np.floor(p[:, 1] + 31.5 + 0.5)
        assert rows.min() >= 0 and rows.max() <= 63 and cols.min() >= 0 and cols.max() <= 63


def test_same_seed_identical_bytes_any_worker_count(built, tmp_path):
    other = tmp_path / "again"
    assert _build(other, "--workers", "2", "--block", "2") == 0
    # --block changes how work is cut into tasks, not the plan's samples: all bytes identical
    mine, theirs = _tree(built), _tree(other)
    header = json.loads(mine.pop("dataset.json"))
    header2 = json.loads(theirs.pop("dataset.json"))
    assert mine == theirs
    assert header2["manifest_sha256"] == header["manifest_sha256"]
    third = tmp_path / "seed8"
    assert _build(third, "--seed", "8", "--workers", "1") == 0
    assert _tree(third)["manifest.jsonl"] != mine["manifest.jsonl"]


def test_verify_finds_damage(built, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(built, bad)
    recs = _records(bad)
    f1 = bad / recs[0]["files"]["input"]
    data = bytearray(f1.read_bytes())
    data[-20] ^= 0xFF
    f1.write_bytes(bytes(data))
    (bad / recs[3]["files"]["ref"]).unlink()
    Image.fromarray(np.zeros((16, 16), np.uint8)).save(bad / "train" / "input" / "stray.png")
    capsys.readouterr()
    assert main(["dataset", "verify", str(bad)]) == 1
    err = capsys.readouterr().err
    assert f"{recs[0]['files']['input']}: sha256 differs" in err
    assert f"{recs[3]['files']['ref']}: missing" in err
    assert "stray.png: not in the manifest" in err
    assert "FAILED, 3 problems" in err


def test_rerun_complete_does_nothing_and_other_settings_refused(built, capsys):
    before = _tree(built)
    capsys.readouterr()
    assert _build(built, "--workers", "1") == 0
    assert "already complete" in capsys.readouterr().out
    assert _tree(built) == before
    assert _build(built, "--seed", "99") == 2
    assert "other settings" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, match",
    [
        (["--ct", "no/such/ct", "-o", "{out}"], "no such file"),
        (["--ct", "phantom:x", "-o", "{out}"], "phantom size must be an integer"),
        (["--ct", "phantom:32", "--image-size", "64", "-o", "{out}"], "crop size 160 exceeds"),
        (["--ct", "phantom:32", "phantom:32", "--patient", "a", "-o", "{out}"], "give one per series"),
        (
            ["--ct", "phantom:32", "--image-size", "64", "--crop-size", "16", "--workers", "0", "-o", "{out}"],
            "--workers must be",
        ),
        (
            ["--ct", "phantom:32", "--image-size", "64", "--crop-size", "16", "--backend", "cuda", "-o", "{out}"],
            "unknown backend 'cuda'",
        ),
        (["--ct", "phantom:32", "--view", "ap", "-o", "{out}"], "phantom and .npy volumes are used as stored"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path, capsys, args, match):
    args = [a.format(out=tmp_path / "o") for a in args]
    assert main(["dataset", "refsr", "--quiet", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and err[0].startswith("synxray dataset: error:")


def test_refuses_foreign_nonempty_folder_and_verify_of_non_dataset(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("mine")
    assert _build(tmp_path) == 2
    assert "not empty and holds no synxray dataset" in capsys.readouterr().err
    assert main(["dataset", "verify", str(tmp_path)]) == 2
    assert "dataset.json is missing" in capsys.readouterr().err
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_kill_and_resume(tmp_path):
    """SIGKILL of a --workers 2 build: no worker survives it, no truncated file, resumed = clean build."""
    out = tmp_path / "killed"
    args = [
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
        "40",
        "--block",
        "1",
        "--test-groups",
        "2",
        "--seed",
        "3",
        "--quiet",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "synxray.cli", "dataset", "refsr", *args, "--workers", "2", "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    parts = out / ".work" / "parts"
    deadline = time.time() + 240
    kids = []
    try:
        while time.time() < deadline and proc.poll() is None:
            kids = _children(proc.pid)
            if parts.is_dir() and len(list(parts.glob("*.jsonl"))) >= 4:
                break
            time.sleep(0.02)
        kids = _children(proc.pid)  # the two spawn workers (and multiprocessing's resource tracker)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = len(list(parts.glob("*.jsonl")))
    assert proc.returncode == -signal.SIGKILL and 4 <= done < 42, f"kill was not mid-run ({done} parts)"
    assert len(kids) >= 2, f"expected the worker processes as children, found {kids}"
    for p in out.rglob("*.png"):  # every final name is a whole image
        Image.open(p).load()
    time.sleep(5.0)
    alive = [k for k in kids if process_alive(k)]
    assert not alive, f"processes of the killed build still run 5 s later: {alive}"
    # the lock names the dead driver: the resumed build takes it over and finishes
    assert json.loads((out / ".work" / "lock").read_text())["pid"] == proc.pid
    assert main(["dataset", "refsr", *args, "--workers", "1", "-o", str(out)]) == 0
    assert main(["dataset", "verify", str(out)]) == 0
    assert not list(out.rglob("*.part"))
    clean = tmp_path / "clean"
    assert main(["dataset", "refsr", *args, "--workers", "1", "-o", str(clean)]) == 0
    assert _tree(out) == _tree(clean)


def test_sisr_lr_is_pil_bicubic_of_hr(tmp_path, capsys):
    from synxray.degrade import downscale

    out = tmp_path / "sisr"
    args = [
        "--ct",
        "phantom:40",
        "phantom:40",
        "--patient",
        "a",
        "b",
        "--image-size",
        "64",
        "--limit",
        "5",
        "--test-groups",
        "2",
        "--workers",
        "1",
        "--quiet",
    ]
    assert main(["dataset", "sisr", *args, "-o", str(out)]) == 0
    recs = _records(out)
    assert [r["split"] for r in recs].count("train") == 5 and [r["split"] for r in recs].count("test") == 2
    for r in recs:
        hr, lr = _png(out / r["files"]["HR"]), _png(out / r["files"]["LR"])
        assert hr.shape == (64, 64) and lr.shape == (16, 16) and r["kernel"] == "pil_bicubic"
        ref = np.asarray(Image.fromarray(hr).resize((16, 16), Image.BICUBIC))
        np.testing.assert_array_equal(lr, ref)
        np.testing.assert_array_equal(lr, downscale(hr, "pil_bicubic"))
    # the same inputs as the RefSR recipe with the same seed
    ref_out = tmp_path / "refsr"
    assert main(["dataset", "refsr", *args, "--crop-size", "16", "-o", str(ref_out)]) == 0
    a = [tuple(r["input_angles"]) for r in _records(ref_out) if r["split"] == "train" and r["crop"] == 0]
    b = [tuple(r["angles"]) for r in recs if r["split"] == "train"]
    assert a == b
    capsys.readouterr()
    assert main(["dataset", "verify", str(out)]) == 0


def _dicom(path, pixels, photometric):
    import pydicom
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = pydicom.Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.Modality = "DX"
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, photometric
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    ds.PixelData = pixels.astype(np.uint16).tobytes()
    ds.save_as(path, enforce_file_format=True)


def test_xray_folder_png_and_dicom(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:80, 0:80]
    for i in range(7):
        Image.fromarray(((xx * (i + 1) + yy * 2 + rng.integers(0, 30, (80, 80))) % 256).astype(np.uint8)).save(
            imgs / f"r{i}.png"
        )
    grad = (yy * 50 + xx).astype(np.uint16)  # 0..4029, fits 12 bits
    _dicom(imgs / "m2.dcm", grad, "MONOCHROME2")
    _dicom(imgs / "m1.dcm", grad, "MONOCHROME1")
    (imgs / "readme.txt").write_text("not an image")
    out = tmp_path / "xr"
    assert (
        main(
            [
                "dataset",
                "xray",
                "--images",
                str(imgs),
                "--image-size",
                "64",
                "--crop-size",
                "16",
                "--test-groups",
                "1",
                "--workers",
                "1",
                "--quiet",
                "-o",
                str(out),
            ]
        )
        == 0
    )
    recs = _records(out)
    train = [r for r in recs if r["split"] == "train"]
    test = [r for r in recs if r["split"] == "test"]
    assert len(test) == 1 and len(train) == (9 - 5) * 5
    assert all(r["source"]["input"] != r["source"]["ref"] for r in train)
    header = json.loads((out / "dataset.json").read_text())
    assert "readme.txt" not in header["config"]["images"] and len(header["config"]["images"]) == 9
    from synxray.datasets.sources import read_radiograph

    m1, m2 = read_radiograph(imgs / "m1.dcm"), read_radiograph(imgs / "m2.dcm")
    np.testing.assert_array_equal(m1, 255 - m2)  # same stored values, MONOCHROME1 shows them inverted
    expect = np.rint(grad / 4029.0 * 255).astype(np.uint8)
    assert np.abs(m2.astype(int) - expect).max() <= 1 and m2[0, 0] == 0 and m2[-1, -1] == 255
    capsys.readouterr()
    assert main(["dataset", "verify", str(out)]) == 0
    assert (
        main(
            [
                "dataset",
                "xray",
                "--images",
                str(imgs),
                "--image-size",
                "64",
                "--crop-size",
                "16",
                "--test-groups",
                "2",
                "--quiet",
                "-o",
                str(tmp_path / "x2"),
            ]
        )
        == 2
    )
    assert "too few for 2 test groups" in capsys.readouterr().err


def test_same_folder_rebuilt_from_another_ct_in_one_process(tmp_path):
    """A worker's resident volume is keyed by content, so reusing a folder path for another CT renders that CT."""
    import shutil

    out = tmp_path / "reuse"
    args = [
        "--ct",
        "phantom:48",
        "--image-size",
        "64",
        "--crop-size",
        "16",
        "--limit",
        "2",
        "--test-groups",
        "1",
        "--workers",
        "1",
        "--quiet",
    ]
    assert main(["dataset", "refsr", *args, "-o", str(out)]) == 0
    first = _tree(out)
    shutil.rmtree(out)
    args[1] = "phantom:32"
    assert main(["dataset", "refsr", *args, "-o", str(out)]) == 0
    fresh = tmp_path / "fresh"
    assert main(["dataset", "refsr", *args, "-o", str(fresh)]) == 0
    assert _tree(out) == _tree(fresh) and _tree(out)["manifest.jsonl"] != first["manifest.jsonl"]


def test_fit_axis_fills_the_frame(tmp_path):
    """--fit axis: the longest axis spans the view (thesis-like framing); more of each view is body."""
    from synxray.datasets.sources import fitted_shape

    assert fitted_shape((40, 56, 48), (1.5, 1.0, 1.0), 64, "axis") == (64, 60, 51)  # 60, 56, 48 mm times 64/60
    common = [
        "--ct",
        "phantom:48",
        "--image-size",
        "64",
        "--crop-size",
        "16",
        "--limit",
        "2",
        "--test-groups",
        "2",
        "--workers",
        "1",
        "--quiet",
    ]
    body = {}
    for fit in ("diagonal", "axis"):
        out = tmp_path / fit
        assert main(["dataset", "refsr", *common, "--fit", fit, "-o", str(out)]) == 0
        header = json.loads((out / "dataset.json").read_text())
        assert header["config"]["fit"] == fit
        shape = header["sources"][0]["fitted_shape"]
        assert (max(shape) == 64) == (fit == "axis")
        hr = [_png(out / r["files"]["HR"]) for r in _records(out) if r["split"] == "test"]
        body[fit] = np.mean([(h < 250).mean() for h in hr])
    assert body["axis"] > 1.8 * body["diagonal"]  # area scales by about (64 / (62 / sqrt(3)))^2 = 3.2


def test_crops_are_inside_the_body(tmp_path):
    """--min-body F: every training crop's input patch is at least F body (I > 4), measured here on the PNGs."""
    common = [
        "--ct",
        "phantom:48",
        "--image-size",
        "64",
        "--crop-size",
        "24",
        "--limit",
        "8",
        "--test-groups",
        "1",
        "--workers",
        "1",
        "--seed",
        "2",
        "--quiet",
    ]
    fracs = {}
    for mb in ("0.6", "0"):
        out = tmp_path / f"mb{mb}"
        assert main(["dataset", "refsr", *common, "--min-body", mb, "-o", str(out)]) == 0
        cfg = json.loads((out / "dataset.json").read_text())["config"]
        train = [r for r in _records(out) if r["split"] == "train"]
        got = [float((_png(out / r["files"]["input"]) < 251).mean()) for r in train]
        if mb == "0":
            assert "crop_body" not in cfg and all("body_fraction" not in r for r in train)
        else:
            assert cfg["crop_body"] == {"min_fraction": 0.6, "level": 4, "candidates": 16, "measured_on": "input patch"}
            assert [r["body_fraction"] for r in train] == pytest.approx(got, abs=1e-6)
            for r in train:  # reference patch cut from the same box as the input
                top, left, h, w = r["box"]
                assert (h, w) == (24, 24) and 0 <= top <= 40 and 0 <= left <= 40
        fracs[mb] = got
    assert min(fracs["0.6"]) >= 0.6
    assert min(fracs["0"]) < 0.6  # drawn anywhere, some crops are mostly air: the threshold did something
    assert main(["dataset", "verify", str(tmp_path / "mb0.6")]) == 0


def test_splat_is_a_recorded_recipe_option(tmp_path):
    common = [
        "--ct",
        "phantom:40",
        "--image-size",
        "64",
        "--crop-size",
        "16",
        "--limit",
        "1",
        "--test-groups",
        "1",
        "--workers",
        "1",
        "--quiet",
        "--min-body",
        "0",
    ]
    hr = {}
    for splat in ("nearest", "bilinear"):
        out = tmp_path / splat
        assert main(["dataset", "refsr", *common, "--splat", splat, "-o", str(out)]) == 0
        assert json.loads((out / "dataset.json").read_text())["config"]["splat"] == splat
        g = next(r for r in _records(out) if r["split"] == "test")
        hr[splat] = _png(out / g["files"]["HR"])
        vol = fit_volume(synxray.head_phantom(40), (1, 1, 1), 64)
        want = synxray.Projector(vol, backend="numba", detector_shape=(64, 64), splat=splat).render(g["hr_angles"])
        want8 = (255 - np.rint(np.clip(want.numpy(), 0, 255))).astype(np.uint8)
        assert np.abs(hr[splat].astype(int) - want8.astype(int)).max() <= 1
    assert np.abs(hr["nearest"].astype(int) - hr["bilinear"].astype(int)).max() > 1


def test_limit_caps_test_groups_and_says_so(tmp_path, capsys):
    from synxray._shared.devices import resolve

    args = [a for a in ARGS if a not in ("--test-groups", "3")]
    out = tmp_path / "lim"
    assert main(["dataset", "refsr", *args, "--workers", "1", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "--limit 6: at most 6 training pairs and 6 of 30 test groups (pass --test-groups to choose)" in err
    recs = _records(out)
    assert sum(r["split"] == "test" for r in recs) == 6 and sum(r["split"] == "train" for r in recs) == 30
    cfg = json.loads((out / "dataset.json").read_text())["config"]
    assert cfg["test_groups"] == 6
    # --device defaults to the best device present, as in render (here: the CPU)
    assert cfg["device"] == resolve("warp", None)[1]


def test_choose_box_against_brute_force():
    from synxray.datasets.generate import choose_box

    view = np.full((30, 40), 255, np.uint8)
    view[18:27, 25:37] = 100  # a 9 x 12 body blob in the lower right
    view[20, 30] = 252  # within 4 levels of air: not body
    air = [[0, 0, 8, 8], [2, 3, 8, 8]]

    def frac(t, l, h=8, w=8):
        return float((view[t : t + h, l : l + w] < 251).mean())

    box, f = choose_box(view, air, 0.9, 4)
    passing = [(t, l) for t in range(23) for l in range(33) if frac(t, l) >= 0.9]
    best = min(passing, key=lambda p: ((p[0] - 0) ** 2 + (p[1] - 0) ** 2, p[0], p[1]))
    assert box == [*best, 8, 8] and f == pytest.approx(frac(*best))
    assert choose_box(view, [[19, 27, 8, 8], *air], 0.9, 4)[0] == [19, 27, 8, 8]  # a passing candidate wins
    box, f = choose_box(view, air, 1.01, 4)  # nothing passes: the most body
    assert f == pytest.approx(max(frac(t, l) for t in range(23) for l in range(33)))

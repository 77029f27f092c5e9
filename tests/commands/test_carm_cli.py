"""``synxray carm``: geometry JSON in, image out, needle composited, clear errors."""

import numpy as np
import pytest
from PIL import Image

from synxray.carm.geometry import Geometry
from synxray.cli import main


@pytest.fixture
def geom(tmp_path):
    path = tmp_path / "g.json"
    Geometry(detector_shape=(40, 36), pixel_pitch=(2.0, 2.0), sid=300.0, sdd=600.0).save(path)
    return path


def test_carm_writes_png_and_geometry(tmp_path, geom, capsys):
    out, used = tmp_path / "v.png", tmp_path / "used.json"
    assert (
        main(
            [
                "carm",
                "phantom:24",
                "-o",
                str(out),
                "--geometry",
                str(geom),
                "--pose",
                "20",
                "-5",
                "--write-geometry",
                str(used),
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    img = np.asarray(Image.open(out))
    assert img.shape == (40, 36) and img.dtype == np.uint8 and img.std() > 3
    g = Geometry.load(used)
    assert (g.primary, g.secondary, g.sid) == (20.0, -5.0, 300.0)
    assert "wrote" in capsys.readouterr().out


def test_carm_attenuation_integral_with_needle(tmp_path, geom):
    from synxray.ct.load import phantom_volume

    base, both = tmp_path / "a.npy", tmp_path / "b.npy"
    args = ["carm", "phantom:24", "--geometry", str(geom), "--model", "attenuation", "--integral", "--backend", "numba"]
    assert main(args + ["-o", str(base)]) == 0
    # a needle through the phantom centre along the columns, in mm of the phantom's own spacing
    s0, s1, s2 = phantom_volume(24).spacing
    hub, tip = (11.5 * s0, 11.5 * s1, 1.0 * s2), (11.5 * s0, 11.5 * s1, 22.0 * s2)
    assert main(args + ["-o", str(both), "--needle", *map(str, hub + tip), "--needle-radius", "2"]) == 0
    a, b = np.load(base), np.load(both)
    assert a.shape == (40, 36) and a.max() > 0.3  # 24 voxels of about water: 0.02 * 24 * s0
    diff = b - a
    assert diff.min() >= -1e-6 and diff.max() > 0.5  # the needle only adds attenuation (4 mm chord x 0.23)
    assert np.count_nonzero(diff > 1e-4) < diff.size // 4


def test_carm_bad_geometry_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "g.json"
    bad.write_text('{"sid": -5}')
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--geometry", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sid must be > 0" in err[0]
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--integral"]) == 2
    assert "--integral needs --model attenuation" in capsys.readouterr().err


def test_carm_default_is_the_area_splat_and_nearest_is_the_thesis(tmp_path, geom, capsys):
    from synxray.carm.projector import render_carm
    from synxray.ct.load import phantom_volume

    g, vol = Geometry.load(geom), phantom_volume(24)
    outs = {}
    for name, extra in (("default", []), ("nearest", ["--splat", "nearest"])):
        outs[name] = tmp_path / f"{name}.npy"
        assert (
            main(["carm", "phantom:24", "-o", str(outs[name]), "--geometry", str(geom), "--backend", "numba"] + extra)
            == 0
        )
    # the default view is the artefact-free area splat (tests/test_carm.py); nearest is the thesis: 1 sub-voxel
    np.testing.assert_array_equal(np.load(outs["default"]), render_carm(vol, g, splat="area", backend="numba").image)
    thesis = render_carm(vol, g, splat="nearest", supersample=1, backend="numba").image.numpy()
    np.testing.assert_array_equal(np.load(outs["nearest"]), thesis)
    assert np.abs(np.load(outs["default"]) - thesis).max() > 1.0
    capsys.readouterr()
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--model", "attenuation", "--body"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--body needs --air-hu" in err[0]
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--air-hu", "lots"]) == 2
    assert "--air-hu must be a number (HU), 'auto' or 'none'" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
    # an explicit threshold and the body mask reach the projector
    out = tmp_path / "b.npy"
    assert (
        main(
            [
                "carm",
                "phantom:24",
                "-o",
                str(out),
                "--geometry",
                str(geom),
                "--backend",
                "numba",
                "--model",
                "attenuation",
                "--integral",
                "--air-hu",
                "-500",
                "--body",
            ]
        )
        == 0
    )
    want = render_carm(vol, g, model="attenuation", air_hu=-500.0, body=True, backend="numba").integral.numpy()
    np.testing.assert_array_equal(np.load(out), want)


def test_missing_geometry_file_and_oversized_detector_are_one_line(tmp_path, capsys, monkeypatch):
    out = tmp_path / "x.png"
    assert main(["carm", "phantom:8", "-o", str(out), "--geometry", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0] and "Errno" not in err[0]
    # a legal but huge detector is refused before anything is allocated (limit lowered to 64 MiB here)
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", str(64 * 2**20))
    big = tmp_path / "big.json"
    Geometry(detector_shape=(4000, 4000), pixel_pitch=(0.1, 0.1)).save(big)
    for model in ("lut", "attenuation"):
        assert main(["carm", "phantom:8", "-o", str(out), "--geometry", str(big), "--model", model]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "4000 rows x 4000 columns needs about" in err[0] and "limit" in err[0]
    assert not out.exists()
    # the same detector renders when the limit allows it (the check is an estimate, not a refusal)
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", str(2**40))
    small = tmp_path / "small.json"
    Geometry(detector_shape=(16, 16), pixel_pitch=(2.0, 2.0)).save(small)
    assert main(["carm", "phantom:8", "-o", str(out), "--geometry", str(small)]) == 0 and out.exists()

"""Render modes through the command line."""

import numpy as np

import synxray
from synxray.cli import main


def test_render_modes_match_the_library(tmp_path):
    out = tmp_path / "v.npy"
    assert (
        main(
            [
                "render",
                "phantom:24",
                "-o",
                str(out),
                "--angles",
                "20",
                "-10",
                "--splat",
                "bilinear",
                "--supersample",
                "2",
                "--accumulate",
                "fixed",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    from synxray.ct.load import phantom_volume

    v = phantom_volume(24)
    expect = synxray.render(v, (20.0, -10.0), splat="bilinear", supersample=2, accumulate="fixed", device="cpu")
    np.testing.assert_array_equal(np.load(out), expect.numpy())
    nearest = synxray.render(v, (20.0, -10.0), device="cpu").numpy()
    assert not np.array_equal(np.load(out), nearest)


def test_bad_mode_exits_2_without_output(tmp_path, capsys):
    import pytest

    out = tmp_path / "v.png"
    with pytest.raises(SystemExit) as exc:  # --splat takes choices (issue 26): argparse lists them
        main(["render", "phantom:8", "-o", str(out), "--splat", "cubic", "--device", "cpu"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "invalid choice: 'cubic'" in err[-1] and "'nearest', 'bilinear'" in err[-1], err
    assert not out.exists()


def test_render_and_sweep_through_a_geometry_file(tmp_path):
    from synxray.carm.geometry import Geometry
    from synxray.carm.projector import render_carm
    from synxray.ct.load import phantom_volume

    g = Geometry(detector_shape=(40, 36), pixel_pitch=(2.0, 2.0), sid=400.0, sdd=600.0)
    gfile = tmp_path / "g.json"
    g.save(gfile)
    out = tmp_path / "c.npy"
    assert (
        main(
            [
                "render",
                "phantom:32",
                "-o",
                str(out),
                "--geometry",
                str(gfile),
                "--angles",
                "25",
                "-5",
                "--device",
                "cpu",
            ]
        )
        == 0
    )
    v = phantom_volume(32)
    expect = render_carm(
        v, g.with_pose(25.0, -5.0), model="lut", splat="nearest", device="cpu", backend="auto"
    ).image.numpy()  # the CLI default
    got = np.load(out)
    assert got.shape == (40, 36)
    np.testing.assert_array_equal(got, expect)
    assert (
        main(
            [
                "sweep",
                "phantom:32",
                "-o",
                str(tmp_path / "sw"),
                "--geometry",
                str(gfile),
                "--x",
                "25",
                "30",
                "5",
                "--y",
                "-5",
                "-5",
                "1",
                "--format",
                "npy",
                "--device",
                "cpu",
                "--splat",
                "nearest",
            ]
        )
        == 0
    )
    np.testing.assert_array_equal(np.load(tmp_path / "sw" / "view_x+025.0_y-005.0.npy"), expect)

"""Render modes through the command line."""

import numpy as np

import synxray
from synxray.cli import main


def test_render_modes_match_the_library(tmp_path):
    out = tmp_path / "v.npy"
    assert main(["render", "phantom:24", "-o", str(out), "--angles", "20", "-10", "--splat", "bilinear",
                 "--supersample", "2", "--accumulate", "fixed", "--device", "cpu"]) == 0
    from synxray.io import phantom_volume

    v = phantom_volume(24)
    expect = synxray.render(v, (20.0, -10.0), splat="bilinear", supersample=2, accumulate="fixed", device="cpu")
    np.testing.assert_array_equal(np.load(out), expect.numpy())
    nearest = synxray.render(v, (20.0, -10.0), device="cpu").numpy()
    assert not np.array_equal(np.load(out), nearest)


def test_bad_mode_exits_2_without_output(tmp_path, capsys):
    out = tmp_path / "v.png"
    assert main(["render", "phantom:8", "-o", str(out), "--splat", "cubic", "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown splat 'cubic'" in err[0]
    assert not out.exists()

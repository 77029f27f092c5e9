"""``model="physics"`` in the dataset recipes: config, seeds, determinism, outline, bad options.

Tiny phantom views (48 px, 16 px crops, two pairs and one test group) keep
each build to a few seconds.  Views are checked against
:func:`synxray.render_carm` called here on the stored HU volume, and the
outline against the thesis :class:`synxray.Projector` render of the fitted
gray volume.
"""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import synxray
from synxray.carm.geometry import Geometry
from synxray.cli import main
from synxray.ct.phantom import head_phantom
from synxray.datasets import plan_refsr, plan_sisr
from synxray.datasets.sources import fit_hu_volume, fit_volume

ARGS = [
    "--ct",
    "phantom:48",
    "--image-size",
    "48",
    "--crop-size",
    "16",
    "--limit",
    "2",
    "--test-groups",
    "1",
    "--seed",
    "5",
    "--quiet",
    "--model",
    "physics",
    "--kvp",
    "100",
    "--mas",
    "1",
]


def _records(root):
    return [json.loads(line) for line in (Path(root) / "manifest.jsonl").read_text().splitlines()]


def _png(path):
    return np.asarray(Image.open(path))


def _tree(root):
    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _seed(key):
    # the documented rule, written out here: SeedSequence of the key, first uint32 word
    return int(np.random.SeedSequence(key).generate_state(1, np.uint32)[0])


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    out = tmp_path_factory.mktemp("phys") / "ds"
    assert main(["dataset", "refsr", *ARGS, "--noise", "--workers", "1", "-o", str(out)]) == 0
    return out


def test_manifest_records_model_options_and_view_seeds(noisy):
    header = json.loads((noisy / "dataset.json").read_text())
    cfg = header["config"]
    assert cfg["model"] == "physics" and cfg["splat"] is None
    assert cfg["physics"]["kvp"] == 100.0 and cfg["physics"]["mas"] == 1.0 and cfg["physics"]["noise"] is True
    assert cfg["look"].startswith("fluoroscopy")
    src = header["sources"][0]
    assert len(src["fitted_hu_sha256"]) == 64 and src["pitch_mm"] > 0
    recs = _records(noisy)
    train = [r for r in recs if r["split"] == "train"]
    test = [r for r in recs if r["split"] == "test"]
    assert len(train) == 10 and len(test) == 1
    for r in train:
        assert r["noise_seeds"] == {"input": _seed([5, 3, 1, r["pair"], 0]), "ref": _seed([5, 3, 1, r["pair"], 1])}
    g = test[0]
    assert g["noise_seeds"] == {
        "HR": _seed([5, 3, 2, g["group"], 0]),
        **{f"ref_L{k}": _seed([5, 3, 2, g["group"], k]) for k in range(1, 5)},
    }
    # every view has its own noise: 2 per pair, 5 per group, all distinct
    seeds = {s for r in recs for s in r["noise_seeds"].values()}
    assert len(seeds) == 2 * 2 + 5


def test_test_views_equal_render_carm_and_pitch_is_the_fit(noisy):
    """Each stored test view is render_carm(model="physics") of the fitted HU through a parallel geometry."""
    header = json.loads((noisy / "dataset.json").read_text())
    src = header["sources"][0]
    gray = head_phantom(48)
    # the fitted HU volume, rebuilt here; it is the gray fit in HU to within the gray rounding (1/2 level)
    hu = fit_hu_volume(gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000), (1, 1, 1), 48)
    fitted_gray = fit_volume(gray, (1, 1, 1), 48)
    assert list(hu.shape) == src["fitted_shape"]
    assert np.abs(hu - (fitted_gray.astype(np.float32) * (2000 / 255) - 1000)).max() <= 0.5 * 2000 / 255 + 1e-3
    # a 48-voxel phantom fitted to 27 voxels: each fitted voxel is 48/27 mm
    assert src["pitch_mm"] == pytest.approx(48 / 27)
    g = _records(noisy)[-1]
    p = src["pitch_mm"]
    for key, ang in [("HR", g["hr_angles"])] + [(f"ref_L{r['level']}", r["angles"]) for r in g["refs"]]:
        geo = Geometry(
            detector_shape=(48, 48), pixel_pitch=(p, p), primary=ang[0], secondary=ang[1], projection="parallel"
        )
        res = synxray.render_carm(
            hu,
            geo,
            model="physics",
            spacing=(p, p, p),
            kvp=100.0,
            mas=1.0,
            noise=True,
            seed=g["noise_seeds"][key],
            look="fluoroscopy",
            device="cpu",
        )
        want = np.rint(np.clip(res.image.numpy().astype(np.float64) * 255, 0, 255)).astype(np.uint8)
        assert np.array_equal(_png(noisy / g["files"][key]), want), key


def test_physics_views_differ_from_lut_but_share_the_outline(noisy):
    """The physics test views and the thesis lut views of the same angles: same body, other pixels.

    Five views of one group (80..160 degrees); a left-right mirrored physics
    view would fail (IoU 0.70 at (120, -120) when this was written).
    """
    g = _records(noisy)[-1]
    vol = fit_volume(head_phantom(48), (1, 1, 1), 48)
    proj = synxray.Projector(vol, backend="numba", detector_shape=(48, 48), splat="bilinear")
    for key, ang in [("HR", g["hr_angles"])] + [(f"ref_L{r['level']}", r["angles"]) for r in g["refs"]]:
        phys = _png(noisy / g["files"][key])
        lut8 = (255 - np.rint(np.clip(proj.render(ang).numpy(), 0, 255))).astype(np.uint8)
        m_lut, m_phys = lut8 < 251, phys < 251  # body: I > 4, the recipes' body level
        iou = (m_lut & m_phys).sum() / (m_lut | m_phys).sum()
        assert m_lut.sum() > 200 and iou > 0.9, (key, iou)
        diff = np.abs(phys.astype(int) - lut8.astype(int))[m_lut & m_phys]
        assert diff.mean() > 5, key  # a different model, not the lut bytes again


def test_same_bytes_for_any_worker_count_and_block(noisy, tmp_path):
    other = tmp_path / "again"
    assert main(["dataset", "refsr", *ARGS, "--noise", "--workers", "2", "--block", "1", "-o", str(other)]) == 0
    mine, theirs = _tree(noisy), _tree(other)
    h1, h2 = json.loads(mine.pop("dataset.json")), json.loads(theirs.pop("dataset.json"))
    assert mine == theirs and h1["manifest_sha256"] == h2["manifest_sha256"]


def test_noise_is_seeded_and_noise_free_build_differs(noisy, tmp_path):
    quiet = tmp_path / "quiet"
    assert main(["dataset", "refsr", *ARGS, "--workers", "1", "-o", str(quiet)]) == 0
    cfg = json.loads((quiet / "dataset.json").read_text())["config"]
    assert cfg["physics"]["noise"] is False
    g_noisy, g_quiet = _records(noisy)[-1], _records(quiet)[-1]
    assert "noise_seeds" not in g_quiet
    a, b = _png(noisy / g_noisy["files"]["HR"]), _png(quiet / g_quiet["files"]["HR"])
    assert not np.array_equal(a, b)
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 10  # noise on the same image, not another view


def test_lut_default_records_lut_and_carries_no_physics():
    a = plan_refsr(["phantom:32"], image_size=32, crop=16, limit=2, test_groups=1)
    b = plan_refsr(["phantom:32"], image_size=32, crop=16, limit=2, test_groups=1, model="lut", splat="bilinear")
    assert a.config == b.config and a.tasks == b.tasks
    assert a.config["model"] == "lut" and a.config["splat"] == "bilinear" and "physics" not in a.config
    assert all("noise_seeds" not in t for t in a.tasks) and all("noise_seeds" not in r for r in a.records)
    s = plan_sisr(["phantom:32"], image_size=32, limit=2, test_groups=1, model="physics", noise=True)
    assert s.config["model"] == "physics"
    assert [r["noise_seeds"]["HR"] for r in s.records if r["split"] == "train"] == [
        _seed([0, 3, 1, r["index"], 0]) for r in s.records if r["split"] == "train"
    ]


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--kvp", "100"], "kvp applies to model 'physics' only"),
        (["--noise"], "noise applies to model 'physics' only"),
        (["--model", "physics", "--kvp", "600"], "outside SpekPy's tables"),
        (["--model", "physics", "--mas", "0"], "mas must be a finite number > 0"),
        (["--model", "physics", "--mas", "nan"], "mas must be a finite number > 0"),
        (["--model", "physics", "--splat", "nearest"], "splat applies to model 'lut' only"),
        (["--model", "physics", "--backend", "numba"], "casts its rays with Warp"),
        (["--model", "physics", "--display-window", "2", "1"], "hi > lo"),
    ],
)
def test_bad_options_one_line_exit_2(tmp_path, capsys, extra, match):
    out = tmp_path / "o"
    args = [
        "dataset",
        "refsr",
        "--quiet",
        "--ct",
        "phantom:32",
        "--image-size",
        "32",
        "--crop-size",
        "16",
        *extra,
        "-o",
        str(out),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0] and err[0].startswith("synxray dataset: error:"), err
    assert not out.exists()

"""CarmViews over a small built ``carm`` dataset: the files' values, seeded augmentation, flips that move
landmarks, masks and the projection matrix together, and two DataLoader workers."""

import json

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from synxray.carm import Geometry
from synxray.cli import main
from synxray.datasets import CarmViews
from synxray.datasets.carm_views import flip_matrix

CT = "phantom:32"
# off-centre points, so a mirror moves them
LANDMARKS = [[15.5, 15.5, 15.5], [6.0, 24.0, 9.0], [20.0, 5.0, 27.0]]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("carmviews")
    (d / "lm.json").write_text(json.dumps(LANDMARKS))
    out = d / "ds"
    args = [CT, "--views", "6", "--seed", "3", "--size", "24", "--block", "3", "--quiet", "--workers", "1"]
    assert main(["dataset", "carm", *args, "--landmarks", str(d / "lm.json"), "-o", str(out)]) == 0
    return out


def _pixel(matrix, point_mm, spacing=1.0):
    h = matrix[:3] @ np.append(np.asarray(point_mm, np.float64) / spacing, 1.0)
    return h[:2] / h[2]


def test_plain_items_are_the_files(built):
    ds = CarmViews(built)
    for i in range(len(ds)):
        it = ds[i]
        d = built / f"views/{i:06d}"
        png = np.asarray(Image.open(d / "image.png")).astype(np.float32) / 65535
        assert torch.equal(it["image"][0], torch.from_numpy(png))
        g = Geometry.load(d / "pose.json")
        assert it["distances"].tolist() == pytest.approx([g.sid, g.sdd], rel=1e-6)
        assert it["flip"].tolist() == [0, 0]
        for k, name in enumerate(ds.materials):
            mask = np.asarray(Image.open(d / f"mask_{name}.png")) > 0
            assert np.array_equal(it["masks"][k].numpy(), mask)
        # the stored landmark pixel is the matrix applied to the mm point (the phantom has 1 mm voxels)
        for p, row in zip(LANDMARKS, it["landmarks"].numpy()):
            np.testing.assert_allclose(_pixel(it["matrix"].numpy(), p), row[:2], atol=1e-4)


def test_flips_move_landmarks_masks_and_matrix_together(built):
    plain = CarmViews(built)
    aug = CarmViews(built, flip=True, seed=5)
    seen = set()
    for epoch in range(4):
        aug.set_epoch(epoch)
        for i in range(len(aug)):
            a, p = aug[i], plain[i]
            fr, fc = (bool(x) for x in a["flip"])
            seen.add((fr, fc))
            dims = [d for d, on in ((1, fr), (2, fc)) if on]
            want = torch.flip(p["image"], dims) if dims else p["image"]
            assert torch.equal(a["image"], want)
            assert torch.equal(a["masks"], torch.flip(p["masks"], dims) if dims else p["masks"])
            assert torch.equal(a["lengths"], torch.flip(p["lengths"], dims) if dims else p["lengths"])
            assert torch.equal(a["pose"], p["pose"])
            H, W = a["image"].shape[1:]
            lm = a["landmarks"].numpy()
            ref = p["landmarks"].numpy()
            np.testing.assert_allclose(lm[:, 0], (H - 1 - ref[:, 0]) if fr else ref[:, 0], atol=1e-5)
            np.testing.assert_allclose(lm[:, 1], (W - 1 - ref[:, 1]) if fc else ref[:, 1], atol=1e-5)
            for pt, row in zip(LANDMARKS, lm):
                np.testing.assert_allclose(_pixel(a["matrix"].numpy(), pt), row[:2], atol=1e-4)
            # a mask pixel under a landmark stays under it after the flip
            r, c = np.rint(ref[0, :2]).astype(int)
            r2, c2 = np.rint(lm[0, :2]).astype(int)
            assert torch.equal(a["masks"][:, r2, c2], p["masks"][:, r, c])
    assert len(seen) >= 3  # the coins do flip


def test_flip_matrix_is_an_involution():
    F = flip_matrix((24, 30), True, True)
    np.testing.assert_array_equal(F @ F, np.eye(4))
    np.testing.assert_array_equal(F @ np.array([0.0, 0.0, 1.0, 1.0]), [23.0, 29.0, 1.0, 1.0])


def test_intensity_and_noise_are_seeded_and_clipped(built):
    a = CarmViews(built, intensity=0.2, noise=0.05, seed=1)
    b = CarmViews(built, intensity=0.2, noise=0.05, seed=1)
    c = CarmViews(built, intensity=0.2, noise=0.05, seed=2)
    plain = CarmViews(built)[2]["image"].double()
    x = a[2]["image"]
    assert torch.equal(x, b[2]["image"])
    assert not torch.equal(x, c[2]["image"])
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    # the draw order of the module docstring, redone here
    rng = np.random.default_rng([1, 0, 2])
    rng.integers(2, size=2)
    gain, off = rng.uniform(0.8, 1.2), rng.uniform(-0.2, 0.2)
    z = rng.standard_normal(tuple(x.shape[1:]))
    want = np.clip(gain * plain[0].numpy() + off + 0.05 * z, 0, 1).astype(np.float32)
    np.testing.assert_array_equal(x[0].numpy(), want)
    a.set_epoch(1)
    assert not torch.equal(a[2]["image"], x)
    assert torch.equal(a[2]["masks"], CarmViews(built)[2]["masks"])


@pytest.mark.parametrize(
    "kw, match",
    [({"flip": 1}, "flip must be True or False"), ({"intensity": 1.0}, "intensity"), ({"noise": -0.1}, "noise")],
)
def test_bad_augmentation_one_line(built, kw, match):
    with pytest.raises(ValueError, match=match):
        CarmViews(built, **kw)


def test_two_workers_give_the_items_of_the_main_process(built):
    ds = CarmViews(built, flip=True, intensity=0.1, noise=0.02, seed=7)
    ds.set_epoch(3)
    main_items = [ds[i] for i in range(len(ds))]
    batches = list(DataLoader(ds, batch_size=4, num_workers=2))
    assert [len(b["index"]) for b in batches] == [4, 2]
    for key in ("image", "masks", "lengths", "matrix", "flip", "pose", "distances"):
        got = torch.cat([b[key] for b in batches])
        assert torch.equal(got, torch.stack([it[key] for it in main_items])), key
    lm = torch.cat([b["landmarks"] for b in batches])
    assert torch.allclose(lm, torch.stack([it["landmarks"] for it in main_items]), equal_nan=True)


@pytest.mark.parametrize("fmt", ["npy", "tiff"])
def test_float_images_and_the_needle_chord(tmp_path, fmt):
    from synxray.datasets import build, plan_carm

    needle = {"hub": [2.0, 16.0, 16.0], "tip": [20.0, 16.0, 16.0], "radius": 4.0, "mu": 0.5, "tip_length": 2.0}
    out = tmp_path / "ds"
    build(plan_carm([CT], 2, 1, detector_shape=(16, 16), image_format=fmt, needle=needle), out, progress=False)
    ds = CarmViews(out)
    it = ds[1]
    d = out / "views/000001"
    if fmt == "npy":
        stored = np.load(d / "image.npy")
    else:
        import tifffile

        stored = tifffile.imread(d / "image.tiff")
    assert torch.equal(it["image"][0], torch.from_numpy(stored))
    chord = np.load(d / "needle_chord.npy")
    assert chord.max() > 0  # the needle is in view
    assert torch.equal(it["needle"][0], torch.from_numpy(chord))
    aug = CarmViews(out, flip=True, seed=0)
    for epoch in range(6):
        aug.set_epoch(epoch)
        a = aug[1]
        dims = [k + 1 for k, on in enumerate(a["flip"].tolist()) if on]
        assert torch.equal(a["needle"], torch.flip(it["needle"], dims) if dims else it["needle"])

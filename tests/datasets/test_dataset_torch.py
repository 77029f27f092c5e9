"""torch Dataset classes: the agreed item contract, LR made on the fly by the named kernel."""

import numpy as np
import pytest
import torch
from PIL import Image

from synxray.cli import main
from synxray.datasets import ChestXrayRef, SynXrayRefSR, SynXraySISR
from synxray.degrade import TRAINING_KERNELS

pytestmark = pytest.mark.usefixtures("one_torch_thread")


KEYS = {"LR", "LR_sr", "HR", "Ref", "Ref_sr"}
CT = [
    "--ct",
    "phantom:40",
    "phantom:40",
    "--patient",
    "a",
    "b",
    "--image-size",
    "64",
    "--limit",
    "3",
    "--test-groups",
    "2",
    "--workers",
    "1",
    "--quiet",
]


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("torchds")
    assert main(["dataset", "refsr", *CT, "--crop-size", "32", "-o", str(base / "refsr")]) == 0
    assert main(["dataset", "sisr", *CT, "-o", str(base / "sisr")]) == 0
    imgs = base / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 256, (70, 90), dtype=np.uint8)).save(imgs / f"x{i}.png")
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
                "32",
                "--test-groups",
                "0",
                "--workers",
                "1",
                "--quiet",
                "-o",
                str(base / "xray"),
            ]
        )
        == 0
    )
    return base


def _u8(t):
    return np.rint(t[0].numpy() * 255).astype(np.uint8)


def _pil(img, size, mode):
    return np.asarray(Image.fromarray(img).resize((size[1], size[0]), mode))


def _check_contract(item, hr_side):
    assert KEYS <= set(item)
    for k in KEYS:
        t = item[k]
        assert t.dtype == torch.float32 and t.ndim == 3 and t.shape[0] == 1, k
        assert float(t.min()) >= 0.0 and float(t.max()) <= 1.0, k
    assert item["HR"].shape[1:] == (hr_side, hr_side) == item["LR_sr"].shape[1:] == item["Ref_sr"].shape[1:]
    assert item["LR"].shape[1:] == (hr_side // 4, hr_side // 4)


def test_refsr_train_items(roots):
    ds = SynXrayRefSR(roots / "refsr", kernel="pil_bilinear", return_meta=True)
    assert len(ds) == 15
    it = ds[4]
    _check_contract(it, 32)
    rec = it["meta"]["record"]
    hr = np.asarray(Image.open(roots / "refsr" / rec["files"]["input"]))
    ref = np.asarray(Image.open(roots / "refsr" / rec["files"]["ref"]))
    np.testing.assert_array_equal(_u8(it["HR"]), hr)
    np.testing.assert_array_equal(_u8(it["Ref"]), ref)
    lr = _pil(hr, (8, 8), Image.BILINEAR)
    np.testing.assert_array_equal(_u8(it["LR"]), lr)
    np.testing.assert_array_equal(_u8(it["LR_sr"]), _pil(lr, (32, 32), Image.BICUBIC))
    # Ref_sr is PIL bicubic down and up whatever the LR kernel (thesis 6.3.1): never the sample's own kernel
    np.testing.assert_array_equal(_u8(it["Ref_sr"]), _pil(_pil(ref, (8, 8), Image.BICUBIC), (32, 32), Image.BICUBIC))
    assert it["meta"]["kernel"] == "pil_bilinear"
    assert set(SynXrayRefSR(roots / "refsr")[0]) == KEYS  # no extra keys unless asked


def test_default_kernel_is_the_manifest_one_and_random_draws_training_kernels(roots):
    ds = SynXrayRefSR(roots / "refsr", return_meta=True)
    assert ds[0]["meta"]["kernel"] == "pil_bicubic"
    g = torch.Generator().manual_seed(0)
    rnd = SynXrayRefSR(roots / "refsr", kernel="random", generator=g, return_meta=True)
    seen = {rnd[i % len(rnd)]["meta"]["kernel"] for i in range(40)}
    assert seen == set(TRAINING_KERNELS)
    for k in ("cv_cubic", "cv_linear"):
        import cv2

        it = SynXrayRefSR(roots / "refsr", kernel=k)[1]
        hr = _u8(it["HR"])
        interp = cv2.INTER_CUBIC if k == "cv_cubic" else cv2.INTER_LINEAR
        np.testing.assert_array_equal(_u8(it["LR"]), cv2.resize(hr, (8, 8), interpolation=interp))


def test_refsr_test_items_by_level(roots):
    all_items = SynXrayRefSR(roots / "refsr", split="test", return_meta=True)
    assert len(all_items) == 2 * 4
    l3 = SynXrayRefSR(roots / "refsr", split="test", level=3, return_meta=True)
    assert len(l3) == 2
    it = l3[0]
    _check_contract(it, 64)
    rec = it["meta"]["record"]
    np.testing.assert_array_equal(_u8(it["Ref"]), np.asarray(Image.open(roots / "refsr" / rec["files"]["ref_L3"])))
    with pytest.raises(ValueError, match="level must be one of 1..4"):
        SynXrayRefSR(roots / "refsr", split="test", level=5)


def test_sisr_items_use_the_written_lr(roots):
    ds = SynXraySISR(roots / "sisr", return_meta=True)
    assert len(ds) == 3
    it = ds[2]
    _check_contract(it, 64)
    rec = it["meta"]["record"]
    np.testing.assert_array_equal(_u8(it["LR"]), np.asarray(Image.open(roots / "sisr" / rec["files"]["LR"])))
    assert torch.equal(it["Ref"], it["LR_sr"])  # no reference information beyond the LR input
    other = SynXraySISR(roots / "sisr", kernel="pil_nearest")[2]
    np.testing.assert_array_equal(_u8(other["LR"]), _pil(_u8(it["HR"]), (16, 16), Image.NEAREST))


def test_xray_items_and_wrong_kind(roots):
    ds = ChestXrayRef(roots / "xray")
    assert len(ds) == 3 * 5
    _check_contract(ds[0], 32)
    with pytest.raises(ValueError, match="is a 'refsr' dataset"):
        ChestXrayRef(roots / "refsr")
    with pytest.raises(ValueError, match="unknown kernel"):
        SynXrayRefSR(roots / "refsr", kernel="lanczos")
    loader = torch.utils.data.DataLoader(ds, batch_size=4, shuffle=False)
    batch = next(iter(loader))
    assert batch["HR"].shape == (4, 1, 32, 32) and batch["LR"].shape == (4, 1, 8, 8)


def test_ref_sr_ignores_an_unseen_test_kernel(roots):
    for k in ("cv_cubic", "pil_nearest"):
        it = SynXrayRefSR(roots / "refsr", "test", kernel=k)[0]
        ref = _u8(it["Ref"])
        side = ref.shape[0]
        want = _pil(_pil(ref, (side // 4, side // 4), Image.BICUBIC), (side, side), Image.BICUBIC)
        np.testing.assert_array_equal(_u8(it["Ref_sr"]), want)


def test_validation_split_is_disjoint_by_angle_and_patient(tmp_path):
    root = tmp_path / "three"
    assert (
        main(
            [
                "dataset",
                "refsr",
                "--ct",
                "phantom:40",
                "phantom:40",
                "phantom:40",
                "--patient",
                "a",
                "b",
                "c",
                "--image-size",
                "64",
                "--crop-size",
                "32",
                "--limit",
                "12",
                "--test-groups",
                "2",
                "--workers",
                "1",
                "--quiet",
                "-o",
                str(root),
            ]
        )
        == 0
    )
    full = SynXrayRefSR(root, "train").records
    tr = SynXrayRefSR(root, "train", val_fraction=0.25).records
    va = SynXrayRefSR(root, "val", val_fraction=0.25).records
    te = SynXrayRefSR(root, "test").records

    def angles(recs, key="input_angles"):
        return {tuple(r[key]) for r in recs}

    def patients(recs):
        return {r["source"]["patient"] for r in recs}

    assert tr and va and not angles(tr) & angles(va)
    assert len(patients(full)) == 2 and len(patients(va)) == 1 and not patients(tr) & patients(va)
    assert not angles(va) & angles(te, "hr_angles")  # 24-degree grid against the test grid
    assert {r["pair"] for r in va}.isdisjoint({r["pair"] for r in tr})
    assert len(SynXrayRefSR(root, "val", val_fraction=0.25)) == len(va) * 1  # one item per patch pair
    with pytest.raises(ValueError, match="val_fraction"):
        SynXrayRefSR(root, "val")


def test_augmentation_flips_hr_and_ref_alike_before_degrading(roots):
    plain = SynXrayRefSR(roots / "refsr", kernel="pil_bicubic")
    g = torch.Generator().manual_seed(3)
    aug = SynXrayRefSR(roots / "refsr", kernel="pil_bicubic", augment=True, generator=g)
    changed = 0
    for i in range(6):
        a, p = aug[i], plain[i]
        hr, ref = _u8(p["HR"]), _u8(p["Ref"])
        for f in (lambda x: x, lambda x: x[:, ::-1], lambda x: x.T, lambda x: x[:, ::-1].T):
            if np.array_equal(_u8(a["HR"]), f(hr)) and np.array_equal(_u8(a["Ref"]), f(ref)):
                lr = _pil(np.ascontiguousarray(f(hr)), (8, 8), Image.BICUBIC)
                np.testing.assert_array_equal(_u8(a["LR"]), lr)  # LR made from the flipped HR
                changed += not np.array_equal(f(hr), hr)
                break
        else:
            raise AssertionError(f"item {i}: HR and Ref not transformed alike")
    assert changed > 0

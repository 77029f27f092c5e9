"""torch Dataset classes: the agreed item contract, LR made on the fly by the named kernel."""

import numpy as np
import pytest
import torch
from PIL import Image

from synxray.cli import main
from synxray.datasets import ChestXrayRef, SynXrayRefSR, SynXraySISR
from synxray.degrade import TRAINING_KERNELS


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One intra-op thread: on the shared 2-core machine two spinning OpenMP threads made
    tiny convolutions 15x slower (1.5 s against 0.1 s per tiny TTSR step, load 5)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


KEYS = {"LR", "LR_sr", "HR", "Ref", "Ref_sr"}
CT = ["--ct", "phantom:40", "phantom:40", "--patient", "a", "b", "--image-size", "64", "--limit", "3",
      "--test-groups", "2", "--workers", "1", "--quiet"]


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
    assert main(["dataset", "xray", "--images", str(imgs), "--image-size", "64", "--crop-size", "32",
                 "--test-groups", "0", "--workers", "1", "--quiet", "-o", str(base / "xray")]) == 0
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
    np.testing.assert_array_equal(_u8(it["Ref_sr"]), _pil(_pil(ref, (8, 8), Image.BILINEAR), (32, 32), Image.BICUBIC))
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

"""Sample contract, crops, kernels, determinism, folder datasets, and a tiny rendered set."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from synxray.degrade import downscale, resize
from synxray.sr.data import FolderDataset, PairDataset, synxray_s

pytestmark = pytest.mark.usefixtures("one_torch_thread")


KEYS = ("LR", "LR_sr", "HR", "Ref", "Ref_sr")


def _img(seed, size=32):
    return np.random.default_rng(seed).integers(0, 256, (size, size), dtype=np.uint8)


def test_sample_contract_and_kernels():
    hr, ref = _img(0), _img(1)
    s = PairDataset([hr], [ref], kernels=("pil_nearest",))[0]
    for k in KEYS:
        assert s[k].dtype == torch.float32 and s[k].dim() == 3 and s[k].shape[0] == 1
        assert 0 <= s[k].min() and s[k].max() <= 1
    lr8 = downscale(hr, "pil_nearest")
    assert np.array_equal(np.round(s["LR"][0].numpy() * 255).astype(np.uint8), lr8)
    assert np.array_equal(np.round(s["LR_sr"][0].numpy() * 255).astype(np.uint8), resize(lr8, (32, 32), "pil_bicubic"))
    want = resize(downscale(ref, "pil_bicubic"), (32, 32), "pil_bicubic")
    assert np.array_equal(np.round(s["Ref_sr"][0].numpy() * 255).astype(np.uint8), want)
    assert s["kernel"] == "pil_nearest"


def test_crops_share_box_and_are_deterministic():
    hr = np.arange(64 * 64, dtype=np.int64).reshape(64, 64) % 251
    hr = hr.astype(np.uint8)
    ds = PairDataset([hr], [hr], crop=16, crops_per_pair=5, seed=7)
    assert len(ds) == 5
    for i in range(5):
        s = ds[i]
        assert torch.equal(s["HR"], s["Ref"]) and s["HR"].shape == (1, 16, 16)
    again = PairDataset([hr], [hr], crop=16, crops_per_pair=5, seed=7)
    assert ds.boxes == again.boxes


def test_multi_kernel_draws_depend_on_epoch_and_index_only():
    ds = PairDataset(
        [_img(i) for i in range(6)],
        [_img(i + 9) for i in range(6)],
        kernels=("pil_bicubic", "pil_bilinear", "pil_nearest"),
        seed=1,
    )
    draws = [ds[i]["kernel"] for i in range(6)]
    assert len(set(draws)) > 1
    assert draws == [ds[i]["kernel"] for i in range(6)]
    ds.set_epoch(1)
    assert draws != [ds[i]["kernel"] for i in range(6)]


def test_folder_dataset(tmp_path):
    rows = []
    for i in range(2):
        Image.fromarray(_img(i)).save(tmp_path / f"hr{i}.png")
        Image.fromarray(_img(i + 5)).save(tmp_path / f"ref{i}.png")
        rows.append({"hr": f"hr{i}.png", "ref": f"ref{i}.png", "kernel": "pil_bilinear"})
    (tmp_path / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    ds = FolderDataset(tmp_path)
    assert len(ds) == 2 and ds[1]["kernel"] == "pil_bilinear"
    assert np.array_equal(np.round(ds[1]["HR"][0].numpy() * 255).astype(np.uint8), _img(1))
    assert FolderDataset(tmp_path, "cv_cubic")[0]["kernel"] == "cv_cubic"
    (tmp_path / "manifest.jsonl").write_text(json.dumps({"image": "hr0.png"}) + "\n")
    with pytest.raises(ValueError, match="needs an HR"):
        FolderDataset(tmp_path)
    with pytest.raises(OSError, match="no manifest"):
        FolderDataset(tmp_path / "nothing")


def test_rendered_set_holds_out_test_angles(tmp_path):
    s = synxray_s("phantom", 32, None, n_train=3, n_val=1, n_test=2, seed=0, cache_dir=tmp_path)
    assert s["source"] == "phantom"
    assert s["train"][0].shape == (3, 32, 32) and s["train"][0].dtype == np.uint8
    train_angles = set(s["train"][2]) | set(s["val"][2])
    assert not train_angles & set(s["test"][2])
    assert all(a % 24 == 0 and b % 24 == 0 for a, b in train_angles)
    assert all(a % 20 == 0 and b % 20 == 0 for a, b in s["test"][2])
    cached = synxray_s("phantom", 32, None, n_train=3, n_val=1, n_test=2, seed=0, cache_dir=tmp_path)
    assert np.array_equal(cached["test"][1], s["test"][1])


def test_folder_training_validates_on_a_held_out_split_never_test(tmp_path):
    from synxray.cli import main
    from synxray.sr.data import build_datasets

    ds = tmp_path / "ds"
    assert (
        main(
            [
                "dataset",
                "refsr",
                "--ct",
                "phantom:40",
                "--patient",
                "a",
                "--image-size",
                "64",
                "--crop-size",
                "16",
                "--limit",
                "6",
                "--test-groups",
                "1",
                "--quiet",
                "--workers",
                "1",
                "-o",
                str(ds),
            ]
        )
        == 0
    )
    opt = {
        "source": "folder",
        "train_path": str(ds),
        "val_path": str(ds),
        "test_path": None,
        "kernels": ["pil_bicubic"],
        "kernel": "pil_bicubic",
        "val_fraction": 0.34,
        "augment": True,
    }
    sets = build_datasets(opt)
    tr, va = sets["train"].records, sets["val"].records
    assert {r["split"] for r in tr + va} == {"train"}  # validation is never the test split
    assert not {tuple(r["input_angles"]) for r in tr} & {tuple(r["input_angles"]) for r in va}
    assert len({tuple(r["input_angles"]) for r in va}) == 2 and sets["train"].augment and not sets["val"].augment

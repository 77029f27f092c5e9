"""OnlineCarm: the recipe's views pixel for pixel, tensors that are the renderer's own memory, worker and
epoch seeding that replays, the memory check before workers start."""

import json

import numpy as np
import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from synxray.carm import Geometry
from synxray.cli import main
from synxray.datasets import OnlineCarm
from synxray.datasets.carm_plan import transmission_u16

CT = "phantom:32"
LANDMARKS = [[15.5, 15.5, 15.5], [6.0, 24.0, 9.0]]
SIZE = 24


def _build(root, model, n=5, seed=4):
    (root / "lm.json").write_text(json.dumps(LANDMARKS))
    out = root / f"ds_{model}"
    args = [CT, "--views", str(n), "--seed", str(seed), "--size", str(SIZE), "--block", "2", "--quiet"]
    args += ["--workers", "1", "--model", model, "--landmarks", str(root / "lm.json"), "-o", str(out)]
    assert main(["dataset", "carm", *args]) == 0
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("online"), "attenuation")


def _png(root, i):
    return np.asarray(Image.open(root / f"views/{i:06d}/image.png"))


def _online(**kw):
    kw = {"length": 5, "detector_shape": (SIZE, SIZE), "landmarks": LANDMARKS} | kw
    return OnlineCarm([CT], 4, **kw)


def test_same_seed_gives_the_recipes_views(built):
    ds = _online(batch=3)  # a sweep of 3 poses, then of 2: the batches cut across the recipe's tasks
    items = list(ds)
    assert [it["index"].tolist() for it in items] == [[0, 1, 2], [3, 4]]
    q = _online(batch=3, quantize=True)
    for it, qi in zip(items, q):
        for k, i in enumerate(it["index"].tolist()):
            png = _png(built, i)
            t = it["image"][k, 0].numpy()
            assert t.dtype == np.float32 and t.shape == (SIZE, SIZE)
            assert np.array_equal(transmission_u16(t), png)  # bit for bit with the stored image
            assert np.array_equal(qi["image"][k, 0].numpy(), png.astype(np.float32) / 65535.0)
            g = Geometry.load(built / f"views/{i:06d}/pose.json")
            assert it["pose"][k].tolist() == pytest.approx([g.primary, g.secondary, g.inplane, *g.isocenter])
            assert it["distances"][k].tolist() == pytest.approx([g.sid, g.sdd])
            np.testing.assert_array_equal(it["matrix"][k, :3].numpy(), g.matrix((32, 32, 32), (1.0, 1.0, 1.0)))
            pts = json.loads((built / f"views/{i:06d}/landmarks.json").read_text())["points"]
            np.testing.assert_allclose(it["landmarks"][k].numpy(), np.array(pts, np.float32), atol=1e-5)
            # the integral is -log of the image (the projector's own pair)
            np.testing.assert_allclose(np.exp(-it["integral"][k, 0].numpy()), t, rtol=1e-6)


@pytest.mark.parametrize("model", ["lut", "physics"])
def test_other_models_give_the_recipes_views(tmp_path, model):
    root = _build(tmp_path, model, n=3, seed=2)
    ds = OnlineCarm([CT], 2, length=3, batch=3, model=model, detector_shape=(SIZE, SIZE))
    (it,) = list(ds)
    for k in range(3):
        assert np.array_equal(transmission_u16(it["image"][k, 0].numpy().astype(np.float64)), _png(root, k))


@pytest.fixture
def recorded(monkeypatch):
    """Every Warp array handed to torch by ``wp.to_torch`` and NumPy array by ``torch.from_numpy``: (address, tensor)."""
    import warp as wp

    seen = []
    to_torch, from_numpy = wp.to_torch, torch.from_numpy

    def rec_wp(a, *args, **kw):
        t = to_torch(a, *args, **kw)
        seen.append(("warp", a.ptr, t))
        return t

    def rec_np(a):
        t = from_numpy(a)
        seen.append(("numpy", a.__array_interface__["data"][0], t))
        return t

    monkeypatch.setattr(wp, "to_torch", rec_wp)
    monkeypatch.setattr(torch, "from_numpy", rec_np)
    return seen


def test_tensors_are_the_renderers_output_buffers(recorded, backend_device):
    backend, device = backend_device
    ds = _online(batch=2, backend=backend, device=device)
    proj = ds.projector(0)  # built before recording
    got = []
    sweep = proj.sweep

    def rec_sweep(geoms, **kw):
        out = sweep(geoms, **kw)
        got.append(out)
        return out

    proj.sweep = rec_sweep
    recorded.clear()
    it = next(iter(ds))
    kind = "warp" if backend == "warp" else "numpy"
    # the kernel's output array: the integral tensor's storage starts at its address
    bufs = [addr for k, addr, t in recorded if k == kind and t.numel() == 2 * SIZE * SIZE]
    assert it["integral"].data_ptr() in bufs
    assert it["integral"].untyped_storage().data_ptr() == it["integral"].data_ptr()
    # the image is the render's own tensor, viewed (V, 1, H, W)
    assert it["image"].data_ptr() == got[-1].image.data_ptr()
    assert it["image"].shape == (2, 1, SIZE, SIZE)
    assert it["image"].device == it["integral"].device == torch.device(device)


def test_workers_and_epochs_replay(built):
    ds = _online(batch=2, workers=2)
    ds.set_epoch(1)
    main_proc = list(ds)
    assert [b["index"].tolist() for b in main_proc] == [[5, 6], [7, 8], [9]]
    loaded = list(DataLoader(ds, batch_size=None, num_workers=2))
    assert [b["index"].tolist() for b in loaded] == [[5, 6], [7, 8], [9]]
    for a, b in zip(main_proc, loaded):
        for key in a:
            assert torch.equal(a[key], b[key]), key
    # epoch 1 of length 5 is the views 5..9 of the seed: epoch 0 of a longer stream
    longer = _online(length=10, batch=5)
    assert torch.equal(list(longer)[1]["image"], torch.cat([b["image"] for b in main_proc]))
    # single items: worker w takes views w, w + 2, ...
    single = _online(workers=2)
    order = [int(x["index"]) for x in DataLoader(single, batch_size=None, num_workers=2)]
    assert sorted(order) == list(range(5)) and order[:2] == [0, 1]


def test_more_workers_than_checked_is_refused():
    ds = _online(workers=1)
    with pytest.raises(Exception, match="make it with workers=2"):
        list(DataLoader(ds, batch_size=None, num_workers=2))


def test_memory_checked_before_workers_start(monkeypatch):
    monkeypatch.setenv("SYNXRAY_MEMORY_LIMIT", "1e6")
    _online(workers=1)  # 32^3 voxels fit in 1 MB
    with pytest.raises(ValueError, match=r"resident projectors in 4 worker\(s\) needs about .* fewer workers"):
        _online(workers=4)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"primary": (10, -10)}, "primary has min 10 > max -10"),
        ({"length": 0}, "length must be an integer >= 1"),
        ({"batch": 0}, "batch must be an integer >= 1"),
        ({"model": "xray"}, "unknown model"),
    ],
)
def test_bad_options_one_line(kw, match):
    with pytest.raises(ValueError, match=match):
        _online(**kw)


def test_sr_train_from_online_views(tmp_path):
    """``sr train data.source=online``: a TTSR-FD run on fresh C-arm views of a small phantom, losses finite,
    and each epoch's pairs are new views (the HR of epoch 1 is not one of epoch 0's)."""
    from synxray.sr.config import load_config
    from synxray.sr.data import build_datasets

    cfg = tmp_path / "online.yaml"
    cfg.write_text(f"""name: OnlineTTSR
device: cpu
network: {{type: TTSR, n_feats: 8, n_res_blocks: [1, 1, 1, 1]}}
losses: [{{type: L1Loss, weight: 1.0}}, {{type: FDLoss, weight: 0.01}}]
data: {{source: online, volume_size: 32, image_size: 32, n_train: 4, n_val: 1, crop: 16, cache_dir: null}}
train: {{epochs: 2, batch_size: 2, log_every: 1, progress: false, threads: 1, out_dir: {tmp_path / "run"}}}
""")
    assert main(["sr", "train", str(cfg)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    train = [r for r in rows if r.get("kind") == "train"]
    assert len(train) == 4 and all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in train)
    assert any(r.get("kind") == "val" and np.isfinite(r["val_psnr"]) for r in rows)
    ds = build_datasets(load_config(cfg)["data"])["train"]
    a = ds[0]["HR"]
    ds.set_epoch(1)
    assert not any(torch.equal(a, ds[i]["HR"]) for i in range(len(ds)))
    # the pair is views 0 and 1 of the seed, as uint8, cropped with the same box
    views = OnlineCarm(["phantom:32"], 0, length=2, batch=2, detector_shape=(32, 32)).render([0, 1])["image"]
    ds.set_epoch(0)
    hr8 = np.rint(np.clip(views[0, 0].numpy().astype(np.float64), 0, 1) * 255).astype(np.uint8)
    rng = np.random.default_rng((0, 0, 0))  # PairDataset's draws: the box, then flip and transpose
    y, x = int(rng.integers(0, 17)), int(rng.integers(0, 17))
    flip, rot = rng.integers(2, size=2)
    want = hr8[y : y + 16, x : x + 16]
    want = want[:, ::-1] if flip else want
    want = want.T if rot else want
    assert torch.equal(ds[0]["HR"][0], torch.from_numpy(np.ascontiguousarray(want).astype(np.float32) / 255.0))


def test_physics_noise_and_needle_as_the_recipe(tmp_path):
    """Physics with noise (the recipe's per-view noise seed) and a needle drawn in: the recipe's float images."""
    from synxray.datasets import build, plan_carm

    needle = {"hub": [2.0, 16.0, 16.0], "tip": [20.0, 16.0, 16.0], "radius": 1.0, "mu": 0.5, "tip_length": 2.0}
    kw = dict(detector_shape=(16, 16), model="physics", physics={"energy_kev": 60.0, "noise": True}, needle=needle)
    out = tmp_path / "ds"
    build(plan_carm([CT], 3, 9, image_format="npy", block=3, **kw), out, progress=False)
    ds = OnlineCarm([CT], 9, length=3, batch=3, image_format="npy", quantize=True, **kw)
    (it,) = list(ds)
    for k in range(3):
        stored = np.load(out / f"views/{k:06d}/image.npy")
        assert np.array_equal(it["image"][k, 0].numpy(), stored)
    assert not np.array_equal(it["image"][0, 0].numpy(), it["image"][1, 0].numpy())


def test_labels_are_refused_online():
    with pytest.raises(ValueError, match="not label masks"):
        _online(labels="labels.nii.gz")

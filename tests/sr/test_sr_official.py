"""Issue 25: data seeds that vary with the run seed, a test-angle rule and a second CT, the official
texture normalisation (fold / 9) and critic head (flatten, 512 (s/32)^2 -> 1024 -> 1), and pre-issue-25
checkpoints.  References are written here from the formulas, not by calling the code under test."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import synxray.sr.multiseed as ms
from synxray.sr.archs import TTSR, Discriminator, build_network, search_transfer, transfer
from synxray.sr.config import load_config, stored_config, validate
from synxray.sr.data import build_datasets, render_views, synxray_s, view_distance

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------- 1. data seed follows the run seed


def _arm(path, name="Tiny", extra=""):
    path.write_text(f"""name: {name}
device: cpu
network: {{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}}
losses: [{{type: L1Loss}}]
data: {{source: phantom, volume_size: 32, n_train: 3, n_val: 1, n_test: 2, crop: 16, crops_per_pair: 2,
        kernels: [pil_bicubic, pil_nearest], cache_dir: null{extra}}}
train: {{epochs: 1, max_steps: 1, batch_size: 2, progress: false, val_progress: false, threads: 1}}
""")
    return path


def _train_samples(run):
    """Crop boxes and per-sample kernels (epoch 0) rebuilt from a finished run's stored config.json."""
    ds = build_datasets(json.loads((run / "config.json").read_text())["data"], splits=("train",))["train"]
    return ds.boxes, [ds[i]["kernel"] for i in range(len(ds))]


def test_campaign_data_seed_follows_the_run_seed_unless_fixed(tmp_path):
    cfg = [_arm(tmp_path / "a.yaml")]
    ms.run_campaign(cfg, [0, 1], tmp_path / "run", kernels=("pil_bicubic",))
    ms.run_campaign(cfg, [0, 1], tmp_path / "fixed", kernels=("pil_bicubic",), data_seed="fixed")
    seeds = {
        m: [json.loads((tmp_path / m / "Tiny" / f"seed{s}" / "seeds.json").read_text()) for s in (0, 1)]
        for m in ("run", "fixed")
    }
    assert [(d["seed"], d["data_sample_seed"], d["data_split_seed"]) for d in seeds["run"]] == [(0, 0, 0), (1, 1, 0)]
    assert [(d["seed"], d["data_sample_seed"], d["data_split_seed"]) for d in seeds["fixed"]] == [(0, 0, 0), (1, 0, 0)]
    stored = json.loads((tmp_path / "run" / "Tiny" / "seed1" / "config.json").read_text())
    assert stored["seed"] == 1 and stored["data"]["sample_seed"] == 1 and stored["data"]["seed"] == 0
    (b0, k0), (b1, k1) = (_train_samples(tmp_path / "run" / "Tiny" / f"seed{s}") for s in (0, 1))
    assert b0 != b1  # other crop boxes ...
    (f0, g0), (f1, g1) = (_train_samples(tmp_path / "fixed" / "Tiny" / f"seed{s}") for s in (0, 1))
    assert (f0, g0) == (f1, g1) == (b0, k0)  # ... fixed: the same boxes and kernels for every seed (the old campaigns)
    # the split (hence the test images, paired across seeds) is the same in both modes
    for m in ("run", "fixed"):
        rows = [(tmp_path / m / "Tiny" / f"seed{s}" / "eval_per_image.csv").read_text().splitlines() for s in (0, 1)]
        assert [r.split(",")[3] for r in rows[0]] == [r.split(",")[3] for r in rows[1]]  # bicubic PSNR per image
    assert "Data sample seed = run seed" in (tmp_path / "run" / "stats.md").read_text()
    # a finished fixed-seed run is not silently counted in a run-seed campaign
    with pytest.raises(ValueError, match=r"seed1 is a finished run .*data.sample_seed=0 \(this config: 1\)"):
        ms.run_campaign(cfg, [0, 1], tmp_path / "fixed", kernels=("pil_bicubic",))


def test_cli_rejects_an_unknown_data_seed_mode(capsys):
    with pytest.raises(SystemExit) as e:
        ms.main(["--data-seed", "both", "x.yaml"])
    assert e.value.code == 2 and "--data-seed" in capsys.readouterr().err


# ---------------------------------------------------------------- 2. test-angle rule, a second CT


def _axis(tx, ty):
    """Ray direction of the projector's M = Rx(tx) Ry(ty): M^T e_z, multiplied out here by numpy."""
    a, b = math.radians(tx), math.radians(ty)
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    return (rx @ ry).T @ np.array([0.0, 0.0, 1.0])


def _line_angle(p, q):
    c = abs(float(_axis(*p) @ _axis(*q)))
    return math.degrees(math.acos(min(1.0, c)))


def test_view_distance_is_the_angle_between_projection_axes():
    pairs = [
        ((0, 0), (0, 4)),
        ((100, 0), (96, 0)),
        ((0, 0), (180, 0)),
        ((0, 0), (90, 0)),
        ((90, 10), (90, 70)),
        ((37.5, -120.0), (-61.0, 33.0)),
        ((160, 20), (-20, -24)),
    ]
    got = view_distance([p for p, _ in pairs], [q for _, q in pairs]).diagonal()
    want = [_line_angle(p, q) for p, q in pairs]
    np.testing.assert_allclose(got, want, atol=1e-9)
    # known values: 4 degrees; a mirror (180 about x) and tx = 90 (the axis is y whatever ty) are the same view
    np.testing.assert_allclose(got[:5], [4, 4, 0, 90, 0], atol=1e-6)


def test_mirror_view_is_the_mirrored_image():
    """Why a view 180 degrees away counts as distance 0: the parallel projection along -d is the flip of that along d."""
    import synxray

    a, b = render_views(synxray.head_phantom(32), [(0.0, 0.0), (180.0, 0.0)])
    assert (
        np.abs(a.astype(int) - b[:, ::-1].astype(int)).max() <= 1 and np.abs(a.astype(int) - b.astype(int)).max() > 20
    )


def test_test_views_keep_the_minimum_angle_from_every_training_view():
    kw = dict(n_train=60, n_val=4, n_test=12, seed=0)  # the CPU experiment's split sizes
    s = synxray_s("phantom", 16, None, **kw)
    seen = s["train"][2] + s["ref_angles"]["train"] + s["val"][2] + s["ref_angles"]["val"]
    d = np.array([[_line_angle(t, v) for v in seen] for t in s["test"][2]])
    assert d.shape == (12, 128) and d.min() >= 10.0
    old = synxray_s("phantom", 16, None, min_test_angle=0, **kw)  # the rule is what makes the difference
    d_old = np.array([[_line_angle(t, v) for v in seen] for t in old["test"][2]])
    assert d_old.min() < 5.0
    for split in ("train", "val"):  # training never depends on the rule
        assert s[split][2] == old[split][2] and np.array_equal(s[split][1], old[split][1])
    with pytest.raises(ValueError, match=r"only 0 test-grid angles lie 10 degrees or more .*\(data.test_source\)"):
        synxray_s("phantom", 16, None, n_train=400, n_val=10, n_test=40, seed=0)


def test_config_defaults_and_checks():
    cfg = validate({})
    assert cfg["data"]["min_test_angle"] == 10.0 and cfg["data"]["sample_seed"] is None
    with pytest.raises(ValueError, match="'data.min_test_angle'"):
        validate({"data": {"min_test_angle": 120}})
    with pytest.raises(ValueError, match="'data.test_source'"):
        validate({"data": {"test_source": "/no/such/ct.nii"}})


def _second_ct(path):
    """A CT the project never trains on: a uint8 .npy volume of two ellipsoids and a bar (gray values)."""
    z, y, x = np.mgrid[-1:1:32j, -1:1:32j, -1:1:32j]
    vol = np.zeros((32, 32, 32), np.uint8)
    vol[(x / 0.8) ** 2 + (y / 0.6) ** 2 + (z / 0.9) ** 2 < 1] = 90
    vol[((x - 0.2) / 0.3) ** 2 + ((y + 0.1) / 0.2) ** 2 + (z / 0.5) ** 2 < 1] = 220
    vol[(np.abs(x + 0.4) < 0.1) & (np.abs(z) < 0.7)] = 160
    np.save(path, vol)
    return vol


def test_second_ct_renders_the_test_views_from_the_other_volume(tmp_path):
    import synxray

    vol = _second_ct(tmp_path / "other.npy")
    kw = dict(n_train=3, n_val=1, n_test=2, seed=0)
    s = synxray_s("phantom", 32, None, test_source=str(tmp_path / "other.npy"), **kw)
    base = synxray_s("phantom", 32, None, **kw)
    ang, refs = s["test"][2], s["ref_angles"]["test"]
    assert ang == base["test"][2] and s["source"] == "phantom" and s["test_source"].endswith("other.npy")
    want = render_views(vol, list(ang) + refs)
    np.testing.assert_array_equal(s["test"][0], want[:2])
    np.testing.assert_array_equal(s["test"][1], want[2:])
    assert not np.array_equal(s["test"][0], render_views(synxray.head_phantom(32), ang))
    np.testing.assert_array_equal(s["train"][0], base["train"][0])  # training views: the phantom's, unchanged
    with pytest.raises(ValueError, match="resolves to the training CT"):
        synxray_s("phantom", 32, None, test_source="phantom", **kw)


def test_campaign_evaluates_on_the_second_ct(tmp_path):
    _second_ct(tmp_path / "other.npy")
    out = tmp_path / "ms"
    ms.run_campaign(
        [_arm(tmp_path / "a.yaml")], [0], out, kernels=("pil_bicubic",), test_source=str(tmp_path / "other.npy")
    )
    same = (out / "Tiny" / "seed0" / "eval_per_image.csv").read_text().splitlines()
    other = (out / "Tiny" / "seed0" / "eval_per_image_other.csv").read_text().splitlines()
    assert len(same) == len(other) == 1 + 2 and same[1:] != other[1:]
    assert "a CT training never saw" in (out / "stats_other.md").read_text() and (out / "stats.md").is_file()


# ---------------------------------------------------------------- 3. texture normalisation


def _official_transfer(v, index, q_hw, f):
    """The official SearchTransfer at one level, from its formula: unfold V (3f x 3f, stride f, pad f),
    gather the matched patches, fold, divide by the constant 9."""
    k, s, p = 3 * f, f, f
    vu = F.unfold(v, kernel_size=k, padding=p, stride=s)
    t = vu.gather(2, index.view(index.shape[0], 1, -1).expand(-1, vu.shape[1], -1))
    return F.fold(t, output_size=(q_hw[0] * f, q_hw[1] * f), kernel_size=k, padding=p, stride=s) / (3.0 * 3.0)


@pytest.mark.parametrize("level,f", [(3, 1), (2, 2), (1, 4)])
def test_texture_transfer_default_is_the_official_fold_over_9(level, f):
    g = torch.Generator().manual_seed(level)
    q_hw, r_hw = (12, 12), (7, 9)
    v = torch.randn(2, 5, r_hw[0] * f, r_hw[1] * f, generator=g, dtype=torch.float64)
    idx = torch.randint(0, r_hw[0] * r_hw[1], (2, q_hw[0] * q_hw[1]), generator=g)
    want = _official_transfer(v, idx, q_hw, f)
    for dense in (True, False):
        torch.testing.assert_close(transfer(v, idx, q_hw, r_hw, level, dense=dense), want, rtol=1e-12, atol=1e-12)
    ratio = want / transfer(v, idx, q_hw, r_hw, level, dense=True, norm="overlap")
    c = ratio[..., :f, :f]  # the corner LR position: 2 x 2 overlapping patches of 9
    torch.testing.assert_close(c, torch.full_like(c, 4 / 9), rtol=1e-12, atol=1e-12)
    e = ratio[..., :f, 3 * f : 4 * f]  # an edge position: 2 x 3 patches
    torch.testing.assert_close(e, torch.full_like(e, 6 / 9), rtol=1e-12, atol=1e-12)
    i = ratio[..., f:-f, f:-f]  # interior: 9 patches, the two forms agree
    torch.testing.assert_close(i, torch.ones_like(i), rtol=1e-12, atol=1e-12)
    # 31% of a 12 x 12 LR map lies within one patch of the border (12^2 - 10^2 of 144 positions)
    damped = (ratio[0, 0, ::f, ::f] - 1).abs() > 1e-9
    assert int(damped.sum()) == 144 - 100


def test_ttsr_texture_norm_flag():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(1)
    lr, ref = torch.rand(1, 1, 6, 6, generator=g), torch.rand(1, 1, 32, 32, generator=g)
    lr_sr = F.interpolate(lr, scale_factor=4, mode="bicubic", align_corners=False).clamp(0, 1)
    net = TTSR(n_feats=4, n_res_blocks=(1, 1, 1, 1))
    assert net.texture_norm == "official"
    with torch.no_grad():
        a = net(lr, lr_sr, ref, ref)
        net.texture_norm = "overlap"
        b = net(lr, lr_sr, ref, ref)
    for ta, tb in zip(a["T"], b["T"]):
        f = ta.shape[-1] // 6
        torch.testing.assert_close(ta[..., f:-f, f:-f], tb[..., f:-f, f:-f])
        torch.testing.assert_close(ta[..., 0, 0], tb[..., 0, 0] * 4 / 9)
    with pytest.raises(ValueError, match="texture_norm must be official"):
        TTSR(n_feats=4, n_res_blocks=(1, 1, 1, 1), texture_norm="mean")
    S, T = search_transfer(
        torch.randn(1, 8, 4, 4),
        torch.randn(1, 8, 4, 4),
        (torch.randn(1, 2, 16, 16), torch.randn(1, 2, 8, 8), torch.randn(1, 2, 4, 4)),
        norm="overlap",
    )
    assert T[2].shape == (1, 2, 4, 4)


# ---------------------------------------------------------------- 4. critic head


def _critic_params(s, in_ch=1, nf=32, stages=5):
    """Parameter count of the official discriminator body + flatten head, from the layer list."""
    n, c = 0, in_ch
    for i in range(stages):
        o = min(nf * 2**i, 512)
        n += (c * 9 * o + o) + (o * 9 * o + o)
        c = o
    side = s
    for _ in range(stages):
        side = math.ceil(side / 2)
    flat = c * side * side
    return n + flat * 1024 + 1024 + 1024 + 1, flat


@pytest.mark.parametrize("s", [160, 64, 48])
def test_critic_flatten_head_shapes_and_parameter_count(s):
    d = Discriminator(input_size=s)
    n, flat = _critic_params(s)
    assert sum(p.numel() for p in d.parameters()) == n
    assert d.fc[0].in_features == flat and d.fc[0].out_features == 1024 and d.fc[2].in_features == 1024
    if s % 32 == 0:
        assert flat == 512 * (s // 32) ** 2  # 12800 at the official 160
    assert isinstance(d.fc[1], torch.nn.LeakyReLU) and d.fc[1].negative_slope == 0.2
    with torch.no_grad():
        assert d(torch.zeros(3, 1, s, s)).shape == (3,)
    with pytest.raises(ValueError, match=f"takes {s}x{s} images .*discriminator.input_size"):
        d(torch.zeros(1, 1, s + 32, s + 32))


def test_official_critic_size_and_config_input_size():
    assert _critic_params(160)[1] == 12800
    assert sum(p.numel() for p in Discriminator().parameters()) == 17_820_897
    cfg = load_config(Path(__file__).resolve().parents[2] / "sr" / "configs" / "ttsr.yaml")
    assert cfg["discriminator"]["head"] == "flatten" and cfg["discriminator"]["input_size"] == 160
    small = validate({"data": {"crop": 48}})["discriminator"]  # the flatten size follows the declared crop
    assert small["input_size"] == 48 and build_network(small).fc[0].in_features == 512 * 2 * 2


def _old_critic_forward(d, x):
    """This project's critic before issue 25: global average pool, 512 -> 256 -> 1."""
    return d.fc(d.body(x).mean(dim=(2, 3))).squeeze(1)


def test_old_critic_checkpoints_refused_in_one_line_or_loaded_with_head_avgpool():
    torch.manual_seed(0)
    old = Discriminator(head="avgpool")
    assert tuple(old.fc[0].weight.shape) == (256, 512)
    sd = {k: v.clone() for k, v in old.state_dict().items()}
    with pytest.raises(
        ValueError, match=r"^the saved critic has the avgpool head .*set discriminator.head=avgpool"
    ) as e:
        Discriminator().load_state_dict(sd)
    assert "\n" not in str(e.value)
    back = Discriminator(head="avgpool", input_size=999)  # any size: the pooled head has no flatten size
    back.load_state_dict(sd)
    x = torch.rand(2, 1, 48, 48) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(back(x), _old_critic_forward(old, x))


# ---------------------------------------------------------------- pre-issue-25 checkpoints (texture norm)


def _tiny_cfg(out, **data):
    return validate(
        {
            "name": "old",
            "seed": 0,
            "device": "cpu",
            "network": {"type": "TTSR", "n_feats": 4, "n_res_blocks": [1, 1, 1, 1]},
            "data": {
                "source": "phantom",
                "volume_size": 32,
                "n_train": 3,
                "n_val": 1,
                "n_test": 2,
                "crop": 16,
                "crops_per_pair": 1,
                "cache_dir": None,
                **data,
            },
            "train": {
                "epochs": 5,
                "max_steps": 2,
                "batch_size": 2,
                "progress": False,
                "val_progress": False,
                "out_dir": str(out),
            },
        }
    )


def _strip_issue25_keys(path):
    """Rewrite a checkpoint's config as a pre-issue-25 one (no texture_norm / test-angle / sample-seed keys)."""
    from synxray.sr.train import load_checkpoint, save_checkpoint

    ck = load_checkpoint(path)
    for sect, key in (
        ("network", "texture_norm"),
        ("discriminator", "head"),
        ("discriminator", "input_size"),
        ("data", "min_test_angle"),
        ("data", "sample_seed"),
        ("data", "test_source"),
    ):
        ck["config"][sect].pop(key, None)
    save_checkpoint(path, ck)


def test_pre_issue25_checkpoints_load_with_the_forms_they_were_trained_with(tmp_path):
    from synxray.sr.evaluate import load_model
    from synxray.sr.train import train

    train(_tiny_cfg(tmp_path / "r"))
    _strip_issue25_keys(tmp_path / "r" / "best.pt")
    _strip_issue25_keys(tmp_path / "r" / "last.pt")
    net, cfg = load_model(tmp_path / "r" / "best.pt")
    assert net.texture_norm == "overlap" and cfg["data"]["min_test_angle"] == 0.0
    assert stored_config(cfg) == cfg  # idempotent; a config that names the keys is unchanged
    # resuming an old last.pt with today's defaults would switch the normalisation silently: refused in one line
    today = _tiny_cfg(tmp_path / "r", min_test_angle=0)
    today["train"]["resume"] = "auto"
    with pytest.raises(
        ValueError, match=r"last.pt: it was trained with network.texture_norm='overlap' \(this config: 'official'\)"
    ):
        train(today)
    resumed = _tiny_cfg(tmp_path / "r", min_test_angle=0)
    resumed["network"]["texture_norm"] = "overlap"
    resumed["train"] |= {"resume": "auto", "max_steps": 3}
    assert train(resumed)["step"] == 3

"""Training: overfitting one batch, bit-identical resume, warm-up, atomic checkpoints, logs and plot."""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import synxray.sr.train as train_mod
from synxray.sr.archs import build_network
from synxray.sr.config import validate
from synxray.sr.data import PairDataset
from synxray.sr.train import Trainer, load_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _views(n, size=32, seed=0):
    """Smooth random uint8 images (no projector needed)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = torch.from_numpy(rng.random((1, 1, size // 4, size // 4))).float()
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False)[0, 0].numpy()
        x = x + 0.05 * rng.standard_normal((size, size))
        out.append(np.clip(x * 255, 0, 255).astype(np.uint8))
    return out


def _cfg(tmp_path, **train):
    return validate(
        {
            "name": "tiny",
            "seed": 3,
            "device": "cpu",
            "network": {"type": "TTSR", "n_feats": 8, "n_res_blocks": [1, 1, 1, 1]},
            "losses": [
                {"type": "L1Loss", "weight": 1.0},
                {"type": "FDLoss", "weight": 1e-2},
                {"type": "AdversarialLoss", "weight": 1e-3},
                {"type": "PerceptualLoss", "weight": 1e-2, "layer": "relu1_2"},
                {"type": "TransferalPerceptualLoss", "weight": 1e-2},
                {"type": "DualLoss", "weight": 1e-3, "n_feats": 4},
            ],
            "discriminator": {
                "type": "Discriminator",
                "n_feats": 4,
                "n_stages": 2,
                "input_size": 16,
            },  # the crop of _sets()
            "train": {
                "epochs": 3,
                "batch_size": 2,
                "warmup_epochs": 1,
                "log_every": 1,
                "progress": False,
                "out_dir": str(tmp_path),
                **train,
            },
        }
    )


def _sets(seed=0):
    v = _views(4, 32, seed)
    return {
        "train": PairDataset(
            v[:3],
            v[1:4],
            crop=16,
            crops_per_pair=2,
            kernels=("pil_bicubic", "pil_nearest", "pil_bilinear"),
            augment=True,
            seed=5,
        ),
        "val": PairDataset(v[3:], v[:1]),
    }


def test_overfits_one_fixed_batch():
    """80 Adam steps (lr 3e-3) on one fixed 16x16 batch: the L1 loss falls by more than 3x (measured 3.4x with the
    official fold / 9 texture normalisation, 9.8x with the overlap average: at 4 x 4 LR 12 of 16 positions are border)."""
    torch.manual_seed(0)
    net = build_network({"type": "TTSR", "n_feats": 8, "n_res_blocks": [1, 1, 1, 1]})
    ds = PairDataset(_views(2, 16), _views(2, 16, seed=1))
    b = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ("LR", "LR_sr", "HR", "Ref", "Ref_sr")}
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        loss = F.l1_loss(net(b["LR"], b["LR_sr"], b["Ref"], b["Ref_sr"])["sr"], b["HR"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = losses[0], float(np.mean(losses[-10:]))
    assert first / last > 3.0, f"loss fell only {first / last:.1f}x ({first:.4f} -> {last:.4f})"


def test_resume_repeats_the_uninterrupted_losses_exactly(tmp_path):
    full = Trainer(_cfg(tmp_path / "full", max_steps=7), _sets())
    full.fit()
    part = Trainer(_cfg(tmp_path / "part", max_steps=4), _sets())  # stops mid-epoch 2 (3 steps per epoch)
    part.fit()
    ck = load_checkpoint(tmp_path / "part" / "last.pt")
    assert (ck["epoch"], ck["batch"], ck["step"]) == (1, 1, 4)
    assert set(ck["rng"]) >= {"torch", "numpy", "python"} and ck["opt_g"] and ck["opt_d"] and ck["aux"]
    resumed = Trainer(_cfg(tmp_path / "part", max_steps=7, resume="auto"), _sets())
    resumed.fit()
    assert [s for s, _ in resumed.step_losses] == [5, 6, 7]
    assert resumed.step_losses == full.step_losses[4:]  # exact float equality
    assert part.step_losses == full.step_losses[:4]
    a, b = full.net.state_dict(), resumed.net.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(l) for l in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == list(range(1, 8))
    assert not list((tmp_path / "part").glob("*.part*"))
    # per-image validation rows: the same as the uninterrupted run's, and their means are the logged val PSNR
    import csv

    per = [list(csv.DictReader(open(tmp_path / d / "val_per_image.csv"))) for d in ("full", "part")]
    key = lambda r: (r["epoch"], r["step"], r["index"], r["psnr"])  # noqa: E731
    # (the interrupted run also validated where it stopped, at step 4: max_steps ends with a validation)
    assert [key(r) for r in per[1] if int(r["step"]) > 4] == [key(r) for r in per[0] if int(r["step"]) > 4] != []
    for v in (r for r in rows if r["kind"] == "val"):
        vals = [float(r["psnr"]) for r in per[1] if int(r["step"]) == v["step"]]
        assert np.mean(vals) == pytest.approx(v["val_psnr"], abs=1e-4)


def test_warmup_uses_reconstruction_losses_only(tmp_path):
    tr = Trainer(_cfg(tmp_path, max_steps=4), _sets())
    tr.fit()
    rows = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    assert set(train[0]) >= {"L1Loss", "FDLoss", "DualLoss"}
    assert "AdversarialLoss" not in train[0] and "PerceptualLoss" not in train[0] and "critic" not in train[0]
    assert {"AdversarialLoss", "PerceptualLoss", "TransferalPerceptualLoss", "critic"} <= set(train[3])
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = (tmp_path / "log.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["kind", "epoch", "step", "time_s", "cpu_s", "loss"]


def test_best_checkpoint_tracks_validation_psnr(tmp_path):
    tr = Trainer(_cfg(tmp_path, max_steps=9, epochs=3), _sets())
    tr.fit()
    rows = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines() if '"val"' in l]
    best = max(rows, key=lambda r: r["val_psnr"])
    ck = load_checkpoint(tmp_path / "best.pt")
    assert ck["best"]["psnr"] == pytest.approx(best["val_psnr"]) and ck["step"] == best["step"]


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    tr = Trainer(_cfg(tmp_path, max_steps=1), _sets())
    tr.fit()
    before = (tmp_path / "last.pt").read_bytes()

    def broken_save(obj, f, *a, **k):
        f.write(b"half")  # a torn write into the temporary file
        raise OSError("disk full")

    monkeypatch.setattr(train_mod.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        tr._save()
    assert (tmp_path / "last.pt").read_bytes() == before
    assert not list(tmp_path.glob("*.part*")) and not list(tmp_path.glob(".*"))


def test_bicubic_needs_no_training(tmp_path):
    cfg = _cfg(tmp_path)
    cfg["network"] = {"type": "Bicubic"}
    cfg["losses"] = [{"type": "L1Loss", "weight": 1.0}]
    s = Trainer(cfg, _sets()).fit()
    assert s["step"] == 0 and np.isfinite(s["best_val_psnr"])


class _RunsCode:
    """Unpickling this calls os.makedirs(marker): the kind of object a crafted .pt carries."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return os.makedirs, (self.marker,)


def test_checkpoint_with_a_code_running_object_is_refused(tmp_path):
    tr = Trainer(_cfg(tmp_path / "run", max_steps=1), _sets())
    tr.fit()
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # our own files are plain data
    assert isinstance(ck["rng"]["torch"], torch.Tensor) and isinstance(ck["rng"]["python"], list)
    marker = tmp_path / "code_ran"
    ck["extra"] = _RunsCode(marker)
    bad = tmp_path / "bad.pt"
    torch.save(ck, bad)
    with pytest.raises(ValueError, match="refused"):
        load_checkpoint(bad)
    assert not marker.exists()
    with pytest.raises(ValueError, match="refused"):
        Trainer(_cfg(tmp_path / "run2", resume=str(bad)), _sets())
    assert not marker.exists()
    torch.load(bad, weights_only=False)  # the object really runs code when fully unpickled
    assert marker.is_dir()


def test_log_rewrite_on_resume_is_atomic(tmp_path, monkeypatch):
    import synxray._shared.atomic as atomic

    Trainer(_cfg(tmp_path, max_steps=4), _sets()).fit()
    before = {n: (tmp_path / n).read_bytes() for n in ("log.jsonl", "log.csv")}
    with open(tmp_path / "log.jsonl", "a") as f:
        f.write('{"kind": "train", "step": 9, "tor')  # a row torn by a crash
    torn = (tmp_path / "log.jsonl").read_bytes()

    def no_rename(*a, **k):
        raise OSError("killed before the rename")

    monkeypatch.setattr(atomic.os, "replace", no_rename)
    with pytest.raises(OSError, match="killed"):
        Trainer(_cfg(tmp_path, max_steps=5, resume="auto"), _sets())
    assert (tmp_path / "log.jsonl").read_bytes() == torn and (tmp_path / "log.csv").read_bytes() == before["log.csv"]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(atomic.TMP_SUFFIX)]
    monkeypatch.undo()
    Trainer(_cfg(tmp_path, max_steps=5, resume="auto"), _sets())  # the torn row is dropped, the rest kept
    assert (tmp_path / "log.jsonl").read_bytes() == before["log.jsonl"]
    assert (tmp_path / "log.csv").read_bytes() == before["log.csv"]
    assert json.loads((tmp_path / "config.json").read_text())["train"]["max_steps"] == 4


def test_two_time_slices_equal_one_uninterrupted_run(tmp_path):
    from synxray.sr.slices import run_slices

    full = Trainer(_cfg(tmp_path / "full", max_steps=7), _sets())
    full.fit()
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text("name: tiny\n")

    sliced = []

    def runner(config, overrides):  # in-process slices (the default runs each in a new process)
        from synxray.sr.config import apply_overrides

        cfg = validate(apply_overrides(_cfg(tmp_path / "sliced", max_steps=7), overrides))
        if len(sliced) == 0:
            cfg["train"]["time_limit_s"] = 0.0  # the first slice ends after its first step
        tr = Trainer(cfg, _sets())
        s = tr.fit()
        sliced.append((tr.step_losses, s))
        return s

    summary = run_slices(
        cfg_file, [f"train.out_dir={tmp_path / 'sliced'}"], slice_s=3600, max_mb=60, runner=runner, log=lambda m: None
    )
    assert len(sliced) == 2 and sliced[0][1]["step"] == 1 and not sliced[0][1]["finished"] and summary["finished"]
    assert sliced[0][0] + sliced[1][0] == full.step_losses  # exact float equality, step by step
    a = full.net.state_dict()
    b = load_checkpoint(tmp_path / "sliced" / "last.pt")["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = lambda d: [l for l in (d / "log.jsonl").read_text().splitlines()]  # noqa: E731
    strip = lambda r: {k: v for k, v in json.loads(r).items() if k not in ("time_s", "cpu_s")}  # noqa: E731
    assert [strip(r) for r in rows(tmp_path / "sliced")] == [strip(r) for r in rows(tmp_path / "full")]
    best = load_checkpoint(tmp_path / "sliced" / "best.pt")
    assert "opt_g" not in best and "critic" not in best  # weights only: nothing stored twice
    with pytest.raises(ValueError, match="weights only"):
        Trainer(_cfg(tmp_path / "other", resume=str(tmp_path / "sliced" / "best.pt")), _sets())
    with pytest.raises(ValueError, match="above --max-mb"):
        run_slices(cfg_file, [f"train.out_dir={tmp_path / 'sliced'}"], max_mb=1e-3, runner=runner, log=lambda m: None)


def test_checkpoint_size_estimate_matches_a_real_last_pt(tmp_path):
    import yaml

    from synxray.sr.slices import checkpoint_mb

    cfg = _cfg(tmp_path / "run", max_steps=1, warmup_epochs=0)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    Trainer(cfg, _sets()).fit()
    real = (tmp_path / "run" / "last.pt").stat().st_size / 1e6
    est = checkpoint_mb(tmp_path / "c.yaml")
    assert est["last_pt_mb"] == pytest.approx(real, rel=0.02)


def test_best_fp16_weights_load_for_evaluation(tmp_path):
    from synxray.sr.evaluate import load_model

    tr = Trainer(_cfg(tmp_path, max_steps=3, epochs=1, best_fp16=True), _sets())
    tr.fit()
    ck = load_checkpoint(tmp_path / "best.pt")
    assert all(v.dtype == torch.float16 for v in ck["model"].values() if v.is_floating_point())
    net, _ = load_model(tmp_path / "best.pt")
    s = _sets()["val"][0]
    b = {k: s[k][None] for k in ("LR", "LR_sr", "Ref", "Ref_sr")}
    with torch.no_grad():
        want = tr.net.eval()(b["LR"], b["LR_sr"], b["Ref"], b["Ref_sr"])["sr"]
        got = net(b["LR"], b["LR_sr"], b["Ref"], b["Ref_sr"])["sr"]
    assert (got - want).abs().max() < 2e-2 and not torch.equal(got, want)  # fp16 rounding, nothing more


def test_progress_false_silences_training_and_validation(tmp_path, capsys):
    """``train.progress=false`` alone silences every bar; with progress on, a log (not a terminal)
    gets whole lines for training and validation, never tqdm's ``\\r`` frames."""
    Trainer(_cfg(tmp_path / "quiet", max_steps=3, epochs=1, progress=False), _sets()).fit()
    err = capsys.readouterr().err
    assert "validation" not in err and "sr train" not in err and "\r" not in err, err
    Trainer(_cfg(tmp_path / "shown", max_steps=3, epochs=1, progress=True), _sets()).fit()
    err = capsys.readouterr().err
    assert "\r" not in err, err
    val = [line for line in err.splitlines() if line.startswith("validation (epoch 1): ")]
    assert val and val[-1].startswith("validation (epoch 1): 1/1 imgs (100.0%)"), err
    assert any(line.startswith("sr train epoch 1/1: 3/3 steps") for line in err.splitlines()), err
    # val_progress=false hides only the validation lines
    Trainer(_cfg(tmp_path / "noval", max_steps=3, epochs=1, progress=True, val_progress=False), _sets()).fit()
    err = capsys.readouterr().err
    assert "validation (epoch" not in err and "sr train epoch 1/1" in err, err

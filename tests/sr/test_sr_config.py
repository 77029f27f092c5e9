"""Config validation: unknown keys fail naming the key; overrides; every committed config validates."""

from pathlib import Path

import pytest

from synxray.sr.config import apply_overrides, load_config, validate

pytestmark = pytest.mark.usefixtures("one_torch_thread")


CONFIGS = sorted((Path(__file__).resolve().parents[2] / "sr" / "configs").glob("*.yaml"))


@pytest.mark.parametrize(
    "cfg, key",
    [
        ({"trian": {}}, "'trian'"),
        ({"train": {"lrr": 1e-4}}, "'train.lrr'"),
        ({"data": {"crop_size": 64}}, "'data.crop_size'"),
        ({"network": {"type": "TTSR", "n_feat": 64}}, "'network.n_feat'"),
        ({"losses": [{"type": "L1Loss", "weight": 1}, {"type": "FDLoss", "wieght": 0.01}]}, "'losses[1].wieght'"),
        ({"discriminator": {"type": "Discriminator", "depth": 3}}, "'discriminator.depth'"),
    ],
)
def test_unknown_key_is_named(cfg, key):
    with pytest.raises(ValueError, match="unknown config key " + key.replace("[", r"\[").replace("]", r"\]")):
        validate(cfg)


@pytest.mark.parametrize(
    "cfg, match",
    [
        ({"network": {"type": "SRGAN"}}, "unknown network type 'SRGAN'"),
        ({"losses": [{"type": "L2Loss"}]}, "unknown loss type 'L2Loss'"),
        ({"data": {"kernels": ["lanczos"]}}, "unknown kernel 'lanczos'"),
        ({"train": {"batch_size": 0}}, "train.batch_size"),
        ({"scale": 2}, "only x4"),
        ({"losses": []}, "non-empty list"),
        ({"losses": [{"type": "FDLoss", "weight": "3e-3"}]}, r"losses\[0\].weight' must be a number"),
        ({"losses": [{"type": "FDLoss", "norm": "forward"}]}, "FDLoss norm"),
        ({"train": {"lr_lte": 0}}, "train.lr_lte"),
        ({"train": {"time_limit_s": -1}}, "train.time_limit_s"),
        ({"train": {"checkpoint_precision": "fp8"}}, "train.checkpoint_precision"),
    ],
)
def test_bad_values_rejected(cfg, match):
    with pytest.raises(ValueError, match=match):
        validate(cfg)


def test_defaults_and_overrides():
    cfg = validate(
        apply_overrides(
            {"name": "x", "losses": [{"type": "L1Loss"}, {"type": "FDLoss", "weight": 0.01}]},
            ["train.epochs=3", "losses.1.weight=0.1", "data.kernels=[pil_nearest, cv_cubic]"],
        )
    )
    assert cfg["train"]["epochs"] == 3 and cfg["losses"][1]["weight"] == 0.1
    assert cfg["data"]["kernels"] == ["pil_nearest", "cv_cubic"]
    assert cfg["train"]["lr"] == 1e-4 and cfg["train"]["betas"] == [0.9, 0.999] and cfg["train"]["eps"] == 1e-8
    assert cfg["train"]["batch_size"] == 4 and cfg["train"]["out_dir"].endswith("x")
    with pytest.raises(ValueError, match="key.sub=value"):
        apply_overrides({}, ["epochs"])


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_committed_configs_validate(path):
    cfg = load_config(path)
    assert path.read_text().splitlines()[1].strip().startswith("#   ")  # headed by the command that runs it
    assert cfg["train"]["lr"] == 1e-4 and cfg["train"]["batch_size"] == 4


def test_variants_differ_by_config_only():
    by = {p.stem: load_config(p) for p in CONFIGS}
    losses = {k: [l["type"] for l in v["losses"]] for k, v in by.items()}
    assert "FDLoss" in losses["ttsr_fd"] and "FDLoss" not in losses["ttsr"]
    assert "DualLoss" in losses["ttsrd"] and "DualLoss" in losses["ttsr_dmk"] and "DualLoss" not in losses["ttsr_mk"]
    assert (
        by["ttsr_mk"]["data"]["kernels"]
        == by["ttsr_dmk"]["data"]["kernels"]
        == ["pil_bicubic", "pil_bilinear", "pil_nearest"]
    )
    assert by["ttsrd"]["data"]["kernels"] == ["pil_bicubic"]
    assert {by[k]["network"]["type"] for k in ("ttsr", "ttsr_fd", "ttsrd", "ttsr_mk", "ttsr_dmk")} == {"TTSR"}


def test_missing_or_broken_file(tmp_path):
    with pytest.raises(OSError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        load_config(bad)

"""Hostile configs and checkpoints: YAML bombs, deep nesting, bad override paths, non-finite numbers,
pickled weights files, and checkpoint configs that disagree with their weights or pass the size limits.

Every command-line case runs ``synxray`` in a child process (:mod:`tests.hostile.hostile_child`): exit code 2,
one line naming the problem, no traceback, nothing written, peak RSS under 1 GB within 10 s.
"""

from __future__ import annotations

import pytest
import torch
import yaml

from synxray.sr.config import (
    ARCH_LIMITS,
    MAX_CONFIG_BYTES,
    MAX_YAML_DEPTH,
    apply_overrides,
    check_arch_sizes,
    load_config,
    safe_yaml,
)
from tests.hostile.hostile_child import assert_refused, run_cli, tree

SMALL = "name: x\nnetwork: {type: RCAN, n_feats: 8, n_resgroups: 1, n_resblocks: 1, reduction: 4}\n"


def _alias_bomb(levels=9) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def _train(tmp_path, text: str, *overrides):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    before = tree(tmp_path)
    child = run_cli(["sr", "train", cfg.name, *overrides], cwd=tmp_path)
    return child, before


# ---------------------------------------------------------------------------------------------------------------
# config files
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, needles",
    [
        (_alias_bomb(), ("YAML alias *a0 on line 2", "aliases are not accepted")),
        ("[" * 100_000 + "]" * 100_000, (f"nested more than {MAX_YAML_DEPTH} levels deep",)),
        ("- 1\n- 2\n", ("must be a mapping of sections", "got a list")),
        ("just a scalar\n", ("must be a mapping of sections", "got a str")),
        (SMALL + "base: &b {weight: 1.0}\nlosses: [{<<: *b, type: L1Loss}]\n", ("aliases are not accepted",)),
    ],
    ids=["alias-bomb", "deep", "top-list", "top-scalar", "merge-key"],
)
def test_bad_config_files_are_one_line_and_write_nothing(tmp_path, text, needles):
    child, before = _train(tmp_path, text)
    assert_refused(child, "c.yaml", *needles)
    assert tree(tmp_path) == before


def test_a_config_over_the_size_limit_is_refused_before_it_is_parsed(tmp_path):
    child, before = _train(tmp_path, SMALL + "#" * MAX_CONFIG_BYTES + "\n")
    assert_refused(child, f"over the {MAX_CONFIG_BYTES}-byte limit", "MAX_CONFIG_BYTES")
    assert tree(tmp_path) == before


@pytest.mark.parametrize(
    "override, needles",
    [
        ("losses.99.weight=1", ("override 'losses.99.weight'", "losses has 1 entries", "(0..0)")),
        ("losses.x.weight=1", ("override 'losses.x.weight'", "'x' is not one of its indices")),
        ("train.lr=.inf", ("config key 'train.lr' must be a finite number, got inf",)),
        ("train.lr=.nan", ("config key 'train.lr' must be a finite number, got nan",)),
        ("losses.0.weight=-.inf", ("config key 'losses[0].weight' must be a finite number",)),
        ("train.lr.x=1", ("'train.lr' is a value (0.0001), not a section",)),
        ("train.nope=1", ("unknown config key 'train.nope'", "accepted: epochs")),
        ("train..lr=1", ("empty key part",)),
        ("nope.lr=1", ("unknown config key 'nope'",)),
        ("network.n_resgroups=200000", ("'network.n_resgroups' must be an integer in [0, 256], got 200000",)),
        ("train.max_steps=[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]", ("nested more than",)),
        ("train.lr=&a 1", ()),  # an anchor alone expands nothing: accepted here, refused later only by its value
    ],
)
def test_bad_overrides_are_one_line_and_write_nothing(tmp_path, override, needles):
    child, before = _train(tmp_path, SMALL, override, "train.max_steps=0")
    if not needles:  # the anchor case: valid YAML, a valid lr; the run is stopped by max_steps=0 being invalid
        assert_refused(child, "train.max_steps")
    else:
        assert_refused(child, *needles)
    assert tree(tmp_path) == before


def test_a_pickled_vgg19_weights_file_is_refused_without_running_it(tmp_path):
    class Payload:
        def __reduce__(self):
            return (open, (str(tmp_path / "RAN"), "w"))  # would create a file if unpickled

    torch.save({"features.0.weight": Payload()}, tmp_path / "vgg.pth")  # a zip pickle
    child, before = _train(tmp_path, "name: x\nnetwork: {type: TTSR, n_feats: 8}\n", "network.vgg19_weights=vgg.pth")
    assert_refused(child, "network.vgg19_weights", "vgg.pth is not a state dict of tensors", "UnpicklingError")
    assert tree(tmp_path) == before and not (tmp_path / "RAN").exists()


def test_the_loader_bounds_and_the_schema_walk_in_process(tmp_path):
    assert safe_yaml("a: &x 1\nb: 2\n") == {"a": 1, "b": 2}  # an anchor without an alias is harmless
    with pytest.raises(ValueError, match="aliases are not accepted"):
        safe_yaml("a: &x 1\nb: *x\n")
    assert safe_yaml("[" * MAX_YAML_DEPTH + "]" * MAX_YAML_DEPTH) is not None  # exactly the limit is fine
    with pytest.raises(ValueError, match="nested more than"):
        safe_yaml("[" * (MAX_YAML_DEPTH + 1) + "]" * (MAX_YAML_DEPTH + 1))
    with pytest.raises(yaml.YAMLError):  # tags stay refused by the safe loader underneath
        safe_yaml("!!python/object/apply:os.system ['true']")
    cfg = apply_overrides({"name": "x"}, ["losses.0.weight=2.5", "network.n_feats=16", "data.kernels.0=cv_cubic"])
    assert cfg["losses"] == [{"type": "L1Loss", "weight": 2.5}]  # the default loss list, edited
    assert cfg["network"] == {"type": "TTSR", "n_feats": 16} and cfg["data"]["kernels"] == ["cv_cubic"]
    with pytest.raises(ValueError, match="must be a mapping at the top level"):
        apply_overrides([1, 2], ["train.lr=1"])
    p = tmp_path / "ok.yaml"
    p.write_text(SMALL)
    assert load_config(p, ["train.lr=2.0e-4"])["train"]["lr"] == 2.0e-4


# ---------------------------------------------------------------------------------------------------------------
# architecture limits and checkpoints
# ---------------------------------------------------------------------------------------------------------------
def test_architecture_limits_are_inclusive_and_named():
    lo, hi = ARCH_LIMITS["TTSR"]["n_res_blocks"]
    check_arch_sizes({"type": "TTSR", "n_res_blocks": [hi, lo, hi, lo]}, "network")
    with pytest.raises(ValueError, match=rf"network.n_res_blocks' must be an integer in \[{lo}, {hi}\], got {hi + 1}"):
        check_arch_sizes({"type": "TTSR", "n_res_blocks": [1, hi + 1, 1, 1]}, "network")
    with pytest.raises(ValueError, match="must be 4 block counts"):
        check_arch_sizes({"type": "TTSR", "n_res_blocks": [1, 1]}, "network")
    with pytest.raises(ValueError, match=r"got True"):
        check_arch_sizes({"type": "RCAN", "n_feats": True}, "network")
    with pytest.raises(ValueError, match=r"got 1e\+07"):  # 6 significant digits at most
        check_arch_sizes({"type": "RRDBNet", "n_blocks": 10**7}, "network")


def _ttsr_checkpoint(tmp_path, name, n_res_blocks=(1, 1, 1, 1), config_blocks=None, n_feats=4, config_feats=None):
    from synxray.sr.archs import build_network
    from synxray.sr.train import save_checkpoint

    torch.manual_seed(0)
    net = build_network({"type": "TTSR", "n_feats": n_feats, "n_res_blocks": tuple(n_res_blocks)})
    cfg = {
        "name": "x",
        "network": {
            "type": "TTSR",
            "n_feats": n_feats if config_feats is None else config_feats,
            "n_res_blocks": list(n_res_blocks if config_blocks is None else config_blocks),
        },
    }
    p = tmp_path / name
    save_checkpoint(p, {"model": net.state_dict(), "config": cfg})
    return p


@pytest.fixture()
def lr_png(tmp_path):
    import numpy as np
    from PIL import Image

    p = tmp_path / "lr.png"
    Image.fromarray(np.full((8, 8), 90, np.uint8)).save(p)
    return p


@pytest.mark.parametrize(
    "kw, needles",
    [
        (
            {"config_blocks": (200_000, 1, 1, 1)},
            ("the weights hold [1, 1, 1, 1] residual blocks per stage", "network.n_res_blocks=[200000, 1, 1, 1]"),
        ),
        ({"config_feats": 10**7}, ("weight 'head.0.weight' has shape (4, 3, 3, 3)", "network.n_feats=10000000")),
        ({"n_res_blocks": (257, 0, 0, 0), "n_feats": 1}, ("'network.n_res_blocks' must be an integer in [0, 256]",)),
    ],
    ids=["config-claims-200000-blocks", "config-claims-1e7-features", "weights-past-the-limit"],
)
def test_checkpoint_config_checked_against_weights_before_building(tmp_path, lr_png, kw, needles):
    ck = _ttsr_checkpoint(tmp_path, "c.pt", **kw)
    before = tree(tmp_path)
    child = run_cli(["sr", "infer", "--checkpoint", ck.name, "--lr", lr_png.name, "-o", "sr.png"], cwd=tmp_path)
    assert_refused(child, "c.pt", *needles)
    assert tree(tmp_path) == before


def test_a_matching_checkpoint_still_loads(tmp_path):
    from synxray.sr.evaluate import load_model

    ck = _ttsr_checkpoint(tmp_path, "ok.pt", n_res_blocks=(2, 1, 0, 1))
    net, cfg = load_model(ck)
    assert cfg["network"]["n_res_blocks"] == [2, 1, 0, 1] and len(net.sfe) == 3  # 2 blocks + the closing conv

"""Experiment configs: one YAML file per experiment, validated before any work.

A config has the sections below; every key is checked, so a typo fails at
start-up with the dotted key named (``unknown config key 'train.lrr'``).
``network`` / ``losses[i]`` / ``discriminator`` take a ``type`` from the
registries (:mod:`sr.archs`, :mod:`sr.losses`) and that class's keyword
arguments, checked against its signature.  Command-line overrides are
``dotted.key=value`` with YAML values (``train.epochs=3``, ``data.kernels=[pil_bicubic]``).

Bounds: a config file holds at most :data:`MAX_CONFIG_BYTES` bytes; every YAML text
(the file and each override value) is read with YAML aliases refused and at most
:data:`MAX_YAML_DEPTH` levels of nesting and :data:`MAX_YAML_NODES` values; numbers must
be finite; network sizes stay within :data:`ARCH_LIMITS`.  Each limit is a module
constant (``docs/limits.md`` says how to raise them).
"""

from __future__ import annotations

import copy
import inspect
import math
from pathlib import Path

import yaml

from synxray.sr.registry import ARCHS, LOSSES

__all__ = [
    "DEFAULTS",
    "LEGACY",
    "ARCH_LIMITS",
    "MAX_CONFIG_BYTES",
    "MAX_YAML_DEPTH",
    "MAX_YAML_NODES",
    "load_config",
    "validate",
    "apply_overrides",
    "stored_config",
    "form_conflicts",
    "check_arch_sizes",
    "safe_yaml",
]

#: Largest config file read (bytes); the committed configs are under 2 KiB.
MAX_CONFIG_BYTES = 1 << 20
#: Deepest nesting of YAML collections in a config or an override value (the configs use 3).
MAX_YAML_DEPTH = 32
#: Most YAML values (scalars and collections) in one config file or override value.
MAX_YAML_NODES = 100_000

#: Integer size options of each network and their accepted range ``(lo, hi)``, inclusive.
#: A config or a checkpoint outside them is refused before any network is built (a stage of
#: 200,000 residual blocks takes minutes and GBs just to construct).  ``n_res_blocks`` is TTSR's
#: four stages, each bounded alike.
ARCH_LIMITS = {
    "TTSR": {"n_feats": (1, 1024), "n_res_blocks": (0, 256), "in_channels": (1, 3), "chunk": (1, 1 << 20)},
    "RCAN": {
        "n_feats": (1, 1024),
        "n_resgroups": (0, 256),
        "n_resblocks": (0, 256),
        "reduction": (1, 1024),
        "in_channels": (1, 3),
        "scale": (1, 16),
    },
    "RRDBNet": {"n_feats": (1, 1024), "n_blocks": (0, 256), "growth": (1, 1024), "in_channels": (1, 3)},
    "DualModel": {"in_channels": (1, 3), "n_feats": (1, 1024), "scale": (1, 16)},
    "Bicubic": {"scale": (1, 16)},
    "Discriminator": {"in_channels": (1, 3), "n_feats": (1, 1024), "n_stages": (1, 12), "input_size": (1, 8192)},
}

#: Every accepted key and its default (``None`` where there is no default).
DEFAULTS = {
    "name": "experiment",
    "seed": 0,
    "device": "auto",  # auto: cuda if present, else cpu; or any torch device string
    "scale": 4,
    "network": {"type": "TTSR"},
    "losses": [{"type": "L1Loss", "weight": 1.0}],
    "discriminator": {"type": "Discriminator"},
    "data": {
        "source": "phantom",  # phantom | chest_ct | folder | online (C-arm views rendered while training)
        "volume_size": 128,  # phantom voxels per axis
        "image_size": None,  # resize views to this side (None: volume size)
        "n_train": 40,
        "n_val": 6,
        "n_test": 12,
        "seed": 0,  # the split: angles and references (rendered sources)
        "sample_seed": None,  # training crop boxes, flips, per-sample kernels; null: data.seed
        "min_test_angle": 10.0,  # degrees between any test view's axis and every train/val view and reference
        "test_source": None,  # render the test views from another CT (phantom | chest_ct | CT path)
        "crop": 64,  # training crop side (HR pixels)
        "crops_per_pair": 5,
        "kernels": ["pil_bicubic"],  # >1: random per sample (multi-kernel, DMK)
        "kernel": "pil_bicubic",  # validation kernel
        "augment": True,  # random flip / transpose of training crops (both paths)
        "val_fraction": 0.1,  # folder datasets: share of training angles held out for validation
        "cache_dir": ".cache/sr",
        "train_path": None,
        "val_path": None,
        "test_path": None,
        "online": {"ct": None, "model": "attenuation"},  # source online: CT (null: phantom:<volume_size>), model
    },
    "train": {
        "epochs": 10,
        "max_steps": None,  # stop after this many generator steps (a fixed budget)
        "batch_size": 4,
        "lr": 1.0e-4,
        "lr_lte": 1.0e-5,  # texture extractor's own group (official lr_rate_lte); null: same as lr
        "betas": [0.9, 0.999],
        "eps": 1.0e-8,
        "warmup_epochs": 0,  # TTSR warm-up: reconstruction loss only
        "critic_steps": 2,  # WGAN-GP critic steps per generator step (official GAN_k)
        "critic_lr": 1.0e-4,
        "critic_betas": [0.0, 0.9],
        "val_every": 1,  # epochs
        "log_every": 10,  # steps
        "checkpoint_every": None,  # steps (also at every epoch end)
        "time_limit_s": None,  # end this process after this many wall seconds (a slice; resume=auto continues)
        "best_fp16": False,  # best.pt weights in float16 (evaluation only; last.pt stays exact float32)
        "checkpoint_precision": "fp32",  # last.pt: fp32 exact resume, fp16 half the size (approximate resume)
        "out_dir": None,  # default runs/<name>
        "resume": None,  # checkpoint path, or "auto" (out_dir/last.pt if present)
        "progress": True,  # progress of training and validation; false silences both
        "val_progress": True,  # validation progress too (only while progress is true)
        "threads": None,  # torch.set_num_threads
        "deterministic": True,
    },
}


#: The legacy forms: what a config stored without these keys was trained with (:func:`stored_config`):
#: (section, key, value, only for this ``type``).
LEGACY = (
    ("network", "texture_norm", "overlap", "TTSR"),
    ("discriminator", "head", "avgpool", "Discriminator"),
    ("data", "min_test_angle", 0.0, None),
    ("data", "sample_seed", None, None),
    ("data", "test_source", None, None),
)


def _short(v) -> str:
    """``v`` for a message: numbers with at most 6 significant digits, anything else cut to 40 characters."""
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10**6:
        return f"{v:.6g}"
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


class _YamlRefused(ValueError):
    """A YAML text past the bounds (alias, depth, node count); ``str`` is the reason."""


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with aliases refused and depth and node count bounded.

    An alias is refused where it is composed, so an alias bomb never expands; the
    depth is counted before the composer recurses, so deep nesting never reaches
    Python's recursion limit.
    """

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise _YamlRefused(
                f"YAML alias *{ev.anchor} on line {ev.start_mark.line + 1}: aliases are not accepted "
                "(write the value out)"
            )
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:
            raise _YamlRefused(f"more than {MAX_YAML_NODES} YAML values (sr.config.MAX_YAML_NODES)")
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise _YamlRefused(
                    f"nested more than {MAX_YAML_DEPTH} levels deep at line {mark.line + 1} (sr.config.MAX_YAML_DEPTH)"
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def safe_yaml(text: str):
    """Parse one YAML document with the bounds of this module: plain types only, no aliases.

    Raises
    ------
    ValueError
        For an alias, nesting deeper than :data:`MAX_YAML_DEPTH` or more than
        :data:`MAX_YAML_NODES` values (nothing is expanded before the refusal).
    yaml.YAMLError
        For text that is not YAML or uses tags (``!!python/...``).
    """
    loader = _BoundedLoader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _finite(obj, where: str = "") -> None:
    """Refuse NaN and infinities anywhere in a config (JSON, where configs are stored, has none)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"config key '{where}' must be a finite number, got {obj}")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _finite(v, f"{where}[{i}]")


def check_arch_sizes(opt: dict, where: str) -> None:
    """Refuse network sizes outside :data:`ARCH_LIMITS` (``where``: the config key, e.g. ``network``).

    Checked on the options alone, before anything is built.
    """
    for key, (lo, hi) in ARCH_LIMITS.get(opt.get("type"), {}).items():
        if key not in opt:
            continue
        v = opt[key]
        if key == "n_res_blocks":
            if not isinstance(v, (list, tuple)) or len(v) != 4:
                raise ValueError(
                    f"config key '{where}.n_res_blocks' must be 4 block counts (shallow, x1, x2, x4 stages), "
                    f"got {_short(v)}"
                )
        for x in v if key == "n_res_blocks" else (v,):
            if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
                raise ValueError(
                    f"config key '{where}.{key}' must be an integer in [{lo}, {hi}], got {_short(x)} "
                    "(limits: sr.config.ARCH_LIMITS)"
                )


def _check_weights_file(opt: dict, where: str) -> None:
    """A ``vgg19_weights`` path must name a state dict of tensors, checked before any work.

    Read with ``torch.load(weights_only=True)`` (nothing in the file can run) and memory-mapped
    where the file allows it, so the check reads the index, not the weights.
    """
    v = opt.get("vgg19_weights")
    if v is None:
        return
    if not isinstance(v, str) or not Path(v).is_file():
        raise ValueError(
            f"config key '{where}.vgg19_weights' must name a VGG19 weights file or be null, got {_short(v)}"
        )
    import torch

    try:
        try:
            state = torch.load(v, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as exc:
            if "mmap" not in str(exc):
                raise
            state = torch.load(v, map_location="cpu", weights_only=True)  # the legacy (non-zip) format
    except Exception as exc:  # weights_only refuses other pickled objects: nothing in the file ran
        raise ValueError(
            f"config key '{where}.vgg19_weights': {v} is not a state dict of tensors ({type(exc).__name__}); "
            "give torchvision's vgg19 weights saved with torch.save(model.state_dict())"
        ) from None
    if not isinstance(state, dict) or not all(isinstance(t, torch.Tensor) for t in state.values()):
        raise ValueError(f"config key '{where}.vgg19_weights': {v} is not a state dict of tensors")


def _accepts(cls, key: str) -> bool:
    return key in inspect.signature(cls.__init__).parameters


def stored_config(cfg: dict) -> dict:
    """A config stored in a checkpoint or ``config.json``, with the legacy forms where its keys are absent.

    :func:`validate` writes every one of these keys, so a stored config without
    one was trained with the legacy forms: the overlap-count texture
    normalisation, the average-pool critic head, no test-angle rule and ``data.seed`` for
    the training samples.  Returns a new dict; a config that has the keys is unchanged.
    """
    cfg = copy.deepcopy(cfg)
    for sect, key, value, typ in LEGACY:
        node = cfg.get(sect)
        if isinstance(node, dict) and key not in node and (typ is None or node.get("type") == typ):
            node[key] = value
    return cfg


def form_conflicts(stored: dict, cfg: dict) -> str:
    """'' if ``cfg`` may resume a run written with ``stored`` (a checkpoint's config), else a one-line reason.

    Compares the keys of :data:`LEGACY` (the stored side read by :func:`stored_config`), which
    change what is trained but not the shapes a state dict checks; the critic head is left to
    :meth:`sr.archs.Discriminator.load_state_dict` (its shape differs, and runs without an
    adversarial loss have no critic).
    """
    stored = stored_config(stored or {})
    bad = []
    for sect, key, _, typ in LEGACY:
        if sect == "discriminator":
            continue
        a, b = stored.get(sect) or {}, cfg.get(sect) or {}
        if typ is not None and (a.get("type") != typ or b.get("type") != typ):
            continue
        va, vb = a.get(key), b.get(key)
        if (sect, key) == ("data", "sample_seed"):  # null means data.seed: compare the seeds actually used
            va, vb = (a.get("seed") if va is None else va), (b.get("seed") if vb is None else vb)
        if va != vb:
            bad.append(f"{sect}.{key}={va!r}" + ("" if vb is None else f" (this config: {vb!r})"))
    if not bad:
        return ""
    return (
        f"it was trained with {', '.join(bad)}: resume with these overrides (the legacy forms "
        "where the run is older), or start again (train.resume=null)"
    )


def _check_kwargs(cls, opt: dict, where: str) -> None:
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return
    for k in opt:
        if k != "type" and k not in params:
            raise ValueError(
                f"unknown config key '{where}.{k}' for {cls.__name__}; "
                f"accepted: {', '.join(p for p in params if p != 'self')}"
            )


def _merge(defaults: dict, given: dict, where: str) -> dict:
    out = copy.deepcopy(defaults)
    for k, v in given.items():
        key = f"{where}.{k}" if where else k
        if k not in defaults:
            raise ValueError(f"unknown config key '{key}'; accepted: {', '.join(defaults)}")
        if isinstance(defaults[k], dict) and k not in ("network", "discriminator"):
            if not isinstance(v, dict):
                raise ValueError(f"config key '{key}' must be a mapping, got {v!r}")
            out[k] = _merge(defaults[k], v, key)
        else:
            out[k] = v
    return out


def _fill_forms(cfg: dict) -> None:
    """Write the current defaults into ``network`` / ``discriminator`` so stored configs name them.

    ``texture_norm`` official; critic ``head`` flatten with ``input_size`` the training crop
    (``data.crop`` for the rendered sources; the class default 160, the folder patch size
    ``synxray dataset --crop-size`` ships, for folders).
    """
    net, disc = cfg["network"], cfg["discriminator"]
    if _accepts(ARCHS.get(net["type"]), "texture_norm"):
        net.setdefault("texture_norm", "official")
    dcls = ARCHS.get(disc["type"])
    if _accepts(dcls, "head"):
        disc.setdefault("head", "flatten")
        if (
            disc["head"] == "flatten"
            and "input_size" not in disc
            and cfg["data"]["source"] != "folder"
            and isinstance(cfg["data"]["crop"], int)
        ):
            disc["input_size"] = cfg["data"]["crop"]


def validate(cfg: dict) -> dict:
    """Fill defaults and check every key and value; returns the full config (a new dict).

    Raises
    ------
    ValueError
        Naming the first unknown or invalid key.
    """
    import synxray.sr.archs  # noqa: F401  (fill the registries)
    import synxray.sr.losses  # noqa: F401

    if not isinstance(cfg, dict):
        raise ValueError(f"a config must be a mapping, got {type(cfg).__name__}")
    _finite(cfg)
    cfg = _merge(DEFAULTS, cfg, "")
    for sect, reg in (("network", ARCHS), ("discriminator", ARCHS)):
        opt = cfg[sect]
        if not isinstance(opt, dict) or "type" not in opt:
            raise ValueError(f"config key '{sect}' needs a 'type'")
        _check_kwargs(reg.get(opt["type"]), opt, sect)
        check_arch_sizes(opt, sect)
        _check_weights_file(opt, sect)
    _fill_forms(cfg)
    _check_losses(cfg["losses"])
    t, d = cfg["train"], cfg["data"]
    _check_train(t)
    _check_data(d)
    if cfg["scale"] != 4:
        raise ValueError(f"config key 'scale': only x4 is implemented, got {cfg['scale']!r}")
    if t["out_dir"] is None:
        t["out_dir"] = str(Path("runs") / str(cfg["name"]))
    return cfg


def _check_losses(losses) -> None:
    """Each loss a registered type with its keyword arguments, a numeric weight, FDLoss's norm known."""
    if not isinstance(losses, list) or not losses:
        raise ValueError("config key 'losses' must be a non-empty list of {type, weight, ...}")
    for i, opt in enumerate(losses):
        if not isinstance(opt, dict) or "type" not in opt:
            raise ValueError(f"config key 'losses[{i}]' needs a 'type'")
        _check_kwargs(LOSSES.get(opt["type"]), opt, f"losses[{i}]")
        _check_weights_file(opt, f"losses[{i}]")
        w = opt.get("weight", 1.0)
        if isinstance(w, bool) or not isinstance(w, (int, float)):
            raise ValueError(
                f"config key 'losses[{i}].weight' must be a number, got {w!r} (YAML reads 3e-3 as text: write 3.0e-3)"
            )
        if opt["type"] == "FDLoss" and opt.get("norm", "backward") not in ("backward", "ortho"):
            raise ValueError(
                f"config key 'losses[{i}].norm': FDLoss norm must be backward (thesis) or ortho, got {opt['norm']!r}"
            )


def _check_train(t: dict) -> None:
    """The ``train`` section's counts, time limit, checkpoint precision and learning rates."""
    for k in ("epochs", "batch_size", "critic_steps", "val_every", "log_every"):
        if not isinstance(t[k], int) or t[k] < (0 if k == "epochs" else 1):
            raise ValueError(f"config key 'train.{k}' must be a positive integer, got {t[k]!r}")
    if t["time_limit_s"] is not None and not (isinstance(t["time_limit_s"], (int, float)) and t["time_limit_s"] >= 0):
        raise ValueError(
            f"config key 'train.time_limit_s' must be a number of seconds >= 0 or null, got {t['time_limit_s']!r}"
        )
    if t["checkpoint_precision"] not in ("fp32", "fp16"):
        raise ValueError(
            "config key 'train.checkpoint_precision' must be fp32 (exact resume) or fp16 (approximate, "
            f"half the size), got {t['checkpoint_precision']!r}"
        )
    for k in ("max_steps", "checkpoint_every"):
        if t[k] is not None and (not isinstance(t[k], int) or t[k] < 1):
            raise ValueError(f"config key 'train.{k}' must be a positive integer or null, got {t[k]!r}")
    for k in ("lr", "critic_lr", "lr_lte"):
        if k == "lr_lte" and t[k] is None:
            continue
        if not (isinstance(t[k], (int, float)) and not isinstance(t[k], bool) and t[k] > 0):
            raise ValueError(f"config key 'train.{k}' must be a positive number, got {t[k]!r}")


def _check_data(d: dict) -> None:
    """The ``data`` section's source, LR kernels (a single name becomes a list), sample seed and test rule."""
    if d["source"] not in ("phantom", "chest_ct", "folder", "online"):
        raise ValueError(f"config key 'data.source' must be phantom, chest_ct, folder or online, got {d['source']!r}")
    from synxray.degrade import KERNELS

    if isinstance(d["kernels"], str):
        d["kernels"] = [d["kernels"]]
    for k in list(d["kernels"]) + [d["kernel"]]:
        if k not in KERNELS:
            raise ValueError(f"config key 'data.kernels' has unknown kernel {k!r}; choose from {', '.join(KERNELS)}")
    if d["sample_seed"] is not None and (isinstance(d["sample_seed"], bool) or not isinstance(d["sample_seed"], int)):
        raise ValueError(
            f"config key 'data.sample_seed' must be an integer or null (data.seed), got {d['sample_seed']!r}"
        )
    m = d["min_test_angle"]
    if isinstance(m, bool) or not isinstance(m, (int, float)) or not 0 <= m <= 90:
        raise ValueError(f"config key 'data.min_test_angle' must be degrees in [0, 90], got {m!r}")
    if d["test_source"] is not None and d["source"] == "folder":
        raise ValueError("config key 'data.test_source' applies to rendered sources (phantom, chest_ct), not folder")
    if (
        d["test_source"] is not None
        and d["test_source"] not in ("phantom", "chest_ct")
        and not Path(str(d["test_source"])).exists()
    ):
        raise ValueError(
            f"config key 'data.test_source' must be phantom, chest_ct or an existing CT path, got {d['test_source']!r}"
        )


def _set(cfg: dict, dotted: str, value) -> None:
    """Set ``dotted`` in ``cfg``, every part checked against :data:`DEFAULTS` (sections, list indices)."""
    parts = dotted.split(".")
    if not all(p.strip() for p in parts):
        raise ValueError(f"override {dotted!r} has an empty key part; write section.key=value")
    node, schema, where = cfg, DEFAULTS, ""
    for depth, p in enumerate(parts):
        last = depth == len(parts) - 1
        here = f"{where}.{p}" if where else p
        if isinstance(node, list):
            if not (p.isascii() and p.isdigit()) or int(p) >= len(node):
                raise ValueError(
                    f"override {dotted!r}: {where} has {len(node)} entries, so {p!r} is not one of its "
                    f"indices (0..{len(node) - 1})"
                    if node
                    else f"override {dotted!r}: {where} is empty; set the whole list ({where}=[...])"
                )
            key, default, sub = int(p), None, None
        elif isinstance(node, dict):
            if isinstance(schema, dict) and p not in schema:
                raise ValueError(f"override {dotted!r}: unknown config key '{here}'; accepted: {', '.join(schema)}")
            key = p
            default = schema.get(p) if isinstance(schema, dict) else None
            sub = default if where == "" and p in ("data", "train") else None  # sections with a fixed key set
        else:
            raise ValueError(f"override {dotted!r}: '{where}' is a value ({_short(node)}), not a section")
        if last:
            node[key] = value
            return
        child = node[key] if isinstance(node, list) else node.get(key)
        if child is None:
            # a section the file leaves out: start from its defaults (losses.0.weight edits the default loss)
            child = copy.deepcopy(default) if isinstance(default, (dict, list)) else {}
            node[key] = child
        if not isinstance(child, (dict, list)):
            raise ValueError(f"override {dotted!r}: '{here}' is a value ({_short(child)}), not a section")
        node, schema, where = child, sub, here


def apply_overrides(cfg: dict, overrides) -> dict:
    """Apply ``key.sub=value`` strings (values parsed as YAML; list items by index, ``losses.1.weight=0.1``).

    Raises
    ------
    ValueError
        For a path that is not in the config's schema (an unknown key, an index past a
        list's end, a part below a plain value) or a value past the YAML bounds.
    yaml.YAMLError
        For a value that is not YAML.
    """
    if not isinstance(cfg, dict):
        raise ValueError(f"a config must be a mapping at the top level, got {type(cfg).__name__}")
    cfg = copy.deepcopy(cfg)
    for o in overrides or ():
        if "=" not in o:
            raise ValueError(f"override {o!r} must look like key.sub=value")
        k, v = o.split("=", 1)
        try:
            value = safe_yaml(v)
        except _YamlRefused as exc:
            raise ValueError(f"override {k.strip()!r}: {exc}") from None
        _set(cfg, k.strip(), value)
    return cfg


def load_config(path, overrides=()) -> dict:
    """Read a YAML config, apply overrides, validate.  Raises ``OSError``/``ValueError`` one-line.

    The file must be at most :data:`MAX_CONFIG_BYTES` and a mapping at the top level; it is
    parsed by :func:`safe_yaml` (no aliases, bounded depth and size).
    """
    path = Path(path)
    if not path.is_file():
        raise OSError(f"config file {path} not found")
    size = path.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise ValueError(
            f"config {path} is {size} bytes, over the {MAX_CONFIG_BYTES}-byte limit for a config "
            "(sr.config.MAX_CONFIG_BYTES)"
        )
    try:
        text = path.read_bytes()[: MAX_CONFIG_BYTES + 1].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"config {path} is not UTF-8 text (byte {exc.start})") from None
    try:
        raw = safe_yaml(text)
    except _YamlRefused as exc:
        raise ValueError(f"config {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"config {path} is not valid YAML: {str(exc).splitlines()[0]}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ValueError(
            f"config {path} must be a mapping of sections (name, network, losses, data, train, ...) at the "
            f"top level, got a {type(raw).__name__}"
        )
    return validate(apply_overrides(raw, overrides))

"""Training loop: Adam, TTSR warm-up, WGAN-GP critic, atomic checkpoints, bit-identical resume, DDP.

One process, or many under ``torchrun`` (DDP; gloo on CPU, nccl on CUDA).
Everything random derives from the config seed: the shuffle of epoch ``e``
from ``(seed, e)``, per-sample kernels and flips from ``(seed, e, index)``, the
rest (gradient-penalty interpolation) from the global torch RNG whose state
the checkpoint keeps, so a resumed single-process run repeats the
uninterrupted run's losses exactly.

Outputs in ``train.out_dir``: ``last.pt`` (layout 2, :func:`pack_state`: exact with
``train.checkpoint_precision: fp32``, the default; ``fp16`` halves it, approximately) and ``best.pt``
(weights only, best validation PSNR), ``log.jsonl`` and ``log.csv`` (train rows every ``log_every`` steps, a
val row per validation), ``val_per_image.csv`` (every validation image's PSNR/SSIM),
``config.json`` (the full config), ``curves.png`` (loss and validation PSNR).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import random
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import default_collate

from synxray.sr.archs import build_network
from synxray.sr.data import build_datasets
from synxray.sr.losses import build_loss
from synxray.sr.metrics import psnr_ssim

__all__ = [
    "Trainer",
    "train",
    "save_checkpoint",
    "load_checkpoint",
    "pack_state",
    "unpack_state",
    "resolve_device",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "PRECISIONS",
]

log = logging.getLogger("sr")

_TENSOR_KEYS = ("LR", "LR_sr", "HR", "Ref", "Ref_sr")
_VAL_COLUMNS = ("epoch", "step", "index", "psnr", "ssim")


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` -> ``cuda:<local_rank>`` when CUDA is present, else ``cpu``; other strings as given."""
    if name == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown torch device {name!r}; use auto, cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available")
    return dev


#: ``format`` of a resume checkpoint (``last.pt``) written by :func:`save_checkpoint`.
CHECKPOINT_FORMAT = "synxray.sr.checkpoint"
#: Its layout version: 2 packs tensors into one flat buffer per stored dtype with SHA-256 checksums.
#: Version 1 (no ``format`` key: the plain :meth:`Trainer.state` dict of earlier releases) is still read.
CHECKPOINT_VERSION = 2
#: ``train.checkpoint_precision`` values: ``fp32`` resumes bit for bit; ``fp16`` halves the file, approximately.
PRECISIONS = ("fp32", "fp16")
_FP16_MAX = 65504.0
_DTYPES = {
    n: getattr(torch, n)
    for n in ("float32", "float64", "float16", "bfloat16", "int64", "int32", "int16", "int8", "uint8", "bool")
}
_TOP = ("config", "epoch", "batch", "step", "best", "elapsed_s", "cpu_s", "rng")


def _dtype_name(dt: torch.dtype) -> str:
    return str(dt).removeprefix("torch.")


def _stored_dtype(kind: str, t: torch.Tensor, precision: str) -> torch.dtype:
    """What a tensor is stored as: its own dtype in fp32 mode, for counters and for non-float tensors."""
    if precision == "fp32" or kind == "exact" or not t.is_floating_point() or t.element_size() <= 2:
        return t.dtype
    if kind == "moment":  # float16 would flush second moments below 6e-8 to zero (an Adam step of lr/eps)
        return torch.bfloat16
    # weights: float16 keeps 11 significant bits; bfloat16 (2 bytes as well) where a value leaves float16's range
    ok = t.numel() == 0 or (bool(torch.isfinite(t).all()) and float(t.abs().max()) <= _FP16_MAX)
    return torch.float16 if ok else torch.bfloat16


def _beta1_zero(opt_sd: dict) -> set:
    """Parameter ids of Adam groups with ``beta1 == 0``: their ``exp_avg`` is overwritten by the next step.

    With ``beta1 = 0`` Adam's ``exp_avg.lerp_(grad, 1)`` evaluates ``grad - (grad - exp_avg) * 0``
    (or ``0 * (grad - exp_avg) + grad``): exactly ``grad``, the old value entering only through the
    sign of a zero product, i.e. the sign bit of ``exp_avg``.  That sign bit is all that is stored.
    """
    return {pid for g in opt_sd["param_groups"] if "betas" in g and float(g["betas"][0]) == 0.0 for pid in g["params"]}


def pack_state(state: dict, precision: str = "fp32") -> dict:
    """A :meth:`Trainer.state` dict in checkpoint layout version 2 (what :func:`save_checkpoint` writes).

    Every tensor is stored once, in one flat buffer per stored dtype (``data``), located by
    ``index`` rows ``[key, shape, dtype, stored, offset]``; each buffer has a SHA-256 in
    ``sha256``.  Nothing that can be rebuilt is stored: the frozen LTE copy of the
    transferal perceptual loss and the perceptual VGG19 are not in the state at all, and the
    ``exp_avg`` of an Adam group with ``beta1 = 0`` (the WGAN-GP critic's) is stored as its sign
    bits only (see :func:`_beta1_zero`; not at all in ``fp16``, where it is restored as zeros).

    Parameters
    ----------
    state : dict
        :meth:`Trainer.state`.
    precision : {"fp32", "fp16"}
        ``fp32``: every tensor in its own dtype, so a resumed run repeats the uninterrupted one
        bit for bit (12 bytes per generator parameter: weight and two Adam moments; 8 per
        critic parameter).  ``fp16``: float32 weights as float16 (bfloat16 for a tensor
        outside float16's range) and Adam moments as bfloat16 (float32's range, 8 significant
        bits); 6 bytes per generator and 4 per critic parameter; the resumed run is close to,
        not equal to, the uninterrupted one.  Step counters, RNG states and non-float tensors stay exact.

    Returns
    -------
    dict
        Tensors, numbers, strings, lists and dicts only (``torch.load(weights_only=True)``).
    """
    if precision not in PRECISIONS:
        raise ValueError(
            f"checkpoint precision must be one of {', '.join(PRECISIONS)}, got {precision!r} "
            "(train.checkpoint_precision)"
        )
    missing = [k for k in (*_TOP, "model", "aux", "critic", "opt_g", "opt_d") if k not in state]
    if missing:
        raise ValueError(f"a resume state needs the keys {', '.join(missing)} (use Trainer.state())")
    entries = [(["model", k], v, "weight") for k, v in state["model"].items()]
    entries += [(["aux", int(i), k], v, "weight") for i, sd in state["aux"].items() for k, v in sd.items()]
    if state["critic"] is not None:
        entries += [(["critic", k], v, "weight") for k, v in state["critic"].items()]
    plain = {}
    for name in ("opt_g", "opt_d"):
        sd = state[name]
        if sd is None:
            continue
        zero = _beta1_zero(sd)
        for pid, st in sd["state"].items():
            for k, v in st.items():
                key = [name, int(pid), k]
                if not isinstance(v, torch.Tensor):
                    plain[f"{name}/{int(pid)}/{k}"] = v
                    continue
                kind = "exact" if k == "step" else "moment"
                entries.append((key, v, "sign" if (k == "exp_avg" and int(pid) in zero) else kind))
    index, parts, sizes, signs, n_sign = [], {}, {}, [], 0
    for key, v, kind in entries:
        v = v.detach().to("cpu")
        if kind == "sign" and precision != "fp32":  # approximate anyway: +0 for -0 changes nothing else
            index.append([key, list(v.shape), _dtype_name(v.dtype), "zeros", 0])
            continue
        if kind == "sign":
            signs.append(torch.signbit(v).reshape(-1))
            index.append([key, list(v.shape), _dtype_name(v.dtype), "signbit", n_sign])
            n_sign += v.numel()
            continue
        st = _dtype_name(_stored_dtype(kind, v, precision))
        off = sizes.get(st, 0)
        parts.setdefault(st, []).append(v.reshape(-1).to(_DTYPES[st]))
        sizes[st] = off + v.numel()
        index.append([key, list(v.shape), _dtype_name(v.dtype), st, off])
    data = {st: torch.cat(p) for st, p in parts.items()}
    if signs:
        data["signbit"] = torch.from_numpy(np.packbits(torch.cat(signs).numpy()))
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "precision": precision,
        **{k: state[k] for k in _TOP},
        "aux": [int(i) for i in state["aux"]],
        "critic": state["critic"] is not None,
        "opt_g": state["opt_g"]["param_groups"] if state["opt_g"] is not None else None,
        "opt_d": state["opt_d"]["param_groups"] if state["opt_d"] is not None else None,
        "opt_plain": plain,
        "index": index,
        "data": data,
        "n_sign": n_sign,
        "sha256": {st: _sha256(t) for st, t in data.items()},
    }


def _sha256(t: torch.Tensor) -> str:
    import hashlib

    return hashlib.sha256(t.contiguous().reshape(-1).view(torch.uint8).numpy()).hexdigest()


def unpack_state(ck: dict, path="checkpoint") -> dict:
    """The :meth:`Trainer.state` dict back from :func:`pack_state`'s layout (float32 where it was float32).

    Raises
    ------
    ValueError
        If a buffer's SHA-256 differs from the recorded one, or the index does not fit the data
        (a corrupted file).
    """
    import math

    fix = "resume from another checkpoint or start again (train.resume=null)"
    data, sha = ck["data"], ck["sha256"]
    if set(data) != set(sha):
        raise ValueError(f"{path} is corrupted: its buffers {sorted(data)} and checksums {sorted(sha)} differ; {fix}")
    for st, t in data.items():
        if _sha256(t) != sha[st]:
            raise ValueError(f"{path} is corrupted: the {st} tensor data does not match its SHA-256; {fix}")
    out = {k: ck[k] for k in _TOP} | {
        "precision": ck["precision"],
        "model": {},
        "aux": {i: {} for i in ck["aux"]},
        "critic": {} if ck["critic"] else None,
        "opt_g": {"state": {}, "param_groups": ck["opt_g"]} if ck["opt_g"] is not None else None,
        "opt_d": {"state": {}, "param_groups": ck["opt_d"]} if ck["opt_d"] is not None else None,
    }
    try:
        bits = (
            np.unpackbits(data["signbit"].numpy(), count=int(ck["n_sign"])).astype(bool)
            if "signbit" in data
            else np.zeros(0, bool)
        )
        for key, shape, dtype, stored, off in ck["index"]:
            n, dt = math.prod(shape), _DTYPES[dtype]
            if stored == "zeros":
                t = torch.zeros(n, dtype=dt)
            elif stored == "signbit":
                if off + n > bits.size:
                    raise IndexError(f"{key} beyond the sign bits")
                t = torch.zeros(n, dtype=dt).masked_fill_(torch.from_numpy(bits[off : off + n].copy()), -0.0)
            else:
                flat = data[stored]
                if flat.dtype != _DTYPES[stored] or off + n > flat.numel():
                    raise IndexError(f"{key} beyond its {stored} buffer")
                t = flat[off : off + n].to(dt, copy=True)  # each tensor owns its storage, as after torch.load
            t = t.reshape(shape)
            if key[0] in ("model", "critic"):
                out[key[0]][key[1]] = t
            elif key[0] == "aux":
                out["aux"][key[1]][key[2]] = t
            else:
                out[key[0]]["state"].setdefault(key[1], {})[key[2]] = t
        for k, v in ck["opt_plain"].items():
            name, pid, sk = k.split("/")
            out[name]["state"].setdefault(int(pid), {})[sk] = v
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path} is corrupted: its tensor index does not match its data ({exc}); {fix}") from None
    return out


def save_checkpoint(path, state: dict, precision: str = "fp32") -> None:
    """Write a checkpoint through :func:`synxray._shared.atomic.write_atomic` (temporary file, fsync, ``os.replace``).

    A resume state (:meth:`Trainer.state`: it has ``opt_g`` and ``rng``) is written in layout
    version 2 (:func:`pack_state` with ``precision``); any other dict (``best.pt``: weights
    only) as given.  A killed writer leaves the previous file untouched and at most a
    ``.NAME.*.part`` temporary that is never read as a checkpoint.
    """
    from synxray._shared.atomic import write_atomic

    obj = pack_state(state, precision) if ("opt_g" in state and "rng" in state) else state
    write_atomic(path, lambda fh: torch.save(obj, fh))


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint` with ``torch.load(weights_only=True)``.

    Checkpoints hold tensors, numbers, strings, lists, tuples and dicts only, so
    nothing in the file can run code on load; a file carrying any other pickled
    object is refused with ``ValueError``.  A layout-2 file is checked against its
    SHA-256 checksums and returned as the :meth:`Trainer.state` dict it was made from
    (tensors float32 again where they were); layout-1 files and weights-only
    ``best.pt`` files are returned as stored.

    Raises
    ------
    OSError
        If ``path`` is not a file.
    ValueError
        If the file holds other pickled objects, is truncated or corrupted, is not an
        sr checkpoint, or has a layout version newer than :data:`CHECKPOINT_VERSION`.
    """
    import pickle

    if not Path(path).is_file():
        raise OSError(f"checkpoint {path} not found")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(
            f"{path} holds pickled objects other than tensors and plain types; refused "
            "(loading it could run code): use a checkpoint written by 'synxray sr train'"
        ) from None
    except Exception as exc:
        raise ValueError(
            f"{path} is not a readable checkpoint: truncated or corrupted ({type(exc).__name__}); "
            "checkpoints are written atomically, so it was damaged later or is not one"
        ) from None
    if not isinstance(ck, dict) or ("format" not in ck and not ("model" in ck and "config" in ck)):
        raise ValueError(
            f"{path} is not an sr training checkpoint (no model/config): "
            "use a last.pt or best.pt written by 'synxray sr train'"
        )
    if "format" in ck:
        if ck["format"] != CHECKPOINT_FORMAT or not isinstance(ck.get("version"), int):
            raise ValueError(f"{path} is not an sr training checkpoint (format {ck['format']!r})")
        if ck["version"] > CHECKPOINT_VERSION or ck["version"] < 2:
            raise ValueError(
                f"{path} has checkpoint layout version {ck['version']}; this synxray reads versions "
                f"1 to {CHECKPOINT_VERSION}: use the synxray that wrote it"
            )
        ck = unpack_state(ck, path)
    dev = torch.device(map_location) if map_location is not None else None
    if dev is not None and dev.type != "cpu":
        ck = _to_device(ck, dev)
    return ck


def _to_device(obj, dev):
    if isinstance(obj, torch.Tensor):
        return obj.to(dev)
    if isinstance(obj, dict):
        return {k: (v if k == "rng" else _to_device(v, dev)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_device(v, dev) for v in obj]
    return obj


def _rng_state(device) -> dict:
    """RNG states as tensors and plain lists (loadable with ``weights_only=True``)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, mt, gauss_next = random.getstate()
    st = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "gauss": float(gauss),
        },
        "python": [int(version), [int(v) for v in mt], gauss_next],
    }
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def _set_rng_state(st: dict, device) -> None:
    torch.set_rng_state(st["torch"].cpu())
    n = st["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    version, mt, gauss_next = st["python"]
    random.setstate((version, tuple(mt), gauss_next))
    if "cuda" in st and device.type == "cuda":
        torch.cuda.set_rng_state(st["cuda"].cpu(), device)


def _floats(rows: list[dict]) -> list[dict]:
    """Dicts of 0-d loss tensors as dicts of Python floats, read from the device in one transfer.

    float64 holds every float32/bfloat16/float16 value exactly, so each float equals ``float(tensor)``.
    """
    if not rows:
        return []
    keys = [list(r) for r in rows]
    flat = torch.stack([r[k].to(torch.float64) for r, ks in zip(rows, keys) for k in ks]).tolist()
    out, i = [], 0
    for ks in keys:
        out.append(dict(zip(ks, flat[i : i + len(ks)])))
        i += len(ks)
    return out


def _param_groups(net, aux, lr: float, lr_lte) -> list[dict]:
    """Generator parameter groups: the network (and loss modules such as the dual model) at ``lr``,
    the texture extractor ``net.lte`` at ``lr_lte`` (official TTSR ``lr_rate_lte``) when it has one."""
    lte = getattr(net, "lte", None)
    lte_ids = {id(p) for p in lte.parameters()} if (lte is not None and lr_lte is not None) else set()
    main = [p for p in net.parameters() if p.requires_grad and id(p) not in lte_ids] + list(aux)
    groups = [{"params": main, "lr": lr, "name": "main"}] if main else []
    lte_params = [p for p in net.parameters() if p.requires_grad and id(p) in lte_ids]
    if lte_params:
        groups.append({"params": lte_params, "lr": float(lr_lte), "name": "lte"})
    return groups


class Trainer:
    """Builds everything from a validated config (:func:`sr.config.validate`) and trains.

    Parameters
    ----------
    cfg : dict
        Validated config.
    datasets : dict, optional
        ``{"train": Dataset, "val": Dataset}`` to use instead of ``cfg["data"]`` (tests).
    """

    def __init__(self, cfg: dict, datasets: dict | None = None):
        self.cfg, t = cfg, cfg["train"]
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if t["threads"]:
            torch.set_num_threads(int(t["threads"]))
        self.device = resolve_device(cfg["device"], local)
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if t["deterministic"]:
            torch.use_deterministic_algorithms(True, warn_only=True)
        seed = int(cfg["seed"])
        torch.manual_seed(seed)
        np.random.seed(seed)
        random.seed(seed)
        self.out = Path(t["out_dir"])
        ds = datasets if datasets is not None else build_datasets(cfg["data"])
        self.train_set, self.val_set = ds["train"], ds.get("val")
        self.net = build_network(cfg["network"]).to(self.device)
        self.losses = torch.nn.ModuleList([build_loss(o) for o in cfg["losses"]]).to(self.device)
        self.loss_names = [type(l).__name__ for l in self.losses]
        self.adv = next((l for l in self.losses if l.needs_critic), None)
        self.critic = build_network(cfg["discriminator"]).to(self.device) if self.adv is not None else None
        aux = [p for l in self.losses for p in l.parameters() if p.requires_grad]
        self.aux_params = aux
        groups = _param_groups(self.net, aux, float(t["lr"]), t["lr_lte"])
        self.gen_params = [p for g in groups for p in g["params"]]
        self.trainable = bool(self.gen_params)
        adam = dict(betas=tuple(t["betas"]), eps=float(t["eps"]))
        self.opt_g = torch.optim.Adam(groups, lr=float(t["lr"]), **adam) if self.trainable else None
        # the official TTSR critic: Adam betas (0, 0.9), its own lr (option.py lr_rate_dis)
        self.opt_d = (
            torch.optim.Adam(
                self.critic.parameters(), lr=float(t["critic_lr"]), betas=tuple(t["critic_betas"]), eps=float(t["eps"])
            )
            if self.critic is not None
            else None
        )
        self.model = self.net
        if self.world > 1 and self.trainable:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.model = DDP(self.net, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        self.epoch, self.batch_pos, self.step = 0, 0, 0
        self.best = {"psnr": -float("inf"), "epoch": None, "step": None}
        self.step_losses: list[tuple[int, float]] = []
        self.elapsed = 0.0  # wall seconds in training steps
        self.cpu = 0.0  # process CPU seconds in training steps (all threads)
        self._resume(t["resume"])

    # ---------------------------------------------------------------- state

    def state(self) -> dict:
        return {
            "config": self.cfg,
            "model": self.net.state_dict(),
            "aux": {i: l.state_dict() for i, l in enumerate(self.losses) if getattr(l, "has_params", False)},
            "critic": self.critic.state_dict() if self.critic is not None else None,
            "opt_g": self.opt_g.state_dict() if self.opt_g else None,
            "opt_d": self.opt_d.state_dict() if self.opt_d else None,
            "epoch": self.epoch,
            "batch": self.batch_pos,
            "step": self.step,
            "best": dict(self.best),
            "elapsed_s": self.elapsed,
            "cpu_s": self.cpu,
            "rng": _rng_state(self.device),
        }

    def _precision(self) -> str:
        p = self.cfg["train"].get("checkpoint_precision", "fp32")
        if p not in PRECISIONS:
            raise ValueError(
                f"config key 'train.checkpoint_precision' must be one of {', '.join(PRECISIONS)}, got {p!r}"
            )
        return p

    def _resume(self, resume) -> None:
        self._precision()  # a bad value fails at start-up, not at the first checkpoint
        if resume is None:
            return
        path = self.out / "last.pt" if resume == "auto" else Path(resume)
        if resume == "auto" and not path.is_file():
            return
        ck = load_checkpoint(path, self.device)
        if "opt_g" not in ck or "rng" not in ck:
            if not any(k in ck for k in ("opt_g", "opt_d", "rng", "critic")):
                raise ValueError(f"{path} holds weights only (a best.pt); resume from the run's last.pt")
            missing = [
                k for k in ("model", "aux", "critic", "opt_g", "opt_d", "epoch", "batch", "step", "rng") if k not in ck
            ]
            raise ValueError(
                f"{path} is an old or incomplete checkpoint layout (no {', '.join(missing)}): it cannot "
                "resume exactly; start again (train.resume=null) or resume from a last.pt of this synxray"
            )
        from synxray.sr.config import form_conflicts

        if why := form_conflicts(ck.get("config"), self.cfg):  # forms that no state-dict shape would catch
            raise ValueError(f"{path}: {why}")
        try:
            self.net.load_state_dict(ck["model"])
            for i, sd in ck["aux"].items():
                self.losses[int(i)].load_state_dict(sd)
            if self.critic is not None and ck["critic"] is not None:
                self.critic.load_state_dict(ck["critic"])
            if self.opt_g and ck["opt_g"]:
                self.opt_g.load_state_dict(ck["opt_g"])
            if self.opt_d and ck["opt_d"]:
                self.opt_d.load_state_dict(ck["opt_d"])
        except (RuntimeError, ValueError, KeyError, IndexError) as exc:
            raise ValueError(
                f"{path} does not fit this config's networks or optimizers "
                f"({str(exc).strip().splitlines()[0]}): resume with the config it was written with "
                "(its config.json), or start again (train.resume=null)"
            ) from None
        self.epoch, self.batch_pos, self.step = ck["epoch"], ck["batch"], ck["step"]
        self.best, self.elapsed, self.cpu = ck["best"], ck["elapsed_s"], ck.get("cpu_s", 0.0)
        _set_rng_state(ck["rng"], self.device)
        if self.rank == 0:
            self._trim_logs(self.step)
        log.info("resumed from %s at epoch %d batch %d step %d", path, self.epoch, self.batch_pos, self.step)
        if ck.get("precision", "fp32") != "fp32":
            log.warning(
                "%s was written with checkpoint precision %s: this continuation is close to, not equal to, "
                "the uninterrupted run",
                path,
                ck["precision"],
            )

    def _save(self, best: bool = False) -> None:
        if self.rank != 0:
            return
        st = self.state()
        save_checkpoint(self.out / "last.pt", st, self._precision())
        if best:  # for evaluation only: no optimizer or critic state (never duplicated), fp16 weights if asked
            half = self.cfg["train"]["best_fp16"]
            model = {k: (v.half() if half and v.is_floating_point() else v) for k, v in st["model"].items()}
            save_checkpoint(
                self.out / "best.pt",
                {k: st[k] for k in ("config", "epoch", "batch", "step", "best", "elapsed_s", "cpu_s")}
                | {"model": model},
            )

    # ---------------------------------------------------------------- logs

    def _columns(self):
        return ["kind", "epoch", "step", "time_s", "cpu_s", "loss", *self.loss_names, "critic", "val_psnr", "val_ssim"]

    def _log(self, row: dict) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / "log.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        self._log_csv_only(row)

    def _trim_logs(self, step: int) -> None:
        """Drop log rows written after the checkpoint we resume from (both logs rewritten atomically)."""
        from synxray._shared.atomic import write_text

        p = self.out / "log.jsonl"
        if not p.exists():
            return
        rows = []
        for line in p.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line torn by a crash mid-append
                continue
        rows = [r for r in rows if r["step"] <= step]
        buf = io.StringIO()
        w = csv.DictWriter(buf, self._columns(), extrasaction="ignore", lineterminator="\r\n")
        w.writeheader()
        w.writerows(rows)
        write_text(self.out / "log.csv", buf.getvalue())
        write_text(p, "".join(json.dumps(r) + "\n" for r in rows))
        v = self.out / "val_per_image.csv"
        if v.exists():
            keep = [r for r in csv.reader(io.StringIO(v.read_text())) if len(r) == len(_VAL_COLUMNS)]
            keep = keep[:1] + [r for r in keep[1:] if r[1].isdigit() and int(r[1]) <= step]
            b2 = io.StringIO()
            csv.writer(b2, lineterminator="\n").writerows(keep)
            write_text(v, b2.getvalue())

    def _log_csv_only(self, row):
        # appends one line; a crash mid-line is repaired by the atomic rewrite on resume
        path, cols = self.out / "log.csv", self._columns()
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, cols, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def plot(self) -> None:
        """``curves.png``: training loss (log scale) per step and validation PSNR per epoch."""
        if self.rank != 0 or not (self.out / "log.jsonl").exists():
            return
        from synxray.sr.plot import line_plot

        rows = [json.loads(l) for l in (self.out / "log.jsonl").read_text().splitlines() if l.strip()]
        tr = [r for r in rows if r["kind"] == "train"]
        va = [r for r in rows if r["kind"] == "val"]
        line_plot(
            self.out / "curves.png",
            [
                ("training loss (total) vs step", {"loss": ([r["step"] for r in tr], [r["loss"] for r in tr])}, True),
                (
                    "validation PSNR (dB) vs step",
                    {"val PSNR": ([r["step"] for r in va], [r["val_psnr"] for r in va])},
                    False,
                ),
            ],
        )

    # ---------------------------------------------------------------- steps

    def _batches(self, epoch: int):
        n = len(self.train_set)
        g = torch.Generator().manual_seed(int(self.cfg["seed"]) * 1_000_003 + epoch)
        perm = torch.randperm(n, generator=g).tolist()
        perm = perm[: n - n % self.world][self.rank :: self.world]
        bs = self.cfg["train"]["batch_size"]
        return [perm[i : i + bs] for i in range(0, len(perm) - bs + 1, bs)] or [perm]

    def _to_device(self, batch):
        return {k: (v.to(self.device) if k in _TENSOR_KEYS else v) for k, v in batch.items()}

    def _sync_grads(self, params) -> None:
        """All-reduce (mean) gradients of modules outside DDP (critic, dual model)."""
        if self.world == 1:
            return
        for p in params:
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= self.world

    def train_step(self, batch: dict, epoch: int) -> dict:
        """One generator step, preceded by ``train.critic_steps`` critic steps after the warm-up.

        Returns the losses as Python floats (one device synchronisation);
        :meth:`fit` uses :meth:`_step`, which keeps them on the device until
        a logging interval.
        """
        return _floats([self._step(batch, epoch)])[0]

    def _step(self, batch: dict, epoch: int) -> dict:
        """:meth:`train_step` with the losses as detached 0-d tensors on the training device (no host read).

        As the official TTSR (loss/loss.py ``AdversarialLoss.forward``): the critic
        is updated first on the detached SR of this step, then the generator's
        adversarial term uses the updated critic.  During ``train.warmup_epochs``
        only the losses marked ``reconstruction`` (L1, FD, dual) are active.
        """
        warm = epoch < self.cfg["train"]["warmup_epochs"]
        active = [
            (n, l) for n, l in zip(self.loss_names, self.losses) if not warm or getattr(l, "reconstruction", False)
        ]
        out = self.model(batch["LR"], batch["LR_sr"], batch["Ref"], batch["Ref_sr"])
        res = {}
        adv_on = self.critic is not None and any(l is self.adv for _, l in active)
        if adv_on:
            self.critic.requires_grad_(True)
            fake = out["sr"].detach()
            for _ in range(self.cfg["train"]["critic_steps"]):
                ld = self.adv.critic_loss(self.critic, batch["HR"], fake)
                self.opt_d.zero_grad(set_to_none=True)
                ld.backward()
                self._sync_grads(list(self.critic.parameters()))
                self.opt_d.step()
            res["critic"] = ld.detach()
        if self.critic is not None:
            self.critic.requires_grad_(False)
        terms = {}
        for n, l in active:
            terms[n] = l(batch, out, self.net, self.critic) if l.needs_critic else l(batch, out, self.net)
        total = sum(terms.values())
        self.opt_g.zero_grad(set_to_none=True)
        total.backward()
        self._sync_grads(self.aux_params)
        self.opt_g.step()
        return {"loss": total.detach()} | {n: v.detach() for n, v in terms.items()} | res

    @torch.no_grad()
    def validate(self) -> tuple[float, float]:
        """Mean PSNR/SSIM (gray, range 255) over the validation set, one image at a time.

        Progress: a bar on a terminal, else a line every 2 s (never ``\\r`` frames in a log file),
        shown when both ``train.progress`` and ``train.val_progress`` are true, on rank 0 only.
        """
        from synxray._shared.progress import Progress

        self.net.eval()
        ps, ss = [], []
        t = self.cfg["train"]
        bar = Progress(
            len(self.val_set),
            f"validation (epoch {self.epoch})",
            "img",
            enabled=t["progress"] and t["val_progress"] and self.rank == 0,
        )
        for i in range(len(self.val_set)):
            b = self._to_device(default_collate([self.val_set[i]]))
            sr = self.net(b["LR"], b["LR_sr"], b["Ref"], b["Ref_sr"])["sr"]
            p, s = psnr_ssim(sr[0], b["HR"][0])
            ps.append(p)
            ss.append(s)
            bar.update(1)
        bar.close()
        self.net.train()
        self.val_per_image = list(zip(ps, ss))
        return float(np.mean(ps)), float(np.mean(ss))

    def _val_and_log(self) -> None:
        if self.val_set is None:
            return
        p, s = self.validate()
        best = p > self.best["psnr"]
        if best:
            self.best = {"psnr": p, "epoch": self.epoch, "step": self.step}
        self._log(
            {
                "kind": "val",
                "epoch": self.epoch,
                "step": self.step,
                "time_s": round(self.elapsed, 3),
                "val_psnr": p,
                "val_ssim": s,
            }
        )
        if self.rank == 0:  # every validation image, for paired comparisons between runs
            path = self.out / "val_per_image.csv"
            new = not path.exists()
            with open(path, "a", newline="") as f:
                w = csv.writer(f, lineterminator="\n")
                if new:
                    w.writerow(_VAL_COLUMNS)
                w.writerows(
                    [self.epoch, self.step, i, f"{a:.5f}", f"{b:.5f}"] for i, (a, b) in enumerate(self.val_per_image)
                )
        log.info(
            "epoch %d step %d: val PSNR %.3f dB SSIM %.4f%s", self.epoch, self.step, p, s, " (best)" if best else ""
        )
        return best

    def fit(self) -> dict:
        """Train until ``train.epochs`` or ``train.max_steps``; returns a summary dict."""
        from synxray._shared.progress import Progress

        t = self.cfg["train"]
        if self.rank == 0:  # the run's full config (loss forms, FD norm, ranges) beside its logs
            from synxray._shared.atomic import write_json

            write_json(self.out / "config.json", self.cfg)
        if not self.trainable:
            self.epoch = t["epochs"]
            self._val_and_log()
            self._save(best=True)
            return self.summary()
        max_steps = t["max_steps"]
        self.net.train()
        # a run resumed after it reached max_steps is finished: no further step, checkpoint or validation
        stopped = max_steps is not None and self.step >= max_steps
        sliced = False
        fit_start = time.perf_counter()
        while self.epoch < t["epochs"] and not stopped and not sliced:
            if hasattr(self.train_set, "set_epoch"):
                self.train_set.set_epoch(self.epoch)
            batches = self._batches(self.epoch)
            # a bar on a terminal, else a line every 2 s, ETA to the end of this epoch (or of max_steps)
            left = len(batches) if max_steps is None else min(len(batches), self.batch_pos + max_steps - self.step)
            bar = Progress(
                left,
                f"sr train epoch {self.epoch + 1}/{t['epochs']}",
                "step",
                initial=self.batch_pos,
                enabled=t["progress"] and self.rank == 0,
            )
            stopped, sliced = self._epoch_steps(batches, bar, max_steps, fit_start)
            bar.close()
            if stopped and self.batch_pos < len(batches):
                self._save(best=bool(self._val_and_log()))
                break
            if sliced and self.batch_pos < len(batches):
                self._save()  # no validation mid-epoch: the sliced run logs what the uninterrupted one does
                break
            self.epoch, self.batch_pos = self.epoch + 1, 0
            best = (
                self._val_and_log()
                if (self.epoch % t["val_every"] == 0 or self.epoch == t["epochs"] or stopped)
                else False
            )
            self._save(best=bool(best))
        self.plot()
        return self.summary()

    def _epoch_steps(self, batches, bar, max_steps, fit_start) -> tuple[bool, bool]:
        """Train on ``batches`` from ``self.batch_pos``; ``(stopped, sliced)``: ``max_steps`` reached, slice time up.

        Logs every ``train.log_every`` steps and checkpoints every ``train.checkpoint_every``.
        """
        t = self.cfg["train"]
        stopped = sliced = False
        # the losses stay on the device between logging intervals: one host read (a synchronisation) per
        # interval, checkpoint, stop or epoch end instead of one per loss term and step
        pending = []

        def flush():
            t1, c1 = time.perf_counter(), time.process_time()
            rows = _floats([r for _, r in pending])
            self.elapsed += time.perf_counter() - t1  # the device catching up belongs to the steps
            self.cpu += time.process_time() - c1
            self.step_losses.extend((s, r["loss"]) for (s, _), r in zip(pending, rows))
            if rows:
                bar.set_postfix(f"loss {rows[-1]['loss']:.4g}")
            pending.clear()
            return rows

        for b in range(self.batch_pos, len(batches)):
            t0, c0 = time.perf_counter(), time.process_time()
            batch = self._to_device(default_collate([self.train_set[i] for i in batches[b]]))
            res = self._step(batch, self.epoch)
            self.elapsed += time.perf_counter() - t0
            self.cpu += time.process_time() - c0
            self.step += 1
            self.batch_pos = b + 1
            pending.append((self.step, res))
            bar.update(1)
            stop_now = max_steps is not None and self.step >= max_steps
            ckpt = bool(t["checkpoint_every"]) and self.step % t["checkpoint_every"] == 0
            if self.step % t["log_every"] == 0 or stop_now or ckpt or b == len(batches) - 1:
                res = flush()[-1]
                if self.step % t["log_every"] == 0:
                    self._log(
                        {
                            "kind": "train",
                            "epoch": self.epoch,
                            "step": self.step,
                            "time_s": round(self.elapsed, 3),
                            "cpu_s": round(self.cpu, 3),
                        }
                        | res
                    )
            if stop_now:
                stopped = True
                break
            if ckpt:
                self._save()
            if t["time_limit_s"] is not None and self._time_up(time.perf_counter() - fit_start >= t["time_limit_s"]):
                flush()
                sliced = True  # a slice ends: checkpoint and exit; the next process resumes exactly here
                break
        flush()  # nothing is pending here unless the loop was left early
        return stopped, sliced

    def _time_up(self, mine: bool) -> bool:
        """Whether any rank's slice time is up (all ranks stop at the same step under DDP)."""
        if self.world == 1:
            return mine
        flag = torch.tensor([1.0 if mine else 0.0], device=self.device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        return bool(flag.item())

    def summary(self) -> dict:
        t = self.cfg["train"]
        done = self.epoch >= t["epochs"] or (t["max_steps"] is not None and self.step >= t["max_steps"])
        return {
            "out_dir": str(self.out),
            "finished": bool(done or not self.trainable),
            "epoch": self.epoch,
            "step": self.step,
            "train_time_s": round(self.elapsed, 2),
            "train_cpu_s": round(self.cpu, 2),
            "best_val_psnr": self.best["psnr"],
            "best_epoch": self.best["epoch"],
            "best_step": self.best["step"],
        }


def train(cfg: dict, datasets: dict | None = None) -> dict:
    """Train from a validated config; under ``torchrun`` each process calls this."""
    tr = Trainer(cfg, datasets)
    try:
        return tr.fit()
    finally:
        if tr.world > 1 and dist.is_initialized():
            dist.destroy_process_group()

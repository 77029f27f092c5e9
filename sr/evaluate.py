"""Evaluation: PSNR/SSIM per degradation kernel (thesis Tables 11/12), SR and spectrum panels, inference.

Tables are written as Markdown and CSV; panels as PNG (thesis Figures 5-3, 6-10):
one row per test image with GT, LR, bicubic and each model, and the same row
as centred log-magnitude spectra.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from synxray.sr.archs import build_network
from synxray.sr.data import make_sample
from synxray.sr.metrics import METRICS, all_metrics, to_uint8
from synxray.sr.train import load_checkpoint, resolve_device

__all__ = ["load_model", "evaluate", "write_table", "save_panels", "infer", "infer_memory", "infer_tiles"]


def _checkpoint_network(path, ck) -> dict:
    """The network options of a checkpoint's config, checked; file paths in it are dropped.

    A checkpoint must not choose which files are read: its weights travel in
    ``ck["model"]``, so ``vgg19_weights`` (a path in the config) is removed
    (the LTE's weights are part of the state dict and overwrite any init).
    """
    cfg = ck.get("config")
    net = cfg.get("network") if isinstance(cfg, dict) else None
    if not isinstance(net, dict) or not isinstance(net.get("type"), str):
        raise ValueError(
            f"{path}: the checkpoint's config has no network section with a 'type'; "
            "use a last.pt or best.pt written by 'synxray sr train'"
        )
    return net


def _stack_len(state: dict, prefix: str) -> int:
    """Modules stored under ``prefix`` (``"sfe."``: ``sfe.0``, ``sfe.1``, ...): distinct integer indices."""
    return len({k[len(prefix) :].split(".", 1)[0] for k in state if k.startswith(prefix)} - {""})


def _weight_sizes(typ: str, state: dict) -> dict:
    """Architecture sizes read off a state dict's keys and shapes: ``{option: (value, evidence)}``.

    Only the networks :func:`load_model` builds from checkpoints are read; others give ``{}``.
    """

    def first(key):
        t = state.get(key)
        return None if t is None or t.dim() < 2 else t

    out = {}
    if typ == "TTSR" and first("head.0.weight") is not None:
        w = first("head.0.weight")
        out["n_feats"] = (int(w.shape[0]), f"weight 'head.0.weight' has shape {tuple(w.shape)}")
        out["in_channels"] = (int(w.shape[1]), f"weight 'head.0.weight' has shape {tuple(w.shape)}")
        stages = [max(0, _stack_len(state, f"{m}.") - 1) for m in ("sfe", "rb11", "rb21", "rb31")]
        out["n_res_blocks"] = (stages, f"the weights hold {stages} residual blocks per stage")
    elif typ == "RCAN" and first("head.weight") is not None:
        w = first("head.weight")
        out["n_feats"] = (int(w.shape[0]), f"weight 'head.weight' has shape {tuple(w.shape)}")
        out["in_channels"] = (int(w.shape[1]), f"weight 'head.weight' has shape {tuple(w.shape)}")
        groups = max(0, _stack_len(state, "body.") - 1)
        out["n_resgroups"] = (groups, f"the weights hold {groups} residual groups")
        if groups:
            blocks = max(0, _stack_len(state, "body.0.body.") - 1)
            out["n_resblocks"] = (blocks, f"the weights hold {blocks} blocks per group")
    elif typ == "RRDBNet" and first("first.weight") is not None:
        w = first("first.weight")
        out["n_feats"] = (int(w.shape[0]), f"weight 'first.weight' has shape {tuple(w.shape)}")
        out["in_channels"] = (int(w.shape[1]), f"weight 'first.weight' has shape {tuple(w.shape)}")
        blocks = _stack_len(state, "body.")
        out["n_blocks"] = (blocks, f"the weights hold {blocks} RRDB blocks")
    return out


def _check_sizes(path, net: dict, state) -> None:
    """Compare a checkpoint's network options with its weights, then with :data:`sr.config.ARCH_LIMITS`.

    Runs on the options and the stored tensors alone, before any network (even on the meta device) is built.
    """
    import inspect

    from synxray.sr.archs import ARCHS
    from synxray.sr.config import check_arch_sizes

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: the checkpoint's model is not a state dict of tensors; the file is damaged")
    try:
        params = inspect.signature(ARCHS.get(net["type"]).__init__).parameters
    except ValueError as exc:
        raise ValueError(f"{path}: the checkpoint's network config is invalid ({exc})") from None
    for key, (got, evidence) in _weight_sizes(net["type"], state).items():
        want = net.get(key, params[key].default if key in params else None)
        if isinstance(want, tuple):
            want = list(want)
        if not isinstance(want, (int, list)) or isinstance(want, bool):
            continue  # not a size: check_arch_sizes names it below
        if want != got:
            raise ValueError(
                f"{path}: {evidence} but the config needs network.{key}={str(want)[:60]}; the file is damaged or edited"
            )
    try:
        check_arch_sizes(net, "network")
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def _check_state(path, meta_net, state) -> None:
    """Compare a checkpoint's state dict with the network its config describes (built on the meta device)."""
    from synxray._shared.memory import check_memory

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: the checkpoint's model is not a state dict of tensors; the file is damaged")
    want = meta_net.state_dict()
    missing, extra = sorted(set(want) - set(state)), sorted(set(state) - set(want))
    if missing or extra:
        first = (missing or extra)[0]
        raise ValueError(
            f"{path}: the checkpoint's weights do not match its network config ({len(missing)} missing, "
            f"{len(extra)} unexpected, first {first!r}); the file is damaged or edited"
        )
    for k, t in want.items():
        if tuple(state[k].shape) != tuple(t.shape):
            raise ValueError(
                f"{path}: weight {k!r} has shape {tuple(state[k].shape)} but the config needs "
                f"{tuple(t.shape)}; the file is damaged or edited"
            )
    check_memory(
        float(sum(t.numel() * t.element_size() for t in want.values())) * 2,
        f"{path}: the network",
        "the checkpoint's config describes a network too large to build",
    )


def load_model(path, device="cpu"):
    """Network from a training checkpoint, in eval mode on ``device``; returns ``(net, config)``.

    ``path=None`` loads the shipped default model (:func:`sr.pretrained.load_default`, its
    file's sha256 checked; ``config`` is then ``{"name", "network"}`` only).
    The config is checked before anything is allocated: the network is first
    built on PyTorch's ``meta`` device (no memory) and its parameter names and
    shapes compared with the stored weights.  Paths inside the config
    (``network.vgg19_weights``) are ignored: a checkpoint never picks the files
    that are read.
    """
    if path is None:
        from synxray.sr.pretrained import load_default

        return load_default(device)
    device = resolve_device(device) if isinstance(device, str) else device
    ck = load_checkpoint(path, "cpu")
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"{path} is not an sr training checkpoint (no model/config)")
    from synxray.sr.config import stored_config

    _checkpoint_network(path, ck)
    ck["config"] = stored_config(ck["config"])  # legacy runs: the forms they were trained with
    ck["config"]["network"].pop("vgg19_weights", None)  # a path the checkpoint names is never opened
    lg = logging.getLogger("sr")
    level = lg.level
    lg.setLevel(logging.ERROR)  # the random-init notice does not apply: weights come from the checkpoint
    _check_sizes(path, ck["config"]["network"], ck["model"])
    try:
        try:
            with torch.device("meta"):
                meta_net = build_network(dict(ck["config"]["network"]))
        except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"{path}: the checkpoint's network config is invalid ({msg})") from None
        _check_state(path, meta_net, ck["model"])
        net = build_network(dict(ck["config"]["network"]))
    finally:
        lg.setLevel(level)
    net.load_state_dict(ck["model"])
    return net.to(device).eval(), ck["config"]


@torch.no_grad()
def predict(net, sample: dict, device) -> np.ndarray:
    """SR uint8 (H, W) for one sample dict (tensors (1, h, w))."""
    b = {k: v.to(device) for k, v in default_collate([sample]).items() if isinstance(v, torch.Tensor)}
    return to_uint8(net(b["LR"], b["LR_sr"], b["Ref"], b["Ref_sr"])["sr"][0])


def evaluate(nets: dict, dataset, device="cpu", keep: int = 0, limit: int | None = None, progress=None) -> dict:
    """PSNR/SSIM of each network over a dataset, per image and averaged.

    Parameters
    ----------
    nets : dict name -> nn.Module
    dataset : Dataset of sample dicts
    keep : int
        Keep the first ``keep`` predictions (uint8) for panels.
    limit : int, optional
        Only the first ``limit`` images.
    progress : callable, optional
        Called with no argument after each image (all networks), e.g. a tqdm bar's ``update``.

    Returns
    -------
    dict name -> {"psnr", "ssim", "psnr_y", "ssim_y", "n", "images", "per_image"}
        Means of :data:`sr.metrics.METRICS` over the images; ``per_image`` lists one dict
        of those metrics per image, in dataset order.
    """
    device = resolve_device(device) if isinstance(device, str) else device
    n = len(dataset) if limit is None else min(int(limit), len(dataset))
    res = {name: {"per_image": [], "images": []} for name in nets}
    for i in range(n):
        s = dataset[i]
        hr8 = to_uint8(s["HR"])
        for name, net in nets.items():
            sr8 = predict(net, s, device)
            res[name]["per_image"].append(all_metrics(sr8, hr8))
            if i < keep:
                res[name]["images"].append(sr8)
        if progress is not None:
            progress()
    out = {}
    for name, r in res.items():
        out[name] = {m: float(np.mean([x[m] for x in r["per_image"]])) if n else float("nan") for m in METRICS}
        out[name] |= {"n": n, "images": r["images"], "per_image": r["per_image"]}
    return out


def _fmt(v, digits):
    return "inf" if v == float("inf") else f"{v:.{digits}f}"


def write_table(
    table: dict, out_dir, stem: str = "results", title: str = "", levels: dict | None = None
) -> tuple[Path, Path]:
    """Write evaluation tables as ``stem.md``, ``stem.csv`` and the per-image ``stem_per_image.csv`` (atomically).

    Parameters
    ----------
    table : dict
        ``{kernel: {method: {psnr, ssim, psnr_y, ssim_y, n[, per_image]}}}`` (one reference level), or
        ignored when ``levels`` is given.
    levels : dict, optional
        ``{level label: table}``, e.g. ``{"L1": ..., "L2": ...}``; the first is the headline.

    The Markdown has, per level, methods x kernels of gray PSNR/SSIM (SPEC 7) and of the
    TTSR code's Y-channel PSNR/SSIM.  The CSV has one row per (method, kernel, level) with
    every metric; the per-image CSV one row per (method, kernel, level, image index).
    """
    from synxray._shared.atomic import write_text

    levels = levels if levels is not None else {"all": table}
    out = Path(out_dir)
    lines = [f"### {title}", ""] if title else []
    rows = [["method", "kernel", "level", "psnr", "ssim", "psnr_y", "ssim_y", "n"]]
    per = [["method", "kernel", "level", "index", "psnr", "ssim", "psnr_y", "ssim_y"]]
    for li, (lev, tab) in enumerate(levels.items()):
        kernels = list(tab)
        methods = list(next(iter(tab.values())))
        n = tab[kernels[0]][methods[0]]["n"]
        if len(levels) > 1 or lev != "all":
            lines += [f"#### Reference level {lev}" + (" (headline)" if li == 0 else ""), ""]
        for what, (a, b) in (
            ("gray PSNR (dB) / SSIM, data range 255 (SPEC 7)", ("psnr", "ssim")),
            ("Y-channel PSNR (dB) / SSIM as the TTSR code (11x11 Gaussian SSIM)", ("psnr_y", "ssim_y")),
        ):
            lines += [
                f"{what}, mean over {n} test images:",
                "",
                "| Method | " + " | ".join(kernels) + " |",
                "|---|" + "---|" * len(kernels),
            ]
            for m in methods:
                lines.append(
                    f"| {m} | " + " | ".join(f"{_fmt(tab[k][m][a], 3)}/{_fmt(tab[k][m][b], 4)}" for k in kernels) + " |"
                )
            lines.append("")
        for k in kernels:
            for m in methods:
                r = tab[k][m]
                rows.append([m, k, lev] + [_fmt(r[x], 5) for x in METRICS] + [r["n"]])
                for i, x in enumerate(r.get("per_image", [])):
                    per.append([m, k, lev, i] + [_fmt(x[c], 5) for c in METRICS])

    def csv_text(table_rows):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(table_rows)
        return buf.getvalue()

    md, cv, pi = out / f"{stem}.md", out / f"{stem}.csv", out / f"{stem}_per_image.csv"
    write_text(md, "\n".join(lines).rstrip("\n") + "\n")
    write_text(cv, csv_text(rows))
    write_text(pi, csv_text(per))
    return md, cv


def save_panels(result: dict, dataset, out_dir, stem: str = "panel") -> list[Path]:
    """SR panel and magnitude-spectrum panel PNGs from :func:`evaluate` output with ``keep > 0``."""
    from synxray.sr.plot import magnitude_spectrum, panel

    out = Path(out_dir)
    names = list(result)
    rows, specs = [], []
    for i in range(len(result[names[0]]["images"])):
        s = dataset[i]
        hr8, lr8 = to_uint8(s["HR"]), to_uint8(s["LR"])
        lr_big = np.kron(lr8, np.ones((hr8.shape[0] // lr8.shape[0], hr8.shape[1] // lr8.shape[1]), np.uint8))
        row = (
            [("GT", hr8), ("LR", lr_big)] + [(n, result[n]["images"][i]) for n in names] + [("Ref", to_uint8(s["Ref"]))]
        )
        rows.append(row)
        f = hr8.shape[0] // lr8.shape[0], hr8.shape[1] // lr8.shape[1]
        lr_ms = np.kron(magnitude_spectrum(lr8), np.ones(f, np.uint8))  # the LR's own spectrum, enlarged
        specs.append(
            [("GT MS", magnitude_spectrum(hr8)), ("LR MS", lr_ms)]
            + [(f"{lab} MS", magnitude_spectrum(im)) for lab, im in row[2:-1]]
        )
    paths = [out / f"{stem}_sr.png", out / f"{stem}_spectrum.png"]
    panel(paths[0], rows)
    panel(paths[1], specs)
    return paths


def infer_memory(lr_shape, ref_shape, chunk: int | None = 1024) -> float:
    """Estimated peak bytes of :func:`infer` for full-size TTSR (an upper bound for the smaller models).

    Float32 terms, with ``P = 16 h w`` output pixels, ``Pr = Hr Wr`` reference
    pixels, ``L = h w`` query and ``Lr = Pr / 16`` key positions of the search:

    - ``3072 P``: about 12 live 64-channel maps at the output size (LTE level 1
      of ``LR_sr``, the x4 trunk, the transferred texture ``T1``);
    - ``768 Pr``: the reference's level-1 LTE maps;
    - ``9216 (L + Lr)``: the unfolded, normalised 3x3 x 256-channel patches of
      the relevance search (queries and keys);
    - ``4 Lr chunk``: one block of the relevance matrix (``L`` columns when
      ``chunk`` is None: the dense search).

    For a 128 x 128 LR with a 512 x 512 reference this gives 1.28 GiB; the
    measured peak is 1.16 GiB resident (bench/sr_infer_memory.py, chunk 1024).
    """
    h, w = (float(v) for v in lr_shape)
    hr_, wr_ = (float(v) for v in ref_shape)
    P, Pr, L = 16.0 * h * w, hr_ * wr_, h * w
    Lr = Pr / 16.0
    block = L if chunk is None else min(float(chunk), L)
    return 3072.0 * P + 768.0 * Pr + 9216.0 * (L + Lr) + 4.0 * Lr * block


def infer_tiles(lr_shape, tile: int | None = 128, overlap: int = 16) -> list[tuple[slice, slice, slice, slice]]:
    """Tiles of an LR image for :func:`infer`: ``[(rows, cols, out_rows, out_cols), ...]`` in raster order.

    The LR image is cut into cores of ``tile x tile`` pixels (smaller at the right and
    bottom edges); each core is processed with ``overlap`` more LR pixels on every side
    (clipped at the image border) and only the core's x4 region is kept.  ``rows``/``cols``
    slice the padded tile out of the LR image, ``out_rows``/``out_cols`` the core out of the
    tile's x4 output.  ``tile=None``, or an image no larger than ``tile``, is one tile.
    """
    h, w = (int(v) for v in lr_shape)
    if tile is None or (h <= tile and w <= tile):
        return [(slice(0, h), slice(0, w), slice(0, 4 * h), slice(0, 4 * w))]
    out = []
    for y in range(0, h, tile):
        for x in range(0, w, tile):
            y0, x0 = max(0, y - overlap), max(0, x - overlap)
            y1, x1 = min(h, y + tile + overlap), min(w, x + tile + overlap)
            cy, cx = min(h, y + tile) - y, min(w, x + tile) - x
            out.append(
                (
                    slice(y0, y1),
                    slice(x0, x1),
                    slice(4 * (y - y0), 4 * (y - y0 + cy)),
                    slice(4 * (x - x0), 4 * (x - x0 + cx)),
                )
            )
    return out


@torch.no_grad()
def infer(
    net, lr8: np.ndarray, ref8: np.ndarray, device="cpu", tile: int | None = None, overlap: int = 16, progress=None
) -> np.ndarray:
    """SR uint8 (4h, 4w) of a uint8 LR (h, w) with a uint8 reference (Hr, Wr), sides multiples of 4.

    ``LR_sr`` and ``Ref_sr`` are made with PIL bicubic as in training.  An LR image larger
    than ``tile`` pixels on a side is processed in tiles (:func:`infer_tiles`) with
    ``overlap`` LR pixels of context on each side, which bounds the memory; the result
    then differs slightly from one whole-image pass (RCAN's channel attention averages over
    its input, TTSR searches the whole reference for every tile).  ``tile=None`` (the
    default) is one pass; ``synxray sr infer`` uses tiles of 128.
    The memory of the largest tile (:func:`infer_memory`) is checked before any allocation.

    Parameters
    ----------
    progress : callable, optional
        Called as ``progress(done, total)`` after each tile.
    """
    if ref8.shape[0] % 4 or ref8.shape[1] % 4:
        raise ValueError(f"reference sides must be multiples of 4, got {ref8.shape}")
    from synxray._shared.memory import check_memory

    h, w = lr8.shape[:2]
    tiles = infer_tiles((h, w), tile, overlap)
    th = max(t[0].stop - t[0].start for t in tiles)
    tw = max(t[1].stop - t[1].start for t in tiles)
    check_memory(
        infer_memory((th, tw), ref8.shape[:2], getattr(net, "chunk", 1024)) + 16.0 * h * w,
        f"super-resolving a {h} rows x {w} columns LR image with a {ref8.shape[0]} x {ref8.shape[1]} reference"
        + (f" in {len(tiles)} tiles of {th} x {tw}" if len(tiles) > 1 else ""),
        "crop the LR image (and the reference) into smaller tiles, or set SYNXRAY_MEMORY_LIMIT",
    )
    device = resolve_device(device) if isinstance(device, str) else device
    out = np.empty((4 * h, 4 * w), np.uint8)
    for i, (rs, cs, ors, ocs) in enumerate(tiles):
        part = np.ascontiguousarray(lr8[rs, cs])
        dummy = np.zeros((4 * part.shape[0], 4 * part.shape[1]), np.uint8)
        s = make_sample(dummy, ref8, lr8=part)  # HR unused; LR_sr = PIL bicubic of the tile
        sr = predict(net, s, device)
        y, x = 4 * rs.start, 4 * cs.start  # the tile's origin in the output
        out[y + ors.start : y + ors.stop, x + ocs.start : x + ocs.stop] = sr[ors, ocs]
        if progress is not None:
            progress(i + 1, len(tiles))
    return out

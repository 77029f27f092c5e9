"""Evaluation: PSNR/SSIM per degradation kernel (thesis Tables 11/12), SR and spectrum panels, inference.

Tables are written as Markdown and CSV; panels as PNG (thesis Figures 5-3, 6-10):
one row per test image with GT, LR, bicubic and each model, and the same row
as centred log-magnitude spectra.
"""

from __future__ import annotations

import csv
import io
import logging
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from synxray.sr.archs import build_network
from synxray.sr.data import PairDataset, make_sample
from synxray.sr.metrics import METRICS, all_metrics, to_uint8
from synxray.sr.train import load_checkpoint, resolve_device

__all__ = ["load_model", "evaluate", "kernel_table", "write_table", "save_panels", "infer"]


def load_model(path, device="cpu"):
    """Network from a training checkpoint, in eval mode on ``device``; returns ``(net, config)``."""
    device = resolve_device(device) if isinstance(device, str) else device
    ck = load_checkpoint(path, "cpu")
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"{path} is not an sr training checkpoint (no model/config)")
    lg = logging.getLogger("sr")
    level = lg.level
    lg.setLevel(logging.ERROR)  # the random-init notice does not apply: weights come from the checkpoint
    try:
        net = build_network(ck["config"]["network"])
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


def kernel_table(nets: dict, hr, ref, kernels, device="cpu", keep: int = 0) -> dict:
    """``{kernel: evaluate(...)}`` with LR made from the uint8 views ``hr``/``ref`` by each kernel."""
    return {k: evaluate(nets, PairDataset(hr, ref, None, 1, (k,)), device, keep) for k in kernels}


def _fmt(v, digits):
    return "inf" if v == float("inf") else f"{v:.{digits}f}"


def write_table(table: dict, out_dir, stem: str = "results", title: str = "", levels: dict | None = None) -> tuple[Path, Path]:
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
    from synxray.atomic import write_text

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
        for what, (a, b) in (("gray PSNR (dB) / SSIM, data range 255 (SPEC 7)", ("psnr", "ssim")),
                             ("Y-channel PSNR (dB) / SSIM as the TTSR code (11x11 Gaussian SSIM)", ("psnr_y", "ssim_y"))):
            lines += [f"{what}, mean over {n} test images:", "",
                      "| Method | " + " | ".join(kernels) + " |", "|---|" + "---|" * len(kernels)]
            for m in methods:
                lines.append(f"| {m} | " + " | ".join(f"{_fmt(tab[k][m][a], 3)}/{_fmt(tab[k][m][b], 4)}" for k in kernels) + " |")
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
        row = [("GT", hr8), ("LR", lr_big)] + [(n, result[n]["images"][i]) for n in names] + [("Ref", to_uint8(s["Ref"]))]
        rows.append(row)
        f = hr8.shape[0] // lr8.shape[0], hr8.shape[1] // lr8.shape[1]
        lr_ms = np.kron(magnitude_spectrum(lr8), np.ones(f, np.uint8))  # the LR's own spectrum, enlarged
        specs.append([("GT MS", magnitude_spectrum(hr8)), ("LR MS", lr_ms)]
                     + [(f"{lab} MS", magnitude_spectrum(im)) for lab, im in row[2:-1]])
    paths = [out / f"{stem}_sr.png", out / f"{stem}_spectrum.png"]
    panel(paths[0], rows)
    panel(paths[1], specs)
    return paths


@torch.no_grad()
def infer(net, lr8: np.ndarray, ref8: np.ndarray, device="cpu") -> np.ndarray:
    """SR uint8 (4h, 4w) of a uint8 LR (h, w) with a uint8 reference (Hr, Wr), sides multiples of 4.

    ``LR_sr`` and ``Ref_sr`` are made with PIL bicubic as in training.
    """
    if ref8.shape[0] % 4 or ref8.shape[1] % 4:
        raise ValueError(f"reference sides must be multiples of 4, got {ref8.shape}")
    hr_shape = (lr8.shape[0] * 4, lr8.shape[1] * 4)
    dummy = np.zeros(hr_shape, np.uint8)
    s = make_sample(dummy, ref8, lr8=lr8)  # HR unused; LR_sr = PIL bicubic of lr8
    device = resolve_device(device) if isinstance(device, str) else device
    return predict(net, s, device)

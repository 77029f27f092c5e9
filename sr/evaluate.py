"""Evaluation: PSNR/SSIM per degradation kernel (thesis Tables 11/12), SR and spectrum panels, inference.

Tables are written as Markdown and CSV; panels as PNG (thesis Figures 5-3, 6-10):
one row per test image with GT, LR, bicubic and each model, and the same row
as centred log-magnitude spectra.
"""

from __future__ import annotations

import csv
import logging
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from synxray.sr.archs import build_network
from synxray.sr.data import PairDataset, make_sample
from synxray.sr.metrics import psnr_ssim, to_uint8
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


def evaluate(nets: dict, dataset, device="cpu", keep: int = 0) -> dict:
    """Mean PSNR/SSIM of each network over a dataset.

    Parameters
    ----------
    nets : dict name -> nn.Module
    dataset : Dataset of sample dicts
    keep : int
        Keep the first ``keep`` predictions (uint8) for panels.

    Returns
    -------
    dict name -> {"psnr", "ssim", "n", "images"}
    """
    device = resolve_device(device) if isinstance(device, str) else device
    res = {n: {"psnr": [], "ssim": [], "images": []} for n in nets}
    for i in range(len(dataset)):
        s = dataset[i]
        hr8 = to_uint8(s["HR"])
        for name, net in nets.items():
            sr8 = predict(net, s, device)
            p, q = psnr_ssim(sr8, hr8)
            res[name]["psnr"].append(p)
            res[name]["ssim"].append(q)
            if i < keep:
                res[name]["images"].append(sr8)
    return {n: {"psnr": float(np.mean(r["psnr"])), "ssim": float(np.mean(r["ssim"])), "n": len(r["psnr"]),
                "images": r["images"]} for n, r in res.items()}


def kernel_table(nets: dict, hr, ref, kernels, device="cpu", keep: int = 0) -> dict:
    """``{kernel: evaluate(...)}`` with LR made from the uint8 views ``hr``/``ref`` by each kernel."""
    return {k: evaluate(nets, PairDataset(hr, ref, None, 1, (k,)), device, keep) for k in kernels}


def write_table(table: dict, out_dir, stem: str = "results", title: str = "") -> tuple[Path, Path]:
    """Write ``{kernel: {method: {psnr, ssim, n}}}`` as ``stem.md`` (methods x kernels, PSNR/SSIM) and ``stem.csv``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kernels = list(table)
    methods = list(next(iter(table.values())))
    lines = ([f"### {title}", ""] if title else []) + ["| Method | " + " | ".join(kernels) + " |",
                                                        "|---|" + "---|" * len(kernels)]
    for m in methods:
        lines.append(f"| {m} | " + " | ".join(f"{table[k][m]['psnr']:.3f}/{table[k][m]['ssim']:.4f}" for k in kernels) + " |")
    n = table[kernels[0]][methods[0]]["n"]
    lines += ["", f"PSNR (dB) / SSIM, gray, data range 255, mean over {n} test images."]
    md, cv = out / f"{stem}.md", out / f"{stem}.csv"
    md.write_text("\n".join(lines) + "\n")
    with open(cv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "kernel", "psnr", "ssim", "n"])
        for k in kernels:
            for m in methods:
                w.writerow([m, k, f"{table[k][m]['psnr']:.4f}", f"{table[k][m]['ssim']:.5f}", table[k][m]["n"]])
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

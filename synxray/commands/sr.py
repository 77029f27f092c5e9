"""``synxray sr``: train, evaluate and run the super-resolution networks (thin over :mod:`sr`)."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from synxray.commands import UsageError, save_png_atomic


def add_parser(sub) -> None:
    p = sub.add_parser("sr", help="super-resolution: train, eval, infer (TTSR, TTSR-FD, TTSR-DMK, RCAN, ESRGAN)")
    s = p.add_subparsers(dest="sr_command", required=True)
    t = s.add_parser("train", help="train from a YAML config (torchrun -m synxray.cli sr train ... for DDP)")
    t.add_argument("config", help="experiment YAML, e.g. sr/configs/ttsr_fd.yaml")
    t.add_argument("overrides", nargs="*", help="dotted overrides, e.g. train.epochs=3 train.resume=auto")
    t.set_defaults(func=run_train)
    e = s.add_parser("eval", help="PSNR/SSIM per degradation kernel, tables and panels")
    e.add_argument("--checkpoint", action="append", required=True, help="checkpoint .pt (repeat for several methods)")
    e.add_argument("--data", required=True,
                   help="a 'synxray dataset' folder (its test split), a folder with manifest.jsonl, "
                        "or 'rendered' for the checkpoint config's held-out test views")
    e.add_argument("--kernels", default="pil_bicubic,pil_nearest,pil_bilinear,cv_cubic,cv_linear",
                   help="comma-separated degradation kernels (default all five)")
    e.add_argument("-o", "--output", default="sr_eval", help="output folder (default sr_eval)")
    e.add_argument("--panels", type=int, default=3, help="test images in the PNG panels (default 3; 0: none)")
    e.add_argument("--device", default="auto", help="torch device (default: cuda if present, else cpu)")
    e.set_defaults(func=run_eval)
    i = s.add_parser("infer", help="super-resolve one LR image with a reference")
    i.add_argument("--checkpoint", required=True)
    i.add_argument("--lr", required=True, help="LR image (8-bit gray or converted to gray)")
    i.add_argument("--ref", help="reference image, sides multiples of 4 (needed by TTSR models)")
    i.add_argument("-o", "--output", required=True, help="output PNG")
    i.add_argument("--device", default="auto")
    i.set_defaults(func=run_infer)


def _logging():
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)


def run_train(args) -> int:
    from synxray.sr.config import load_config
    from synxray.sr.train import train

    _logging()
    cfg = load_config(args.config, args.overrides)
    summary = train(cfg)
    print(json.dumps(summary))
    return 0


def _read_gray(path) -> np.ndarray:
    from PIL import Image

    if not Path(path).is_file():
        raise UsageError(f"image {path} not found")
    try:
        return np.asarray(Image.open(path).convert("L"))
    except Exception:
        raise UsageError(f"{path} is not a readable image") from None


def run_eval(args) -> int:
    from synxray.degrade import KERNELS
    from synxray.sr.archs import Bicubic
    from synxray.sr.data import PairDataset, open_folder, synxray_s
    from synxray.sr.evaluate import evaluate, load_model, save_panels, write_table

    _logging()
    kernels = [k.strip() for k in args.kernels.split(",") if k.strip()]
    for k in kernels:
        if k not in KERNELS:
            raise UsageError(f"unknown kernel {k!r}; choose from {', '.join(KERNELS)}")
    nets, cfg = {"Bicubic": Bicubic()}, None
    for c in args.checkpoint:
        net, cfg = load_model(c, args.device)
        nets[str(cfg["name"])] = net
    if args.data == "rendered":
        d = cfg["data"]
        sets = synxray_s(d["source"], d["volume_size"], d["image_size"], d["n_train"], d["n_val"], d["n_test"], d["seed"], d["cache_dir"])
        hr, ref, _ = sets["test"]
        datasets = {k: PairDataset(hr, ref, None, 1, (k,)) for k in kernels}
    else:
        datasets = {k: open_folder(args.data, "test", k) for k in kernels}
    table = {}
    for k in kernels:
        t0 = time.perf_counter()
        table[k] = evaluate(nets, datasets[k], args.device, keep=args.panels)
        print(f"{k}: " + ", ".join(f"{n} {r['psnr']:.3f}/{r['ssim']:.4f}" for n, r in table[k].items())
              + f"  ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
        if args.panels:
            save_panels(table[k], datasets[k], args.output, f"panel_{k}")
    md, cv = write_table(table, args.output, "results", "PSNR/SSIM per degradation kernel")
    print(md.read_text())
    print(f"wrote {md} and {cv}")
    return 0


def run_infer(args) -> int:
    from synxray.sr.evaluate import infer, load_model

    _logging()
    net, _ = load_model(args.checkpoint, args.device)
    lr8 = _read_gray(args.lr)
    if args.ref is None:
        if getattr(net, "uses_ref", False):
            raise UsageError("this model is reference-based: pass --ref IMG")
        ref8 = np.zeros((4, 4), np.uint8)
    else:
        ref8 = _read_gray(args.ref)
    t0 = time.perf_counter()
    sr8 = infer(net, lr8, ref8, args.device)
    dt = time.perf_counter() - t0
    save_png_atomic(args.output, sr8)
    print(f"wrote {args.output} ({sr8.shape[0]}x{sr8.shape[1]}) in {dt:.2f} s")
    return 0

"""``synxray sr``: train, evaluate and run the super-resolution networks (thin over :mod:`sr`)."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from synxray.commands import UsageError
from synxray.degrade import KERNELS


def add_parser(sub) -> None:
    p = sub.add_parser("sr", help="super-resolution: train, eval, infer (TTSR, TTSR-FD, TTSR-DMK, RCAN, ESRGAN)")
    s = p.add_subparsers(dest="sr_command", required=True)
    t = s.add_parser("train", help="train from a YAML config (torchrun -m synxray.cli sr train ... for DDP)")
    t.add_argument("config", help="experiment YAML, e.g. sr/configs/ttsr_fd.yaml")
    t.add_argument("overrides", nargs="*", help="dotted overrides, e.g. train.epochs=3 train.resume=auto")
    t.set_defaults(func=run_train)
    e = s.add_parser("eval", help="PSNR/SSIM per degradation kernel, tables and panels")
    e.add_argument("--checkpoint", action="append", required=True, help="checkpoint .pt (repeat for several methods)")
    e.add_argument(
        "--data",
        required=True,
        help="a 'synxray dataset' folder (its test split), a folder with manifest.jsonl, "
        "or 'rendered' for the checkpoint config's held-out test views",
    )
    e.add_argument(
        "--kernels",
        default="pil_bicubic,pil_nearest,pil_bilinear,cv_cubic,cv_linear",
        help="comma-separated degradation kernels (default all five)",
    )
    e.add_argument(
        "--levels",
        default=None,
        help="comma-separated reference levels of a RefSR test split, e.g. 1,2 (default all; L1 is the headline)",
    )
    e.add_argument("--limit", type=int, default=None, help="evaluate only the first N test images per kernel and level")
    e.add_argument("-o", "--output", default="sr_eval", help="output folder (default sr_eval)")
    e.add_argument("--panels", type=int, default=3, help="test images in the PNG panels (default 3; 0: none)")
    e.add_argument("--device", default="auto", help="torch device (default: cuda if present, else cpu)")
    e.set_defaults(func=run_eval)
    i = s.add_parser(
        "infer",
        help="super-resolve an image x4 (the shipped default model, or a trained checkpoint)",
        description="Super-resolve IMAGE x4.  Without --checkpoint the shipped default model is used "
        "(a small RCAN trained on views of the example chest CT, sr/pretrained.py).  With --degrade "
        "KERNEL, IMAGE is the high-resolution image: it is reduced x4 with KERNEL, super-resolved, and a "
        "panel LR | bicubic | SR | HR with each one's PSNR/SSIM against HR is written beside -o.",
    )
    i.add_argument(
        "image",
        nargs="?",
        help="input image, the LR (or the HR with --degrade): PNG, TIFF, JPEG or a DICOM radiograph, "
        "read as 8-bit gray as 'synxray dataset xray' reads radiographs",
    )
    i.add_argument("--lr", help="the LR input image (the older spelling of IMAGE; not with --degrade)")
    i.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint .pt written by 'synxray sr train' (last.pt or best.pt); default: the shipped default model",
    )
    i.add_argument(
        "--ref",
        help="reference image, sides multiples of 4, for reference-based (TTSR) models; default: the nearest "
        "bundled reference view (largest correlation of 32x32 thumbnails)",
    )
    i.add_argument(
        "--degrade",
        metavar="KERNEL",
        choices=KERNELS,
        help=f"IMAGE is HR: make its LR x4 with KERNEL ({', '.join(KERNELS)}), super-resolve it and write the "
        "panel <output name>_panel.png; sides are cropped to multiples of 4",
    )
    i.add_argument(
        "--size",
        type=int,
        default=None,
        help="resize IMAGE to N x N first (PIL bicubic, as 'synxray dataset xray' does), e.g. 512",
    )
    i.add_argument(
        "--tile",
        type=int,
        default=128,
        help="process the LR image in tiles of this side (with 16 pixels of overlap) to bound memory and "
        "report progress; 0: one pass (default 128)",
    )
    i.add_argument(
        "-o",
        "--output",
        required=True,
        help="output image; the suffix names the format: .png, .tif/.tiff, .jpg/.jpeg (lossy), .npy",
    )
    i.add_argument("--device", default="auto", help="torch device: auto (cuda if present, else cpu), cpu, cuda:0, ...")
    i.set_defaults(func=run_infer)


def _logging():
    """INFO to stderr on rank 0 only: under torchrun the other ranks log warnings and errors."""
    import os

    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("sr").setLevel(logging.INFO if rank == 0 else logging.WARNING)


def run_train(args) -> int:
    import os

    from synxray.sr.config import load_config
    from synxray.sr.train import train

    _logging()
    p = Path(args.config)
    if p.is_file() and p.suffix.lower() not in (".yaml", ".yml", ".json"):
        raise UsageError(
            f"{p} is not a YAML config (suffix {p.suffix or 'none'}); "
            "give an experiment file such as sr/configs/ttsr_fd.yaml, the data path goes in data.*_path"
        )
    import yaml

    try:
        cfg = load_config(p, args.overrides)
    except yaml.YAMLError as exc:  # a dotted override or a config YAML cannot parse (also !!python tags)
        first = " ".join(str(exc).split())[:160]
        raise UsageError(
            f"cannot parse the config or an override as YAML ({first}); write overrides as "
            "key=value with plain YAML values, e.g. train.max_steps=100"
        ) from None
    summary = train(cfg)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary))
    return 0


def _read_gray(path) -> np.ndarray:
    from synxray._shared.images import read_image

    if not Path(path).is_file():
        raise UsageError(f"image {path} not found")
    return read_image(path, "image", gray=True)  # claimed size checked before decoding


def _levels(arg, data) -> list:
    """Reference levels to evaluate: ``[None]`` (no levels) unless ``data`` is a RefSR test split."""
    from synxray.sr.data import test_levels

    have = test_levels(data) if data != "rendered" else []
    if arg is None:
        return have or [None]
    try:
        want = [int(v) for v in arg.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--levels takes comma-separated integers such as 1,2, got {arg!r}") from None
    if not have:
        raise UsageError(f"--levels: {data} has no reference levels (only a RefSR dataset's test split has L1..L4)")
    bad = [v for v in want if v not in have]
    if bad or not want:
        raise UsageError(f"--levels {arg}: {data} has levels {', '.join(map(str, have))}")
    return want


def run_eval(args) -> int:
    from synxray._shared.progress import Progress
    from synxray.degrade import KERNELS
    from synxray.sr.archs import Bicubic
    from synxray.sr.data import PairDataset, open_folder, rendered_views
    from synxray.sr.evaluate import evaluate, load_model, save_panels, write_table

    _logging()
    kernels = [k.strip() for k in args.kernels.split(",") if k.strip()]
    for k in kernels:
        if k not in KERNELS:
            raise UsageError(f"unknown kernel {k!r}; choose from {', '.join(KERNELS)}")
    if args.limit is not None and args.limit < 1:
        raise UsageError(f"--limit must be a positive number of images, got {args.limit}")
    if args.data != "rendered" and not Path(args.data).exists():
        raise UsageError(f"--data {args.data} not found (a dataset folder, or 'rendered')")
    nets, cfg = {"Bicubic": Bicubic()}, None
    for c in args.checkpoint:
        net, cfg = load_model(c, args.device)
        nets[str(cfg["name"])] = net
    levels = _levels(args.levels, args.data)
    sets = {}
    if args.data == "rendered":
        d = cfg["data"]
        views = rendered_views(d)  # with the config's test-angle rule (and test CT, if it names one)
        hr, ref, _ = views["test"]
        sets = {(None, k): PairDataset(hr, ref, None, 1, (k,)) for k in kernels}
    else:
        sets = {(lv, k): open_folder(args.data, "test", k, level=lv) for lv in levels for k in kernels}
    sizes = {key: len(ds) if args.limit is None else min(args.limit, len(ds)) for key, ds in sets.items()}
    total = sum(sizes.values())
    print(
        f"evaluating {len(nets)} methods on {total} test images ({len(levels)} level(s) x {len(kernels)} kernel(s))",
        file=sys.stderr,
    )
    bar = Progress(total, "sr eval", "img", file=sys.stderr)  # a line every 2 s with the ETA off a terminal
    t_start, done = time.perf_counter(), [0]

    def tick():
        bar.update(1)
        done[0] += 1
        if done[0] == min(3, total) and total > done[0]:
            per = (time.perf_counter() - t_start) / done[0]
            bar.write(
                f"estimated time: {per * (total - done[0]):.0f} s more for {total - done[0]} images "
                f"({per:.1f} s per image, all methods)"
            )

    by_level = {}
    try:
        for (lv, k), ds in sets.items():
            t0 = time.perf_counter()
            r = evaluate(nets, ds, args.device, keep=args.panels, limit=args.limit, progress=tick)
            label = f"L{lv}" if lv is not None else "all"
            by_level.setdefault(label, {})[k] = r
            bar.write(
                f"{label} {k}: "
                + ", ".join(f"{n} {x['psnr']:.3f}/{x['ssim']:.4f}" for n, x in r.items())
                + f"  ({time.perf_counter() - t0:.1f} s)"
            )
            if args.panels and lv == levels[0]:
                save_panels(r, ds, args.output, f"panel_{k}")
    finally:
        bar.close()
    md, cv = write_table({}, args.output, "results", "PSNR/SSIM per degradation kernel", levels=by_level)
    print(md.read_text())
    print(f"wrote {md}, {cv} and {Path(args.output) / 'results_per_image.csv'}")
    return 0


def _read_input(path) -> np.ndarray:
    """IMAGE as 8-bit gray, read as ``synxray dataset xray`` reads radiographs (DICOM windowed, bone bright)."""
    if not Path(path).is_file():
        raise UsageError(f"image {path} not found")
    from synxray.datasets.sources import read_radiograph

    return read_radiograph(path)


def _infer_input(args) -> str:
    """The input path from IMAGE or --lr, refusing both, neither, or --lr with --degrade."""
    if args.image is not None and args.lr is not None:
        raise UsageError("give the input once: IMAGE or --lr, not both")
    if args.image is None and args.lr is None:
        raise UsageError("no input image: synxray sr infer IMAGE -o OUT (IMAGE is LR, or HR with --degrade KERNEL)")
    if args.lr is not None and args.degrade is not None:
        raise UsageError("--degrade makes the LR from an HR image: pass it as IMAGE, not --lr")
    if args.size is not None and not 16 <= args.size <= 16384:
        raise UsageError(f"--size must be a side of 16 to 16384 pixels, got {args.size}")
    if args.tile != 0 and not 16 <= args.tile <= 4096:
        raise UsageError(f"--tile must be 0 (one pass) or 16 to 4096 LR pixels, got {args.tile}")
    return args.image if args.image is not None else args.lr


def run_infer(args) -> int:
    from synxray._shared.atomic import check_target
    from synxray._shared.progress import Progress
    from synxray.degrade import downscale, resize
    from synxray.sr.evaluate import infer, infer_tiles, load_model

    _logging()
    src = _infer_input(args)
    fmt = _output_format(args.output)
    check_target(args.output, "-o")  # a folder, device or link out of the folder: refused before inference
    out = Path(args.output)
    panel_path = out.with_name(out.stem + "_panel.png") if args.degrade else None
    if panel_path is not None:
        check_target(panel_path, "the panel")
    net, cfg = load_model(args.checkpoint, args.device)  # the device and the checkpoint first, as before
    img8 = _read_input(src)
    if args.size is not None:
        img8 = resize(img8, (args.size, args.size), "pil_bicubic")
    hr8 = None
    if args.degrade:
        h, w = img8.shape[0] // 4 * 4, img8.shape[1] // 4 * 4
        if min(h, w) < 16:
            raise UsageError(f"--degrade needs an image of at least 16 x 16 pixels, {src} has {img8.shape}")
        hr8 = np.ascontiguousarray(img8[:h, :w])
        lr8 = downscale(hr8, args.degrade, 4)
    else:
        lr8 = img8
    name = str(cfg.get("name", "model"))
    if args.ref is not None:
        ref8 = _read_gray(args.ref)
    elif getattr(net, "uses_ref", False):
        from synxray.sr.pretrained import pick_reference

        ref_name, ref8 = pick_reference(lr8)
        print(
            f"reference: bundled view {ref_name} (nearest by thumbnail correlation; --ref overrides)", file=sys.stderr
        )
    else:
        ref8 = np.zeros((4, 4), np.uint8)
    tile = args.tile or None
    n_tiles = len(infer_tiles(lr8.shape, tile))
    bar = Progress(n_tiles, "sr infer", "tile", file=sys.stderr, enabled=n_tiles > 1)
    t0 = time.perf_counter()

    def tick(done, total):
        bar.update(1)
        if done == 1 and total > 1:
            per = time.perf_counter() - t0
            bar.write(f"estimated time: {per * (total - 1):.0f} s more for {total - 1} tiles ({per:.1f} s per tile)")

    try:
        sr8 = infer(net, lr8, ref8, args.device, tile=tile, progress=tick)
    finally:
        bar.close()
    dt = time.perf_counter() - t0
    if fmt == "npy":
        from synxray._shared.atomic import write_npy

        write_npy(args.output, sr8)
    else:
        from synxray._shared.atomic import write_image

        write_image(args.output, sr8, fmt)
    print(f"wrote {args.output} ({sr8.shape[0]}x{sr8.shape[1]}, {fmt}, {name}) in {dt:.2f} s")
    if hr8 is not None:
        _write_panel(panel_path, hr8, lr8, sr8, args.degrade, name)
    return 0


def _write_panel(path, hr8, lr8, sr8, kernel, name) -> None:
    """The panel LR | bicubic | SR | HR, each labelled with its PSNR/SSIM against HR, and the same figures printed."""
    from synxray.degrade import resize
    from synxray.sr.metrics import psnr, ssim
    from synxray.sr.plot import panel

    lr_big = np.kron(lr8, np.ones((4, 4), np.uint8))  # the LR's pixels, enlarged
    bic8 = resize(lr8, hr8.shape, "pil_bicubic")
    cols = []
    scores = {}
    for label, im in ((f"LR ({kernel})", lr_big), ("bicubic", bic8), (f"SR ({name})", sr8)):
        p, s = psnr(im, hr8), ssim(im, hr8)
        scores[label] = (p, s)
        cols.append((f"{label}  {p:.2f} dB / {s:.4f}", im))
        print(f"{label}: PSNR {p:.3f} dB, SSIM {s:.4f} (against HR)")
    cols.append(("HR", hr8))
    d = scores[f"SR ({name})"][0] - scores["bicubic"][0]
    print(f"SR - bicubic: {d:+.3f} dB PSNR, {scores[f'SR ({name})'][1] - scores['bicubic'][1]:+.4f} SSIM")
    panel(path, [cols])
    print(f"wrote {path} (LR | bicubic | SR | HR; PSNR/SSIM against HR, skimage, data range 255)")


_FORMATS = {".png": "PNG", ".tif": "TIFF", ".tiff": "TIFF", ".jpg": "JPEG", ".jpeg": "JPEG", ".npy": "npy"}


def _output_format(path) -> str:
    """The image format the output suffix names; unknown suffixes are refused before any work."""
    suf = Path(path).suffix.lower()
    if suf not in _FORMATS:
        raise UsageError(f"-o {path}: unknown image suffix {suf or '(none)'!r}; use one of {', '.join(_FORMATS)}")
    return _FORMATS[suf]

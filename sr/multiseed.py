"""Multi-seed evidence runs: every arm trained with every seed, evaluated per image, compared in pairs.

Each (arm, seed) trains from its config with ``seed`` and ``train.out_dir`` set
and ``train.resume=auto``, so an interrupted campaign continues where it
stopped when run again; a finished run's evaluation is kept in
``<out>/<arm>/seed<k>/eval_per_image.csv`` and not redone.  The test set is
the configs' held-out rendered views (``sr.data.synxray_s``; the arms must
share their ``data`` section except the training-only keys ``kernels``,
``crop``, ``crops_per_pair`` and ``augment``: TTSR-DMK trains on several
kernels) for every kernel asked.

Statistics (``<out>/stats.md``, ``stats.csv``), for each arm against the
reference arm and against bicubic, per kernel, on PSNR (gray, SPEC 7):

- paired by seed: the difference of the test-set means, averaged over seeds,
  with a 95% Student-t interval across seeds;
- per image: a 95% percentile bootstrap interval (resampling test images,
  paired across arms, seed-averaged per image; 2000 resamples, fixed seed).

Run (the CPU experiment of ``sr/RESULTS.md``; CPU hours on this machine)::

    python -m synxray.sr.multiseed --seeds 0 1 2 3 --out runs/multiseed \\
        sr/configs/cpu_ttsr.yaml sr/configs/cpu_ttsr_fd.yaml sr/configs/cpu_ttsr_dmk.yaml sr/configs/cpu_rcan.yaml
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["run_campaign", "paired_stats", "main"]

log = logging.getLogger("sr")

_KERNELS = ("pil_bicubic", "pil_nearest", "pil_bilinear", "cv_cubic", "cv_linear")
#: Data keys that shape only the training samples (DMK trains on several kernels): arms may differ in these.
_TRAIN_ONLY = ("kernels", "crop", "crops_per_pair", "augment")
# two-sided 95% Student-t quantiles by degrees of freedom (scipy.stats.t.ppf(0.975, df))
_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def _t_interval(x) -> tuple[float, float, float]:
    x = np.asarray(x, np.float64)
    m = float(x.mean())
    if x.size < 2:
        return m, float("nan"), float("nan")
    half = _T975.get(x.size - 1, 1.96) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return m, m - half, m + half


def _bootstrap(per_image_diff, n_boot: int = 2000, seed: int = 0) -> tuple[float, float]:
    d = np.asarray(per_image_diff, np.float64)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (n_boot, d.size))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_stats(psnr: dict, reference: str) -> list[dict]:
    """Paired differences of every arm against ``reference`` and ``"Bicubic"``.

    Parameters
    ----------
    psnr : dict
        ``{kernel: {arm: array (n_seeds, n_images)}}`` per-image PSNR, the same seeds
        and images (in the same order) for every arm; ``"Bicubic"`` has one row per seed too.
    reference : str
        The arm the others are compared with (e.g. ``"TTSR"``).

    Returns
    -------
    list of dict
        One row per (kernel, arm, baseline): ``mean`` / ``sd`` of the arm's PSNR over seeds,
        ``diff`` (mean paired difference), ``ci_lo``/``ci_hi`` (t across seeds),
        ``boot_lo``/``boot_hi`` (per-image bootstrap), ``n_seeds``, ``n_images``.
    """
    rows = []
    for kernel, arms in psnr.items():
        for arm, a in arms.items():
            if arm == "Bicubic":
                continue
            a = np.asarray(a, np.float64)
            seed_means = a.mean(axis=1)
            for base in dict.fromkeys(["Bicubic", reference]):
                if base not in arms or base == arm:
                    continue
                b = np.asarray(arms[base], np.float64)
                if b.shape != a.shape:
                    raise ValueError(f"{kernel}: {arm} {a.shape} and {base} {b.shape} are not paired")
                diff, lo, hi = _t_interval(seed_means - b.mean(axis=1))
                blo, bhi = _bootstrap((a - b).mean(axis=0))
                rows.append({"kernel": kernel, "arm": arm, "baseline": base, "mean": float(seed_means.mean()),
                             "sd": float(seed_means.std(ddof=1)) if a.shape[0] > 1 else float("nan"),
                             "diff": diff, "ci_lo": lo, "ci_hi": hi, "boot_lo": blo, "boot_hi": bhi,
                             "n_seeds": a.shape[0], "n_images": a.shape[1]})
    return rows


def _eval_run(ck_path, cfg, kernels, device):
    from synxray.sr.archs import Bicubic
    from synxray.sr.data import PairDataset, synxray_s
    from synxray.sr.evaluate import evaluate, load_model

    net, _ = load_model(ck_path, device)
    d = cfg["data"]
    views = synxray_s(d["source"], d["volume_size"], d["image_size"], d["n_train"], d["n_val"], d["n_test"], d["seed"],
                      d["cache_dir"])
    hr, ref, _ = views["test"]
    out = {}
    for k in kernels:
        r = evaluate({"net": net, "Bicubic": Bicubic()}, PairDataset(hr, ref, None, 1, (k,)), device)
        out[k] = {"net": [x["psnr"] for x in r["net"]["per_image"]], "Bicubic": [x["psnr"] for x in r["Bicubic"]["per_image"]]}
    return out


def _write_csv(path, rows):
    from synxray.atomic import write_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerows(rows)
    write_text(path, buf.getvalue())


def run_campaign(configs, seeds, out, kernels=_KERNELS, overrides=(), device="cpu", reference=None) -> list[dict]:
    """Train (or resume) and evaluate every config with every seed; write and return the paired statistics.

    ``overrides`` (dotted ``key=value``) apply to every arm (e.g. toy sizes in tests).
    The reference arm defaults to the first config's ``name``.
    """
    from synxray.sr.config import load_config
    from synxray.sr.train import train

    out = Path(out)
    psnr, names, data = {k: {} for k in kernels}, [], None
    bases = [(cpath, load_config(cpath, overrides)) for cpath in configs]
    for cpath, base in bases:  # all arms checked before any training
        shared = {k: v for k, v in base["data"].items() if k not in _TRAIN_ONLY}
        if data is None:
            data = shared
        elif shared != data:
            diff = sorted(k for k in set(shared) | set(data) if shared.get(k) != data.get(k))
            raise ValueError(f"{cpath}: its data section differs from the first config's in {diff}; arms must share "
                             f"the test set (only {', '.join(_TRAIN_ONLY)} may differ)")
    for cpath, base in bases:
        name = str(base["name"])
        names.append(name)
        for seed in seeds:
            run = out / name / f"seed{seed}"
            cfg = load_config(cpath, [*overrides, f"seed={int(seed)}", f"train.out_dir={run}", "train.resume=auto"])
            per_csv = run / "eval_per_image.csv"
            done = per_csv.is_file()
            rows = list(csv.DictReader(open(per_csv))) if done else []
            if not done:
                summary = train(cfg)
                log.info("%s seed %d trained: %s", name, seed, json.dumps(summary))
            # a campaign resumed with more kernels evaluates only those (else their PSNR lists were empty: NaN stats)
            todo = [k for k in kernels if not any(r["kernel"] == k for r in rows)]
            if todo:
                ev = _eval_run(run / "best.pt", cfg, todo, device)
                rows += [{"kernel": k, "index": str(i), "psnr": f"{p:.6f}", "bicubic_psnr": f"{b:.6f}"} for k in todo
                         for i, (p, b) in enumerate(zip(ev[k]["net"], ev[k]["Bicubic"]))]
                _write_csv(per_csv, [["kernel", "index", "psnr", "bicubic_psnr"]]
                           + [[r["kernel"], r["index"], r["psnr"], r["bicubic_psnr"]] for r in rows])
            for k in kernels:
                psnr[k].setdefault(name, []).append([float(r["psnr"]) for r in rows if r["kernel"] == k])
                psnr[k].setdefault("Bicubic", []).append([float(r["bicubic_psnr"]) for r in rows if r["kernel"] == k])
    for k in kernels:  # bicubic is deterministic: one row per seed of the first arm, for pairing
        psnr[k]["Bicubic"] = psnr[k]["Bicubic"][: len(seeds)]
    stats = paired_stats(psnr, reference or names[0])
    cols = ["kernel", "arm", "baseline", "mean", "sd", "diff", "ci_lo", "ci_hi", "boot_lo", "boot_hi", "n_seeds", "n_images"]
    _write_csv(out / "stats.csv", [cols] + [[r[c] if isinstance(r[c], (str, int)) else f"{r[c]:.4f}" for c in cols]
                                            for r in stats])
    lines = [f"Paired PSNR differences (dB, gray), seeds {', '.join(map(str, seeds))}; 95% t interval across seeds "
             "and per-image bootstrap.", "",
             "| kernel | arm | vs | arm mean +- SD | mean diff | 95% CI (seeds) | 95% CI (bootstrap) |", "|---|---|---|---|---|---|---|"]
    for r in stats:
        lines.append(f"| {r['kernel']} | {r['arm']} | {r['baseline']} | {r['mean']:.3f} +- {r['sd']:.3f} | {r['diff']:+.3f} | "
                     f"{r['ci_lo']:+.3f} to {r['ci_hi']:+.3f} | {r['boot_lo']:+.3f} to {r['boot_hi']:+.3f} |")
    from synxray.atomic import write_text

    write_text(out / "stats.md", "\n".join(lines) + "\n")
    return stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synxray.sr.multiseed", description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+", help="one YAML config per arm (the first is the reference arm)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--out", default="runs/multiseed")
    p.add_argument("--kernels", default=",".join(_KERNELS))
    p.add_argument("--set", dest="overrides", action="append", default=[], help="dotted override for every arm")
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    try:
        run_campaign(a.configs, a.seeds, a.out, [k for k in a.kernels.split(",") if k], a.overrides, a.device)
    except (ValueError, OSError) as exc:
        print(f"multiseed: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print((Path(a.out) / "stats.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

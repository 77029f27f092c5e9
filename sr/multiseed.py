"""Multi-seed evidence runs: every arm trained with every seed, evaluated per image, compared in pairs.

Each (arm, seed) trains from its config with ``seed`` and ``train.out_dir`` set
and ``train.resume=auto``, so an interrupted campaign continues where it
stopped when run again; a finished run's evaluation is kept in
``<out>/<arm>/seed<k>/eval_per_image.csv`` and not redone.  The test set is
the configs' held-out rendered views (``sr.data.synxray_s``; the arms must
share their ``data`` section except the training-only keys ``kernels``,
``crop``, ``crops_per_pair``, ``augment`` and ``sample_seed``: TTSR-DMK trains on several
kernels) for every kernel asked.

Seeds.  Run seed ``k`` sets ``seed`` (initialisation, batch order) and, by default
(``data_seed="run"``, ``--data-seed run``), ``data.sample_seed = k``: the training crop
boxes, flips and TTSR-DMK's per-sample kernels differ between seeds too.  ``"fixed"``
keeps the config's ``data.sample_seed`` (null: ``data.seed``, 0 in the shipped configs), the
legacy campaigns, where only initialisation and batch order varied.  The split
(``data.seed``: angles and references, hence the test views) is the same for every seed, so
test images pair across seeds and arms.  Each run records its seeds in ``seeds.json``
and its ``config.json``; a finished run whose stored seeds or forms differ from what is asked
is refused (use another ``--out``).  To reproduce a legacy campaign (the :data:`sr.config.LEGACY` forms) exactly, add
``--data-seed fixed --set network.texture_norm=overlap --set data.min_test_angle=0``.

Second CT.  ``test_source`` (``--test-source phantom``, ``chest_ct`` or a CT path) also
evaluates every run on the same test angles rendered from that CT, which training never saw
(:func:`sr.data.synxray_s`): ``eval_per_image_<tag>.csv`` per run and ``stats_<tag>.{md,csv}``.

Statistics (``<out>/stats.md``, ``stats.csv``), for each arm against the
reference arm and against bicubic (and for each extra ``pairs`` entry, ``--compare A:B``),
per kernel, on PSNR and SSIM (gray, data range 255, SPEC 7; SSIM is scikit-image's
``structural_similarity`` with its defaults: a 7x7 uniform window, not Gaussian, sample covariance):

- paired by seed: the difference of the test-set means, averaged over seeds,
  with a 95% Student-t interval across seeds;
- per image: a 95% percentile bootstrap interval (resampling test images,
  paired across arms, seed-averaged per image; 2000 resamples, fixed seed).

A run whose per-image CSV predates SSIM gets it from ``best.pt`` when that is on disk (its stored
PSNRs must agree with the re-evaluation); without a checkpoint its SSIM stays unmeasured and every
comparison that needs it says ``not measured`` (``nan`` in the CSV).  A run whose CSVs hold every
kernel asked is never retrained, so the statistics can be recomputed from committed CSVs alone.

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

__all__ = ["run_campaign", "paired_stats", "main", "DATA_SEEDS"]

log = logging.getLogger("sr")

_KERNELS = ("pil_bicubic", "pil_nearest", "pil_bilinear", "cv_cubic", "cv_linear")
#: Columns of a run's ``eval_per_image*.csv`` (files written before SSIM lack the last two).
_PER_IMAGE = ("kernel", "index", "psnr", "bicubic_psnr", "ssim", "bicubic_ssim")
#: Largest |stored - re-evaluated| PSNR (dB) accepted when a run's SSIM is filled in from its checkpoint
#: (the CSVs keep 6 decimals).
_PSNR_AGREE = 1e-5
#: Data keys that shape only the training samples (DMK trains on several kernels): arms may differ in these.
_TRAIN_ONLY = ("kernels", "crop", "crops_per_pair", "augment", "sample_seed")
#: ``data_seed`` modes of :func:`run_campaign`.
DATA_SEEDS = ("run", "fixed")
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


def paired_stats(psnr: dict, reference: str, pairs=()) -> list[dict]:
    """Paired differences of every arm against ``reference`` and ``"Bicubic"``, and of ``pairs``.

    Parameters
    ----------
    psnr : dict
        ``{kernel: {arm: array (n_seeds, n_images)}}`` per-image values of one metric (PSNR in dB,
        or SSIM), the same seeds and images (in the same order) for every arm; ``"Bicubic"`` has one
        row per seed too.  A NaN (an unmeasured value) makes the rows that use it NaN.
    reference : str
        The arm the others are compared with (e.g. ``"TTSR"``).
    pairs : sequence of (str, str)
        Extra ``(arm, baseline)`` comparisons (e.g. ``("TTSR-DMK", "TTSR-MK")``), after the others;
        one whose arms are absent is refused.

    Returns
    -------
    list of dict
        One row per (kernel, arm, baseline): ``mean`` / ``sd`` of the arm's value over seeds,
        ``diff`` (mean paired difference, arm minus baseline), ``ci_lo``/``ci_hi`` (t across seeds),
        ``boot_lo``/``boot_hi`` (per-image bootstrap), ``n_seeds``, ``n_images``.
    """
    rows = []
    for kernel, arms in psnr.items():
        for arm, base in pairs:
            if arm not in arms or base not in arms or arm == base:
                raise ValueError(
                    f"comparison {arm}:{base} needs two different arms of the campaign ({', '.join(arms)})"
                )
        for arm, a in arms.items():
            if arm == "Bicubic":
                continue
            a = np.asarray(a, np.float64)
            seed_means = a.mean(axis=1)
            extra = [b for x, b in pairs if x == arm]
            for base in dict.fromkeys(["Bicubic", reference, *extra]):
                if base not in arms or base == arm:
                    continue
                b = np.asarray(arms[base], np.float64)
                if b.shape != a.shape:
                    raise ValueError(f"{kernel}: {arm} {a.shape} and {base} {b.shape} are not paired")
                diff, lo, hi = _t_interval(seed_means - b.mean(axis=1))
                blo, bhi = _bootstrap((a - b).mean(axis=0))
                rows.append(
                    {
                        "kernel": kernel,
                        "arm": arm,
                        "baseline": base,
                        "mean": float(seed_means.mean()),
                        "sd": float(seed_means.std(ddof=1)) if a.shape[0] > 1 else float("nan"),
                        "diff": diff,
                        "ci_lo": lo,
                        "ci_hi": hi,
                        "boot_lo": blo,
                        "boot_hi": bhi,
                        "n_seeds": a.shape[0],
                        "n_images": a.shape[1],
                    }
                )
    return rows


def _eval_run(ck_path, cfg, kernels, device, test_source=None):
    from synxray.sr.archs import Bicubic
    from synxray.sr.data import PairDataset, rendered_views
    from synxray.sr.evaluate import evaluate, load_model

    net, _ = load_model(ck_path, device)
    hr, ref, _ = rendered_views(cfg["data"], test_source)["test"]
    out = {}
    for k in kernels:
        r = evaluate({"net": net, "Bicubic": Bicubic()}, PairDataset(hr, ref, None, 1, (k,)), device)
        out[k] = {
            "net": [x["psnr"] for x in r["net"]["per_image"]],
            "Bicubic": [x["psnr"] for x in r["Bicubic"]["per_image"]],
            "net_ssim": [x["ssim"] for x in r["net"]["per_image"]],
            "Bicubic_ssim": [x["ssim"] for x in r["Bicubic"]["per_image"]],
        }
    return out


def _write_csv(path, rows):
    from synxray._shared.atomic import write_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerows(rows)
    write_text(path, buf.getvalue())


def _source_tag(source) -> str:
    """File-name tag of a test CT: ``phantom``, ``chest_ct`` or a path's stem (alphanumerics, ``-`` and ``_``)."""
    name = str(source)
    if name not in ("phantom", "chest_ct"):
        name = Path(name).name.split(".")[0] or "ct"
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _check_done_run(run: Path, cfg: dict) -> None:
    """Refuse a finished run trained with other seeds or forms (legacy ones included) than this campaign asks."""
    from synxray.sr.config import form_conflicts

    stored = run / "config.json"
    if not stored.is_file():
        return
    why = form_conflicts(json.loads(stored.read_text()), cfg)
    if why:
        raise ValueError(f"{run} is a finished run that does not match this campaign: {why}; or use another --out")


_STAT_COLS = ("mean", "sd", "diff", "ci_lo", "ci_hi", "boot_lo", "boot_hi")


def _ssim_text(r: dict) -> str:
    if not np.isfinite(r["ssim_diff"]):
        return "not measured (rerun needed) | |"
    return (
        f"{r['ssim_mean']:.4f} | {r['ssim_diff']:+.4f} ({r['ssim_ci_lo']:+.4f} to {r['ssim_ci_hi']:+.4f}) | "
        f"{r['ssim_boot_lo']:+.4f} to {r['ssim_boot_hi']:+.4f}"
    )


def _write_stats(out: Path, stem: str, psnr, ssim, seeds, reference, note: str, pairs=()) -> list[dict]:
    """``stem.csv`` / ``stem.md``: :func:`paired_stats` of PSNR, with the same comparisons' SSIM as ``ssim_*`` keys."""
    from synxray._shared.atomic import write_text

    stats = paired_stats(psnr, reference, pairs)
    by_key = {(r["kernel"], r["arm"], r["baseline"]): r for r in paired_stats(ssim, reference, pairs)}
    for r in stats:
        q = by_key[(r["kernel"], r["arm"], r["baseline"])]
        r.update({f"ssim_{c}": q[c] for c in _STAT_COLS})
    cols = ["kernel", "arm", "baseline", *_STAT_COLS, "n_seeds", "n_images", *(f"ssim_{c}" for c in _STAT_COLS)]

    def cell(c, v):
        if isinstance(v, (str, int)):
            return v
        return f"{v:.6f}" if c.startswith("ssim_") else f"{v:.4f}"

    _write_csv(out / f"{stem}.csv", [cols] + [[cell(c, r[c]) for c in cols] for r in stats])
    lines = [
        f"Paired PSNR differences (dB, gray) and SSIM differences (gray, data range 255, scikit-image "
        f"structural_similarity: 7x7 uniform window), seeds {', '.join(map(str, seeds))}; 95% t interval "
        f"across seeds and per-image bootstrap. {note}",
        "",
        "| kernel | arm | vs | arm mean +- SD | mean diff | 95% CI (seeds) | 95% CI (bootstrap) "
        "| SSIM arm mean | SSIM diff (95% CI, seeds) | SSIM 95% CI (bootstrap) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in stats:
        lines.append(
            f"| {r['kernel']} | {r['arm']} | {r['baseline']} | {r['mean']:.3f} +- {r['sd']:.3f} | {r['diff']:+.3f} | "
            f"{r['ci_lo']:+.3f} to {r['ci_hi']:+.3f} | {r['boot_lo']:+.3f} to {r['boot_hi']:+.3f} | {_ssim_text(r)} |"
        )
    write_text(out / f"{stem}.md", "\n".join(lines) + "\n")
    return stats


def _check_same_data(bases) -> None:
    """Refuse arms (``[(config path, config), ...]``) whose data sections differ outside :data:`_TRAIN_ONLY`."""
    data = None
    for cpath, base in bases:
        shared = {k: v for k, v in base["data"].items() if k not in _TRAIN_ONLY}
        if data is None:
            data = shared
        elif shared != data:
            diff = sorted(k for k in set(shared) | set(data) if shared.get(k) != data.get(k))
            raise ValueError(
                f"{cpath}: its data section differs from the first config's in {diff}; arms must share "
                f"the test set (only {', '.join(_TRAIN_ONLY)} may differ)"
            )


def _write_seeds(run: Path, seed, sample_seed, split_seed, data_seed) -> None:
    """``run/seeds.json``: the run seed, the data sample and split seeds and the data-seed mode."""
    from synxray._shared.atomic import write_text

    record = {
        "seed": int(seed),
        "data_sample_seed": sample_seed,
        "data_split_seed": split_seed,
        "data_seed_mode": data_seed,
    }
    write_text(run / "seeds.json", json.dumps(record) + "\n")


def _has_ssim(row: dict) -> bool:
    return row.get("ssim") not in (None, "") and row.get("bicubic_ssim") not in (None, "")


def _eval_missing(run: Path, cfg, rows, kernels, device, src, per_csv) -> list:
    """``rows`` with every kernel they lack, and the SSIMs they lack, evaluated now and written to ``per_csv``.

    A campaign resumed with more kernels evaluates only those (else their lists stay empty).  Rows
    written before SSIM was recorded get it from ``best.pt`` when that exists, after checking that
    the re-evaluated PSNRs equal the stored ones (within :data:`_PSNR_AGREE`); without a checkpoint
    they keep an empty SSIM (unmeasured).
    """
    todo = [k for k in kernels if not any(r["kernel"] == k for r in rows)]
    ck = run / "best.pt"
    redo = [k for k in kernels if k not in todo and not all(_has_ssim(r) for r in rows if r["kernel"] == k)]
    redo = redo if ck.is_file() else []
    if not (todo or redo):
        return rows
    ev = _eval_run(ck, cfg, todo + redo, device, *(() if src is None else (src,)))
    rows = [dict(r) for r in rows]
    for k in redo:
        mine = sorted((r for r in rows if r["kernel"] == k), key=lambda r: int(r["index"]))
        got = np.array(ev[k]["net"], np.float64)
        had = np.array([float(r["psnr"]) for r in mine])
        if got.shape != had.shape or np.abs(got - had).max() > _PSNR_AGREE:
            raise ValueError(
                f"{per_csv}: its stored {k} PSNRs differ from {ck}'s re-evaluation (largest difference "
                f"{np.abs(got - had).max() if got.shape == had.shape else 'in the image count'}); the checkpoint "
                "is not the run those rows came from: move the run away or use another --out"
            )
        for r, s_net, s_bic in zip(mine, ev[k]["net_ssim"], ev[k]["Bicubic_ssim"]):
            r["ssim"], r["bicubic_ssim"] = f"{s_net:.6f}", f"{s_bic:.6f}"
    rows += [
        {
            "kernel": k,
            "index": str(i),
            "psnr": f"{p:.6f}",
            "bicubic_psnr": f"{b:.6f}",
            "ssim": f"{sn:.6f}",
            "bicubic_ssim": f"{sb:.6f}",
        }
        for k in todo
        for i, (p, b, sn, sb) in enumerate(
            zip(ev[k]["net"], ev[k]["Bicubic"], ev[k]["net_ssim"], ev[k]["Bicubic_ssim"])
        )
    ]
    _write_csv(per_csv, [list(_PER_IMAGE)] + [[r.get(c) or "" for c in _PER_IMAGE] for r in rows])
    return rows


def _metric(rows, kernel: str, col: str) -> list[float]:
    """One column of a kernel's rows in image order (an empty cell: NaN, unmeasured)."""
    mine = sorted((r for r in rows if r["kernel"] == kernel), key=lambda r: int(r["index"]))
    return [float(r[col]) if r.get(col) not in (None, "") else float("nan") for r in mine]


def run_campaign(
    configs,
    seeds,
    out,
    kernels=_KERNELS,
    overrides=(),
    device="cpu",
    reference=None,
    data_seed: str = "run",
    test_source=None,
    pairs=(),
) -> list[dict]:
    """Train (or resume) and evaluate every config with every seed; write and return the paired statistics.

    Parameters
    ----------
    overrides : sequence of str
        Dotted ``key=value`` for every arm (e.g. toy sizes in tests).
    reference : str, optional
        The arm the others are compared with; default the first config's ``name``.
    data_seed : {"run", "fixed"}
        ``"run"``: ``data.sample_seed`` = the run seed (crops, flips, kernels vary with the seed);
        ``"fixed"``: the config's (the legacy campaigns).  See the module docstring.
    test_source : str, optional
        Also evaluate on this other CT (``stats_<tag>``); the returned statistics stay the
        training CT's.
    pairs : sequence of (str, str)
        Extra ``(arm, baseline)`` comparisons by config ``name`` (e.g. ``("TTSR-DMK", "TTSR-MK")``).
    """
    from synxray.sr.config import load_config
    from synxray.sr.train import train

    if data_seed not in DATA_SEEDS:
        raise ValueError(f"data_seed must be run (the data seed follows the run seed) or fixed, got {data_seed!r}")
    out = Path(out)
    pairs = [tuple(x) for x in pairs]
    sources = [None] + ([test_source] if test_source is not None else [])
    psnr = {src: {k: {} for k in kernels} for src in sources}
    ssim = {src: {k: {} for k in kernels} for src in sources}
    names = []
    bases = [(cpath, load_config(cpath, overrides)) for cpath in configs]
    _check_same_data(bases)  # all arms checked before any training
    for cpath, base in bases:
        name = str(base["name"])
        names.append(name)
        for seed in seeds:
            run = out / name / f"seed{seed}"
            per_seed = [f"seed={int(seed)}"] + ([f"data.sample_seed={int(seed)}"] if data_seed == "run" else [])
            cfg = load_config(cpath, [*overrides, *per_seed, f"train.out_dir={run}", "train.resume=auto"])
            d = cfg["data"]
            sample_seed = d["seed"] if d["sample_seed"] is None else int(d["sample_seed"])
            for src in sources:
                per_csv = run / ("eval_per_image.csv" if src is None else f"eval_per_image_{_source_tag(src)}.csv")
                rows = list(csv.DictReader(open(per_csv))) if per_csv.is_file() else []
                complete = all(any(r["kernel"] == k for r in rows) for k in kernels)
                if not complete and (not (run / "best.pt").is_file() or (src is None and not rows)):
                    summary = train(cfg)  # resumes (train.resume=auto), or returns at once when finished
                    log.info(
                        "%s seed %d (data sample seed %d, split seed %d) trained: %s",
                        name,
                        seed,
                        sample_seed,
                        d["seed"],
                        json.dumps(summary),
                    )
                else:  # evaluated (maybe from committed CSVs alone, no checkpoint) or trained
                    _check_done_run(run, cfg)
                _write_seeds(run, seed, sample_seed, int(d["seed"]), data_seed)
                rows = _eval_missing(run, cfg, rows, kernels, device, src, per_csv)
                for k in kernels:
                    psnr[src][k].setdefault(name, []).append(_metric(rows, k, "psnr"))
                    psnr[src][k].setdefault("Bicubic", []).append(_metric(rows, k, "bicubic_psnr"))
                    ssim[src][k].setdefault(name, []).append(_metric(rows, k, "ssim"))
                    ssim[src][k].setdefault("Bicubic", []).append(_metric(rows, k, "bicubic_ssim"))
    note = (
        "Data sample seed = run seed (crops, flips, kernels vary)."
        if data_seed == "run"
        else "Data sample seed fixed (crops, flips, kernels identical across seeds)."
    )
    result = None
    for src in sources:
        for k in kernels:  # bicubic is deterministic: one row per seed of the first arm with SSIM, for pairing
            for tab in (psnr[src][k], ssim[src][k]):
                per_arm = [tab["Bicubic"][i : i + len(seeds)] for i in range(0, len(tab["Bicubic"]), len(seeds))]
                measured = [b for b in per_arm if np.isfinite(np.asarray(b, np.float64)).all()]
                tab["Bicubic"] = (measured or per_arm)[0]  # paired_stats names a count mismatch
        stem = "stats" if src is None else f"stats_{_source_tag(src)}"
        where = "" if src is None else f" Test views rendered from {src}, a CT training never saw."
        stats = _write_stats(out, stem, psnr[src], ssim[src], seeds, reference or names[0], note + where, pairs)
        result = stats if src is None else result
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synxray.sr.multiseed", description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="+", help="one YAML config per arm (the first is the reference arm)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--out", default="runs/multiseed")
    p.add_argument("--kernels", default=",".join(_KERNELS))
    p.add_argument("--set", dest="overrides", action="append", default=[], help="dotted override for every arm")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--data-seed",
        choices=DATA_SEEDS,
        default="run",
        help="run: data.sample_seed = run seed (default); fixed: the config's (as the legacy campaigns)",
    )
    p.add_argument(
        "--test-source",
        default=None,
        help="also evaluate on the test angles rendered from this CT (phantom, chest_ct or a CT path)",
    )
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="ARM:BASE",
        help="an extra paired comparison by arm name, ARM minus BASE (repeatable), e.g. TTSR-DMK:TTSR-MK",
    )
    a = p.parse_args(argv)
    pairs = [tuple(c.split(":", 1)) for c in a.compare]
    bad = [c for c, x in zip(a.compare, pairs) if len(x) != 2 or not all(x)]
    if bad:
        print(f"multiseed: error: --compare {bad[0]!r} is not ARM:BASE (two arm names and a colon)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    try:
        run_campaign(
            a.configs,
            a.seeds,
            a.out,
            [k for k in a.kernels.split(",") if k],
            a.overrides,
            a.device,
            data_seed=a.data_seed,
            test_source=a.test_source,
            pairs=pairs,
        )
    except (ValueError, OSError) as exc:
        print(f"multiseed: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    print((Path(a.out) / "stats.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The same campaign at two budgets: each arm's test PSNR at the longer budget minus the shorter, paired by seed.

Reads the per-image evaluations that :mod:`synxray.sr.multiseed` leaves in
``<out>/<arm>/seed<k>/eval_per_image.csv`` for two campaign folders (same
configs and seeds, different ``train.max_steps``) and prints, per kernel and
arm, the mean PSNR of each budget and their difference: averaged over seeds
with a 95% Student-t interval across seeds, and a 95% percentile bootstrap
over test images (seed-averaged per image), as the campaign's own statistics.

Run::

    python -m synxray.sr.budget_compare runs/multiseed runs/multiseed_1k --seeds 0 1 2 3 \\
        --arms TTSR TTSR-FD TTSR-DMK RCAN
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from synxray.sr.multiseed import _KERNELS, _bootstrap, _t_interval

__all__ = ["per_image", "compare", "main"]


def per_image(out, arm: str, seed: int, kernel: str) -> np.ndarray:
    """Test PSNR per image (dB) of one run and kernel, in image order."""
    path = Path(out) / arm / f"seed{seed}" / "eval_per_image.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: finish that run first (python -m synxray.sr.multiseed ...)")
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["kernel"] == kernel]
    if not rows:
        raise ValueError(f"{path} has no rows for kernel {kernel!r}")
    rows.sort(key=lambda r: int(r["index"]))
    return np.array([float(r["psnr"]) for r in rows])


def compare(short, long, arms, seeds, kernels=_KERNELS) -> list[dict]:
    """One row per (kernel, arm): means at both budgets and ``long - short`` with both intervals."""
    rows = []
    for k in kernels:
        for arm in arms:
            a = np.stack([per_image(short, arm, s, k) for s in seeds])  # (seeds, images)
            b = np.stack([per_image(long, arm, s, k) for s in seeds])
            if a.shape != b.shape:
                raise ValueError(f"{arm} {k}: the two campaigns have different test sets ({a.shape} vs {b.shape})")
            m, lo, hi = _t_interval(b.mean(axis=1) - a.mean(axis=1))
            blo, bhi = _bootstrap((b - a).mean(axis=0))
            rows.append(
                dict(
                    kernel=k,
                    arm=arm,
                    short=float(a.mean()),
                    long=float(b.mean()),
                    diff=m,
                    ci_lo=lo,
                    ci_hi=hi,
                    boot_lo=blo,
                    boot_hi=bhi,
                )
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synxray.sr.budget_compare", description=__doc__.split("\n")[0])
    p.add_argument("short", help="campaign folder of the shorter budget")
    p.add_argument("long", help="campaign folder of the longer budget")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--arms", nargs="+", required=True)
    p.add_argument("--kernels", nargs="+", default=list(_KERNELS))
    a = p.parse_args(argv)
    try:
        rows = compare(a.short, a.long, a.arms, a.seeds, a.kernels)
    except (OSError, ValueError) as exc:
        print(f"budget_compare: {exc}", file=sys.stderr)
        return 2
    print(
        f"PSNR (dB, gray), {a.long} minus {a.short}, seeds {' '.join(map(str, a.seeds))}; 95% t interval "
        "across seeds and per-image bootstrap.\n"
    )
    print("| kernel | arm | short budget | long budget | diff | 95% CI (seeds) | 95% CI (bootstrap) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['kernel']} | {r['arm']} | {r['short']:.3f} | {r['long']:.3f} | {r['diff']:+.3f} | "
            f"{r['ci_lo']:+.3f} to {r['ci_hi']:+.3f} | {r['boot_lo']:+.3f} to {r['boot_hi']:+.3f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

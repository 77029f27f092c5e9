"""sr.budget_compare: per-seed paired differences between two campaign folders, against scipy's t interval."""

import csv

import numpy as np
import pytest
from scipy import stats

from synxray.sr.budget_compare import compare, main


def _write(out, arm, seed, values, kernel="pil_bicubic"):
    run = out / arm / f"seed{seed}"
    run.mkdir(parents=True)
    with open(run / "eval_per_image.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["kernel", "index", "psnr", "bicubic_psnr"])
        for i in reversed(range(len(values))):  # out of order on purpose: rows are matched by index
            w.writerow([kernel, i, f"{values[i]:.6f}", "0"])


def test_difference_and_intervals_match_an_independent_computation(tmp_path):
    rng = np.random.default_rng(1)
    seeds, n = [0, 1, 2, 3], 12
    short = 29.0 + rng.normal(0, 0.3, (4, n))
    gain = np.array([0.2, 0.5, 0.3, 0.6])[:, None] + rng.normal(0, 0.1, (4, n))
    for s in seeds:
        _write(tmp_path / "a", "TTSR", s, short[s])
        _write(tmp_path / "b", "TTSR", s, short[s] + gain[s])
    (row,) = compare(tmp_path / "a", tmp_path / "b", ["TTSR"], seeds, ["pil_bicubic"])
    d = (short + gain).round(6).mean(axis=1) - short.round(6).mean(axis=1)  # the CSVs hold 6 decimals
    lo, hi = stats.t.interval(0.95, df=3, loc=d.mean(), scale=stats.sem(d))
    assert row["diff"] == pytest.approx(d.mean(), abs=1e-9)
    assert row["ci_lo"] == pytest.approx(lo, abs=2e-3) and row["ci_hi"] == pytest.approx(hi, abs=2e-3)
    assert row["short"] == pytest.approx(short.round(6).mean(), abs=1e-9)
    per_image = gain.mean(axis=0)
    assert per_image.min() < row["boot_lo"] < row["diff"] < row["boot_hi"] < per_image.max()


def test_a_missing_run_is_one_line_and_exit_2(tmp_path, capsys):
    _write(tmp_path / "a", "TTSR", 0, [29.0, 30.0])
    assert (
        main([str(tmp_path / "a"), str(tmp_path / "b"), "--seeds", "0", "--arms", "TTSR", "--kernels", "pil_bicubic"])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "eval_per_image.csv is missing" in err[0]

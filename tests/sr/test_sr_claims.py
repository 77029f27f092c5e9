"""sr/RESULTS.md's claims against the committed statistics: a sentence a CSV contradicts fails here.

Parsed from section 1 (every table whose first header cell starts with "claim", and the absolute
PSNR table) and section 2 (the second-CT sign-flip table):

- each measured cell ``+0.015 (-0.010 to +0.040)`` equals the ``diff``/``ci_lo``/``ci_hi`` of its
  comparison in the CSV its column header names (rounded to 3 decimals); an SSIM figure
  ``SSIM +0.0012 (...)`` equals ``ssim_diff``/``ssim_ci_*`` (4 decimals), and "SSIM not measured"
  appears only where the CSV has no SSIM;
- each thesis cell equals the difference of the thesis's own table entries, transcribed below
  (Tables 7, 9, 11, 12 of the thesis, x4, PSNR dB / SSIM);
- each verdict follows the stated rule from the 1000-step column (the 200-step column where the
  1000-step one was not run), names a budget, and its percentage is measured / thesis;
- the sign-flip table lists exactly the comparisons whose mean changes sign between the two CTs.
"""

import csv
import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "sr" / "RESULTS.md"
STATS = ROOT / "sr" / "results"

# The thesis's tables, transcribed from its text (SynXray-S unless the tag ends in L): {tag: {arm: {kernel: (psnr, ssim)}}}.
# T9's arms are the CPU configs at the thesis's lambda_fd 0.1, 1e-2 and 1e-3 after the 3.2x crop rescale (docs/sr.md).
_B = "pil_bicubic"
THESIS = {
    "T7": {
        "RCAN": {_B: (38.597, 0.9482)},
        "ESRGAN": {_B: (34.483, 0.9023)},
        "TTSR": {_B: (37.953, 0.9393)},
        "TTSR-FD": {_B: (39.009, 0.9521)},
    },
    "T7L": {
        "RCAN": {_B: (38.880, 0.9496)},
        "ESRGAN": {_B: (35.270, 0.9140)},
        "TTSR": {_B: (38.115, 0.9431)},
        "TTSR-FD": {_B: (39.261, 0.9514)},
    },
    "T9": {
        "TTSR-FD-3e-1": {_B: (38.194, 0.9420)},
        "TTSR-FD-3e-2": {_B: (39.009, 0.9521)},
        "TTSR-FD-3e-3": {_B: (37.668, 0.9404)},
    },
    "T11": {
        "TTSR": {_B: (38.286, 0.9429), "pil_nearest": (31.191, 0.8779), "pil_bilinear": (37.794, 0.9418)},
        "TTSRD": {_B: (38.486, 0.9432), "pil_nearest": (31.292, 0.8795), "pil_bilinear": (37.817, 0.9424)},
        "TTSR-MK": {_B: (38.004, 0.9426), "pil_nearest": (35.467, 0.9256), "pil_bilinear": (38.386, 0.9417)},
        "TTSR-DMK": {_B: (38.554, 0.9435), "pil_nearest": (35.714, 0.9301), "pil_bilinear": (38.454, 0.9440)},
    },
    "T12": {
        "TTSR": {"cv_cubic": (31.381, 0.8821), "cv_linear": (32.863, 0.9010)},
        "TTSRD": {"cv_cubic": (31.609, 0.8839), "cv_linear": (33.210, 0.9038)},
        "TTSR-MK": {"cv_cubic": (34.181, 0.9091), "cv_linear": (34.051, 0.9071)},
        "TTSR-DMK": {"cv_cubic": (34.285, 0.9132), "cv_linear": (34.185, 0.9141)},
    },
}

_NUM = r"[+-]\d+\.\d+"
_CELL = re.compile(rf"^({_NUM}) \(({_NUM}) to ({_NUM})\)")
_SSIM = re.compile(rf"SSIM ({_NUM}) \(({_NUM}) to ({_NUM})\)")
_CLAIM = re.compile(r"^(\w+): (\S+) - (\S+)$")
_THESIS = re.compile(rf"^({_NUM}) / ({_NUM}) \((T\d+L?)\)$")
_VERDICTS = ("reproduced", "partly", "not reproduced", "not tested")


def _section(n: int) -> str:
    text = RESULTS.read_text()
    m = re.search(rf"^## {n}\. .*?(?=^## |\Z)", text, re.S | re.M)
    assert m, f"sr/RESULTS.md has no section {n}"
    return m.group(0)


def _tables(text: str):
    """Markdown tables of ``text`` as lists of rows of stripped cells (header first, the rule dropped)."""
    out, cur = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-:") for c in cells):
                cur.append(cells)
        elif cur:
            out.append(cur)
            cur = []
    return out


def _stats(rel: str) -> dict:
    path = STATS / rel
    assert path.is_file(), f"a column names {rel}, which is not under sr/results"
    with open(path, newline="") as f:
        return {(r["kernel"], r["arm"], r["baseline"]): r for r in csv.DictReader(f)}


def _claim_tables():
    tabs = [t for t in _tables(_section(1)) if t[0][0].lower().startswith("claim")]
    assert tabs, "section 1 has no claims table"
    return tabs


def _columns(header):
    """{column index: CSV path under sr/results} from the backticked ``*.csv`` in header cells."""
    cols = {}
    for i, h in enumerate(header):
        m = re.search(r"`([^`]+\.csv)`", h)
        if m:
            cols[i] = m.group(1)
    return cols


def _claim_rows():
    for tab in _claim_tables():
        header, cols = tab[0], _columns(tab[0])
        assert cols, f"claims table {header} names no statistics CSV in its header"
        for row in tab[1:]:
            assert len(row) == len(header), f"claims row {row[0]!r} has {len(row)} cells, the header {len(header)}"
            m = _CLAIM.match(row[0])
            assert m, f"claim {row[0]!r} is not 'kernel: ARM - BASE'"
            yield header, cols, row, m.groups()


def _r3(x) -> str:
    return f"{float(x):+.3f}"


def test_every_measured_figure_is_its_csvs():
    n = 0
    for header, cols, row, (kernel, arm, base) in _claim_rows():
        for i, rel in cols.items():
            cell = row[i]
            if cell.startswith("not run"):
                continue
            m = _CELL.match(cell)
            assert m, f"{row[0]} / {header[i]}: {cell!r} is neither 'not run' nor 'diff (lo to hi)'"
            r = _stats(rel).get((kernel, arm, base))
            assert r is not None, f"{row[0]}: {rel} has no row {kernel} {arm} vs {base}"
            want = (_r3(r["diff"]), _r3(r["ci_lo"]), _r3(r["ci_hi"]))
            assert m.groups() == want, f"{row[0]} / {header[i]}: the table says {m.groups()}, {rel} {want}"
            s = _SSIM.search(cell)
            measured = "ssim_diff" in r and not math.isnan(float(r["ssim_diff"]))
            if s:
                assert measured, f"{row[0]} / {header[i]}: an SSIM figure where {rel} has none"
                want = tuple(f"{float(r[k]):+.4f}" for k in ("ssim_diff", "ssim_ci_lo", "ssim_ci_hi"))
                assert s.groups() == want, f"{row[0]} / {header[i]}: SSIM {s.groups()}, {rel} {want}"
            else:
                assert "SSIM not measured" in cell, f"{row[0]} / {header[i]}: no SSIM figure and no 'SSIM not measured'"
                assert not measured, f"{row[0]} / {header[i]}: says SSIM not measured, but {rel} has it"
            n += 1
    assert n >= 20


def test_every_thesis_figure_is_the_difference_of_its_tables():
    for _header, _, row, (kernel, arm, base) in _claim_rows():
        m = _THESIS.match(row[1])
        assert m, f"{row[0]}: thesis cell {row[1]!r} is not '+d.ddd / +d.dddd (Tn)'"
        tab = THESIS[m.group(3)]
        a, b = tab[arm][kernel], tab[base][kernel]
        assert float(m.group(1)) == pytest.approx(a[0] - b[0], abs=6e-4), f"{row[0]}: thesis PSNR {m.group(1)}"
        assert float(m.group(2)) == pytest.approx(a[1] - b[1], abs=6e-5), f"{row[0]}: thesis SSIM {m.group(2)}"


def _rule(thesis: float, lo: float, hi: float) -> str:
    if lo <= thesis <= hi:
        return "reproduced"
    if (lo > 0 and thesis > 0) or (hi < 0 and thesis < 0):
        return "partly"
    return "not reproduced"


def test_every_verdict_follows_the_rule_and_says_what_was_tested():
    for header, cols, row, _ in _claim_rows():
        verdict = row[-1]
        m = re.match(r"^\*\*([a-z ]+)\*\*", verdict)
        assert m and m.group(1) in _VERDICTS, f"{row[0]}: verdict {verdict!r} does not start with a bold verdict"
        numeric = [(i, _CELL.match(row[i])) for i in sorted(cols) if _CELL.match(row[i])]
        if not numeric:
            assert m.group(1) == "not tested", f"{row[0]}: nothing measured, so the verdict must be 'not tested'"
            continue
        # the verdict reads the longest budget measured: the first measured column (1000 steps, then 200),
        # at the CSV's precision (a bound printed +0.000 may be above 0)
        i, cell = numeric[0]
        thesis = float(_THESIS.match(row[1]).group(1))
        kernel, arm, base = _CLAIM.match(row[0]).groups()
        r = _stats(cols[i])[(kernel, arm, base)]
        want = _rule(thesis, float(r["ci_lo"]), float(r["ci_hi"]))
        assert m.group(1) == want, f"{row[0]}: verdict {m.group(1)!r}, the rule on {header[i]} gives {want!r}"
        assert re.search(r"\d+ steps", verdict), f"{row[0]}: the verdict does not name the budget it tested"
        pct = re.search(r"(\d+)% of the thesis", verdict)
        if pct:
            assert int(pct.group(1)) == round(100 * float(r["diff"]) / thesis), f"{row[0]}: {pct.group(0)}"


def test_absolute_psnr_table_is_the_1000_step_means():
    tab = next((t for t in _tables(_section(1)) if t[0][0].lower().startswith("arm, kernel")), None)
    assert tab, "section 1 has no absolute PSNR table"
    cols = _columns(tab[0])
    (ci,) = cols
    stats = _stats(cols[ci])
    for row in tab[1:]:
        m = re.match(r"^(\w+): (\S+)$", row[0])
        assert m, f"absolute row {row[0]!r} is not 'kernel: ARM'"
        kernel, arm = m.groups()
        r = stats[(kernel, arm, "Bicubic")]
        mean, half = float(r["mean"]), 3.182 * float(r["sd"]) / 2
        want = f"{mean:.3f} ({mean - half:.3f} to {mean + half:.3f})"
        assert row[ci].startswith(want), f"{row[0]}: {row[ci]!r}, {cols[ci]} gives {want}"
        assert row[ci + 1] == f"{mean + 1.322:.3f}", f"{row[0]}: Y PSNR {row[ci + 1]}"


def test_the_second_ct_sign_flips_are_all_named():
    chest, phantom = _stats("ms25_run/stats.csv"), _stats("ms25_run/stats_phantom.csv")
    assert chest.keys() == phantom.keys()
    flips = {k for k in chest if (float(chest[k]["diff"]) > 0) != (float(phantom[k]["diff"]) > 0)}
    tab = next((t for t in _tables(_section(2)) if t[0][0].lower().startswith("sign flip")), None)
    assert tab, "section 2 has no sign-flip table"
    named = set()
    for row in tab[1:]:
        m = _CLAIM.match(row[0])
        assert m, f"sign-flip row {row[0]!r} is not 'kernel: ARM - BASE'"
        named.add(m.groups())
        for cell, st in ((row[1], chest), (row[2], phantom)):
            assert cell.startswith(_r3(st[m.groups()]["diff"])), f"{row[0]}: {cell!r}"
    assert named == flips, f"not named: {sorted(flips - named)}; not flips: {sorted(named - flips)}"
    count = re.search(r"(\d+) of the (\d+) paired comparisons change sign", _section(2))
    assert count and (int(count.group(1)), int(count.group(2))) == (len(flips), len(chest))

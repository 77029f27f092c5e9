"""The CPU path of the prepared GPU check (``bench/gpu_check.sh``), so that the script cannot rot.

Runs ``bench/gpu_check.py --device cpu --quick`` as a user would (a subprocess)
and checks that the table has every row, with a finite value, every check ok,
fixed point bit-identical, that its benchmark rows are the benchmarks' own cases, and that
bad arguments are one line with exit 2.
The memory estimates are checked against the byte counts of the arrays they
describe.
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "gpu_check.py"

EXPECTED = [
    ("tests", "pytest tests/kernels/test_cuda_compile.py -k generic: passed"),
    ("tests", "pytest tests/kernels/test_cuda_compile.py -k generic: failed+errors"),
    *[("equal", f"parallel fixed {s}") for s in ("nearest s1", "bilinear s1", "nearest s2")],
    ("equal", "parallel float32 nearest s1"),
    ("equal", "parallel float32 bilinear s1"),
    ("equal", "parallel float64 nearest s2"),
    *[
        ("equal", f"C-arm {m}")
        for m in ("lut area", "lut nearest", "attenuation bilinear", "attenuation ray", "physics path lengths")
    ],
    *[("equal", f"rays {d} {m}") for d in ("float32", "float64") for m in ("siddon", "trilinear")],
    ("equal", "ray adjoint float64 siddon"),
    ("equal", "ray adjoint float64 trilinear"),
    ("bench", "parallel 16^3 view (20,-10)"),
    ("bench", "parallel 24^3 view (20,-10)"),
    ("bench", "637-view grid 12^3, counts cold"),
    ("bench", "637-view grid 12^3, counts cached"),
    ("bench", "DRRs 12^2, 2 views per ray launch"),
    ("bench", "C-arm 12^3 lut area, 12^2 frames"),
    ("bench", "SR training (cpu_ttsr, crop 32)"),
]


def _module():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_the_cpu_path_prints_every_row_with_finite_numbers(tmp_path):
    out = tmp_path / "rows.json"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--device", "cpu", "--quick", "--json", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert [(r["section"], r["check"]) for r in rows] == EXPECTED
    for r in rows:
        assert math.isfinite(r["value"]) and r["ok"], r
        assert f"| {r['check']}" in proc.stdout  # the printed table has the row
        if r["section"] == "bench":
            assert r["value"] > 0, r
        if r["section"] == "equal" and "fixed" in r["check"]:
            assert r["value"] == 0 and r["bound"] == "bit-identical"
    by = {r["check"]: r for r in rows}
    assert by["pytest tests/kernels/test_cuda_compile.py -k generic: passed"]["value"] == 1
    assert by["pytest tests/kernels/test_cuda_compile.py -k generic: failed+errors"]["value"] == 0


@pytest.mark.slow
def test_the_bench_rows_time_the_benchmarks_own_cases(monkeypatch):
    """Each bench row is built by its benchmark's case function (no copy of it here): every one is called,
    with the device under test, and its row names it."""
    import bench.bench_carm
    import bench.bench_projector
    import bench.bench_raycast
    import bench.bench_sr_train
    import bench.bench_sweep

    gc = _module()
    cases = {
        "bench_projector.view_case": (bench.bench_projector, "view_case"),
        "bench_sweep.sweep_case": (bench.bench_sweep, "sweep_case"),
        "bench_raycast.batch_case": (bench.bench_raycast, "batch_case"),
        "bench_carm.sweep_case": (bench.bench_carm, "sweep_case"),
        "bench_sr_train.step_case": (bench.bench_sr_train, "step_case"),
    }
    calls = []
    for name, (mod, attr) in cases.items():
        real = getattr(mod, attr)

        def spy(*a, _real=real, _name=name, **k):
            calls.append((_name, a, k))
            return _real(*a, **k)

        monkeypatch.setattr(mod, attr, spy)
    table = gc.Table()
    gc.run_bench(table, "cpu", True)
    assert all(r["ok"] for r in table.rows), table.render()
    assert sorted({c[0] for c in calls}) == sorted(cases)
    for name, a, k in calls:
        if name != "bench_sr_train.step_case":
            assert any(isinstance(x, str) and x == "cpu" for x in a) or k.get("device") == "cpu", name
    for r in table.rows:
        assert any(n in r["note"] for n in cases), r


@pytest.mark.parametrize(
    "args, match",
    [
        (["--device", "cuda:7"], "Warp device 'cuda:7' is not present"),
        (["--device", "cpu", "--sections", "tests,bogus"], "unknown section(s) bogus"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(args, match):
    proc = subprocess.run([sys.executable, str(SCRIPT), *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and match in lines[0] and "Traceback" not in proc.stderr


def test_memory_estimates_count_the_arrays_they_describe():
    gc = _module()
    MB = gc.MIB
    # rays: float32 mu, two vec3d (24 B) per ray, one float64 integral per ray
    assert gc.memory_estimate("rays", (133, 512, 512), (200, 200), views=16) == 4 * 133 * 512 * 512 + 16 * 200 * 200 * (
        24 + 24 + 8
    )
    # parallel float32 view: uint8 volume, float64 weight table, extents, S, D, scratch S, D, cached D, image
    n, H = 256, 256
    assert gc.memory_estimate("parallel", (n,) * 3, (H, H)) == n**3 + 256 * 8 + 8 * n * n + 6 * 4 * H * H
    # fixed point doubles the four accumulators and the cached counts
    assert (
        gc.memory_estimate("parallel", (n,) * 3, (H, H), accumulate="fixed")
        - gc.memory_estimate("parallel", (n,) * 3, (H, H))
        == 5 * 4 * H * H
    )
    # a 637-view sweep keeps every view's image and counts (float32)
    assert (
        gc.memory_estimate("sweep", (n,) * 3, (H, H), views=637) - gc.memory_estimate("parallel", (n,) * 3, (H, H))
        == 636 * 8 * H * H
    )
    assert 100 < gc.memory_estimate("sweep", (n,) * 3, (H, H), views=637) / MB < 400
    with pytest.raises(ValueError, match="unknown kind"):
        gc.memory_estimate("cone", (1, 1, 1))

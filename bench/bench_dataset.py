"""Dataset generator throughput: the SynXray RefSR recipe at 512 x 512, 1 and 2 workers.

Run the full measurement (prints a Markdown table, the numbers in ``bench/RESULTS.md``)::

    nice -n 10 python bench/bench_dataset.py --pairs 30

or the pytest-benchmark form (fewer pairs)::

    python -m pytest bench/bench_dataset.py --benchmark-columns=median,rounds

What is timed: :func:`synxray.datasets.build` of a RefSR plan (``size="L"``,
first ``--pairs`` pairs, no test groups) from one CT already loaded and
fitted, Warp backend on the CPU (1 and 2 worker processes), and for
comparison the Numba backend in one process (its kernel uses every core).  Each pair is 2 rendered 512 x 512 views and
10 written 160 x 160 PNG patches.  "images/s" counts rendered views.  Two
rates are given: *wall* (the whole build, worker start-up included) and
*steady* (between the first and the last finished task, start-up and the
first task excluded), the one that scales to a full dataset; and the CPU
seconds per view (this process and its finished workers), which a busy
machine distorts less than wall time.  The SynXray-L
projection is ``2 * 1350 + 30 * 5 = 2850`` views of 6 CT series at the steady
2-worker rate, plus 6 CT loads (``load_ct`` + fitting, measured) and one
worker start-up.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import pytest

from synxray.datasets import build, plan_refsr, prepare_volumes

L_VIEWS = 2 * 1350 + 30 * 5
N_SERIES = 6


def _ct() -> str:
    """The fetched chest CT when available, else the head phantom at 320^3."""
    try:
        from synxray.ct.examples import fetch_example

        return str(fetch_example("chest-ct-dicom"))
    except (ImportError, OSError):
        return "phantom:320"


def prepare(ct: str, work: Path, image_size: int = 512):
    """Load and fit one CT; returns (volumes, seconds)."""
    t0 = time.perf_counter()
    vols = prepare_volumes([ct], work, image_size, view="ap" if not ct.startswith("phantom") else "slice")
    return vols, time.perf_counter() - t0


def run_once(
    ct: str,
    volumes,
    workers: int,
    pairs: int,
    out: Path,
    image_size: int = 512,
    backend: str = "warp",
    splat: str = "bilinear",
    min_body: float = 0.5,
) -> dict:
    """Build ``pairs`` RefSR pairs with ``workers`` processes; returns the rates."""
    view = "ap" if not ct.startswith("phantom") else "slice"
    plan = plan_refsr(
        [ct],
        size="L",
        limit=pairs,
        test_groups=0,
        image_size=image_size,
        block=2,
        view=view,
        backend=backend,
        splat=splat,
        min_body=min_body,
    )
    marks = []
    ru0 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    summary = build(
        plan, out, volumes=volumes, workers=workers, progress=False, on_task=lambda t, n: marks.append((t, n))
    )
    ru1 = [resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum((b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime) for a, b in zip(ru0, ru1))
    steady = float("nan")
    if len(marks) >= 3:
        marks.sort()
        steady = sum(n for _, n in marks[1:]) / (marks[-1][0] - marks[0][0])
    return {
        "workers": workers,
        "backend": backend,
        "views": summary["views"],
        "files": summary["files"],
        "seconds": summary["seconds"],
        "wall": summary["images_per_s"],
        "steady": steady,
        "startup": marks[0][0] if marks else float("nan"),
        "cpu_per_view": cpu / max(1, summary["views"]),
    }


@pytest.mark.parametrize("workers", [1, 2])
def test_refsr_throughput(benchmark, workers, tmp_path_factory):
    work = tmp_path_factory.mktemp("vol")
    ct = "phantom:256"
    vols, _ = prepare(ct, work, 256)
    benchmark.group = "dataset refsr 256x256"
    n = iter(range(100))

    def once():
        run_once(ct, vols, workers, 8, tmp_path_factory.mktemp(f"w{workers}_{next(n)}"), image_size=256)

    benchmark.pedantic(once, rounds=1, iterations=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=30, help="pairs per run (default 30)")
    ap.add_argument("--ct", default=None, help="CT spec (default: the fetched chest CT)")
    ap.add_argument("--splat", default="bilinear", help="recipe splat mode (default bilinear, the recipe default)")
    ap.add_argument("--min-body", type=float, default=0.5, help="recipe crop body fraction (default 0.5)")
    a = ap.parse_args()
    ct = a.ct or _ct()
    tmp = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    try:
        vols, load_s = prepare(ct, tmp / "work")
        print(
            f"CT {ct}: loaded and fitted in {load_s:.1f} s, fitted volume {vols[0]['fitted_shape']}, "
            f"load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} CPUs; splat {a.splat}, min body {a.min_body}"
        )
        mode = dict(splat=a.splat, min_body=a.min_body)
        rows = [run_once(ct, vols, w, a.pairs, tmp / f"out{w}", **mode) for w in (1, 2)]
        rows.append(run_once(ct, vols, 1, a.pairs, tmp / "numba", backend="numba", **mode))
        print(f"load average after: {os.getloadavg()[0]:.2f}")
        print(
            "\n| backend, workers | views | patches | time (s) | images/s wall | images/s steady | first task done (s) "
            "| CPU s per view |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r['backend']}, {r['workers']} | {r['views']} | {r['files']} | {r['seconds']:.1f} | {r['wall']:.2f} | "
                f"{r['steady']:.2f} | {r['startup']:.1f} | {r['cpu_per_view']:.3f} |"
            )
        two = rows[1]
        proj = L_VIEWS / two["steady"] + N_SERIES * load_s + two["startup"]
        print(
            f"\nSynXray-L ({L_VIEWS} views from {N_SERIES} series) at the steady 2-worker rate: "
            f"{proj / 60:.1f} min ({L_VIEWS / two['steady'] / 60:.1f} min rendering and writing, "
            f"{N_SERIES * load_s / 60:.1f} min loading {N_SERIES} CTs)"
        )
        cpu = rows[0]["cpu_per_view"]
        print(
            f"From CPU time ({cpu:.3f} s per view, 1 worker), an otherwise idle {os.cpu_count()}-core machine "
            f"would render SynXray-L in about {L_VIEWS * cpu / min(2, os.cpu_count() or 1) / 60:.1f} min "
            f"with 2 workers ({min(2, os.cpu_count() or 1) / cpu:.2f} images/s)"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

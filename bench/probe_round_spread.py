"""Why a cold view's median is far above its minimum on this VM: time each thread's part of every round.

Run: ``python bench/probe_round_spread.py [N] [ROUNDS]`` (default 256 30) from the repository root.

One random uint8 N^3 volume, a resident Numba ``Projector`` with the count cache off (every round
computes S and D, "counts cold"), one view at (20, -10) on every CPU.  For each round it prints the
wall time of the render and, per partition (one thread each), when the part started and how long it
ran, plus the steal and busy shares of ``/proc/stat`` over all rounds (:mod:`bench.machine`).  When
the parts of one round take different times although they have the same number of voxels, the vCPU
of the slow one was not getting a whole core.
"""
import sys
import time
from pathlib import Path

import numpy as np

import synxray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
from bench import machine  # noqa: E402
from synxray.kernels import project_numba, threads  # noqa: E402


def main(n=256, rounds=30):
    vol = np.random.default_rng(0).integers(0, 256, (n, n, n), dtype=np.uint8)
    proj = synxray.Projector(vol, backend="numba", device="cpu", cache_counts=False)
    for _ in range(3):
        proj.render((20.0, -10.0))
    log = []
    run_parts = threads.run_parts

    def timed_parts(fn, parts):
        def part(p, lo, hi):
            t = time.perf_counter()
            out = fn(p, lo, hi)
            log.append((p, t, time.perf_counter()))
            return out
        return run_parts(part, parts)

    project_numba.run_parts = timed_parts
    walls = []
    snap = machine.snapshot()
    try:
        for _ in range(rounds):
            log.clear()
            t = time.perf_counter()
            proj.render((20.0, -10.0))
            walls.append(time.perf_counter() - t)
            parts = " ".join(f"part {p}: start +{(a - t) * 1e3:.1f} ms, ran {(b - a) * 1e3:.1f} ms"
                             for p, a, b in sorted(log))
            print(f"{walls[-1] * 1e3:6.1f} ms | {parts}")
    finally:
        project_numba.run_parts = run_parts
    w = np.array(walls) * 1e3
    print(f"N={n}, {rounds} rounds: min {w.min():.1f} ms, median {np.median(w):.1f} ms, max {w.max():.1f} ms; "
          f"{machine.since(snap)}")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))

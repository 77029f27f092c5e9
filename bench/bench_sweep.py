"""The thesis's C-arm grid sweep: 637 views of the 256^3 head phantom at 256x256, Numba backend.

Run with::

    nice -n 10 python -m pytest bench/bench_sweep.py --benchmark-columns=min,rounds --benchmark-json=sweep.json

Grid tx in [-120, 120], ty in [-30, 30], 5 degree steps, stops inclusive:
49 x 13 = 637 views (thesis 4.4, its C-arm simulator's pre-generated set).
``test_sweep_command`` times ``synxray sweep`` end to end (phantom, upload,
637 renders, 637 PNG files); ``test_projector_sweep`` times the rendering
alone in blocks of 16 views, as the command does.  Kernels are compiled
before the timed region.  ``extra_info`` records the process CPU seconds
and the load average, since wall time on a shared machine says little alone.
"""

import os
import time

import numpy as np
import pytest

import synxray
from synxray.cli import main
from synxray.commands.sweep import grid
from synxray.io import phantom_volume

SIZE = 256
ANGLES = [(x, y) for x in grid(-120, 120, 5, "x") for y in grid(-30, 30, 5, "y")]


def _timed(benchmark, fn, *args):
    """One round; also records CPU seconds (all threads) and the load average, for a shared machine."""
    load0 = os.getloadavg()[0]
    cpu0 = time.process_time()
    out = benchmark.pedantic(fn, args=args, rounds=1, iterations=1)
    benchmark.extra_info["cpu_s"] = round(time.process_time() - cpu0, 2)
    benchmark.extra_info["loadavg_1min_before_after"] = (round(load0, 2), round(os.getloadavg()[0], 2))
    benchmark.extra_info["cpus"] = os.cpu_count()
    return out


@pytest.fixture(scope="module")
def warm():
    """Compile the Numba kernels once, outside the timed region."""
    synxray.Projector(synxray.head_phantom(16), backend="numba").render((20.0, -10.0))


def test_sweep_command(benchmark, tmp_path, warm, capsys):
    assert len(ANGLES) == 637
    benchmark.group = "C-arm grid 637 views, 256^3 phantom, 256x256"
    argv = ["sweep", f"phantom:{SIZE}", "-o", str(tmp_path / "carm"), "--x", "-120", "120", "5",
            "--y", "-30", "30", "5", "--backend", "numba"]
    rc = _timed(benchmark, main, argv)
    assert rc == 0
    assert len(list((tmp_path / "carm").glob("view_*.png"))) == 637


def test_projector_sweep(benchmark, warm):
    benchmark.group = "C-arm grid 637 views, 256^3 phantom, 256x256"
    proj = synxray.Projector(phantom_volume(SIZE), backend="numba")

    def run():
        for b in range(0, len(ANGLES), 16):
            views = proj.sweep(ANGLES[b : b + 16])
        return views

    last = _timed(benchmark, run)
    assert last.shape[1:] == (SIZE, SIZE) and np.isfinite(last.numpy()).all()

"""Many views of one resident volume: the thesis's C-arm grid, 512^3 sweeps, and the SynXray-L view rate.

Run with::

    python -m pytest bench/bench_sweep.py --benchmark-columns=median,min,rounds --benchmark-json=sweep.json

- ``test_carm_grid``: 637 views (tx in [-120, 120], ty in [-30, 30], 5 degree
  steps, stops inclusive: 49 x 13, thesis 4.4) of the 256^3 head phantom at
  256 x 256, rendering only, in blocks of 16 views as ``synxray sweep`` does.
  ``cold``: the count cache is cleared and a new Projector built before the
  round (counts computed for every view); ``warm``: the same projector again
  (counts cached, extents found).
- ``test_sweep_512``: the first 64 views of that grid, 512^3 phantom at 512 x 512.
- ``test_sweep_command``: ``synxray sweep`` end to end (phantom, 637 renders,
  637 PNG files), cold counts.
- ``test_dataset_view``: one SynXray-L style view, 512 x 512 from a volume whose
  box diagonal spans the detector (phantom 280 x 300 x 300, the shape the
  fetched chest CT gets), nearest and bilinear, cold counts (dataset views
  never repeat an angle).  SynXray-L is 1350 pairs x 2 views + 30 test groups
  x 5 views = 2850 views; ``extra_info`` gives that projection.

Kernels are compiled before every timed region.  ``extra_info`` records
views/s, process CPU seconds and the load average before and after.
"""

import time

import numpy as np
import pytest

import synxray
from bench import machine
from synxray.cli import main
from synxray.commands.sweep import grid
from synxray.kernels.threads import cpu_count
from synxray.parallel.projector import COUNT_CACHE

GRID = [(x, y) for x in grid(-120, 120, 5, "x") for y in grid(-30, 30, 5, "y")]
BACKENDS = ["warp", "numba"]
L_VIEWS = 2 * 1350 + 30 * 5


def _timed(benchmark, fn, views):
    snap = machine.snapshot()
    cpu0 = time.process_time()
    out = benchmark.pedantic(fn, rounds=1, iterations=1)
    sec = benchmark.stats.stats.median
    benchmark.extra_info.update(
        {
            "views": views,
            "views_per_s": round(views / sec, 1),
            "ms_per_view": round(1e3 * sec / views, 2),
            "cpu_s": round(time.process_time() - cpu0, 2),
            "threads": cpu_count(),
            **machine.since(snap),
        }
    )
    return out


def warm_kernels(backend, device="cpu", **kw):
    """Compile the sweep kernels of ``backend`` on ``device`` (a 16^3 phantom), outside any timing."""
    synxray.Projector(synxray.head_phantom(16), backend=backend, device=device, **kw).sweep([(20.0, -10.0)] * 3)


def _blocks(proj, angles, block=16):
    for b in range(0, len(angles), block):
        views = proj.sweep(angles[b : b + block])
    return views


def sweep_case(vol, backend="numba", device="cpu", views=GRID, block=16, **kw):
    """A new :class:`synxray.Projector` on ``vol``, the count cache cleared, and a call sweeping ``views``.

    The call renders ``views`` in blocks of ``block`` (as ``synxray sweep`` does) and
    returns the last block, (b, h, w) float32.  Its first run computes every view's
    counts (cold); later runs reuse them and the per-line extents (warm).  Returns
    ``(projector, call)``.
    """
    COUNT_CACHE.clear()
    proj = synxray.Projector(vol, backend=backend, device=device, **kw)
    return proj, lambda: _blocks(proj, views, block)


def _sweep_case(benchmark, backend, counts, n, views):
    """Time ``views`` of the ``n``^3 phantom; cold counts: the cache is cleared first."""
    vol = synxray.head_phantom(n)
    warm_kernels(backend)
    _, run = sweep_case(vol, backend, "cpu", views)
    if counts == "warm":
        run()
    return _timed(benchmark, run, len(views))


@pytest.mark.parametrize("counts", ["cold", "warm"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_carm_grid(benchmark, backend, counts):
    assert len(GRID) == 637
    benchmark.group = f"C-arm grid 637 views, 256^3 phantom -> 256^2, counts {counts}"
    last = _sweep_case(benchmark, backend, counts, 256, GRID)
    assert last.shape[1:] == (256, 256) and np.isfinite(last.numpy()).all()


@pytest.mark.parametrize("counts", ["cold", "warm"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_sweep_512(benchmark, backend, counts):
    views = GRID[::10][:64]
    benchmark.group = f"{len(views)} grid views, 512^3 phantom -> 512^2, counts {counts}"
    _sweep_case(benchmark, backend, counts, 512, views)


def test_sweep_command(benchmark, tmp_path):
    benchmark.group = "synxray sweep: 637 views, 256^3 phantom, 256x256 PNGs, counts cold"
    warm_kernels("numba")
    COUNT_CACHE.clear()
    argv = ["sweep", "phantom:256", "-o", str(tmp_path / "carm"), "--x", "-120", "120", "5", "--y", "-30", "30", "5"]
    rc = _timed(benchmark, lambda: main(argv), len(GRID))
    assert rc == 0
    assert len(list((tmp_path / "carm").glob("view_*.png"))) == 637


@pytest.mark.parametrize("splat", ["nearest", "bilinear"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_dataset_view(benchmark, backend, splat):
    benchmark.group = f"SynXray-L view: 280x300x300 -> 512^2, {splat}, counts cold"
    vol = synxray.head_phantom((280, 300, 300))
    rng = np.random.default_rng(0)
    angles = [tuple(float(a) for a in rng.uniform(-180, 180, 2)) for _ in range(16)]
    warm_kernels(backend, splat=splat)
    _, run = sweep_case(vol, backend, "cpu", angles, block=2, detector_shape=(512, 512), splat=splat)
    _timed(benchmark, run, len(angles))
    per_view = benchmark.stats.stats.median / len(angles)
    benchmark.extra_info["synxray_L_render_minutes"] = round(L_VIEWS * per_view / 60, 2)

"""Projector run time, one view at (20, -10): Warp on 1 thread, Warp on all cores, Numba, the dictionary.

Run with::

    python -m pytest bench/bench_projector.py --benchmark-columns=median,min,max,rounds \
        --benchmark-json=bench_projector.json
    python bench/report.py bench_projector.json

Volumes: ``random`` (uniform uint8, nothing to skip: the issue-10 anchor) and
the embedded head ``phantom`` (78% air), at 128^3, 256^3 and 512^3, and the
fetched chest CT resampled to 256^3 (``chest``, ``bench.bench_carm.chest_ct_256``;
real CT has little air to skip: noise above -1000 HU, the table), detector = (h, w).  Compilation and the first call are outside the timed
region; the Projector is built once, as a view loop would.

``counts`` says what each round computes:

- ``cold``: the count cache is off, every round computes S and D: what every
  new angle costs (the issue's "counts cold").
- ``warm``: D is cached and the projector has found its per-line extents, so a
  round is the S pass over the non-air voxels: a repeated geometry.

``extra_info`` has the G voxel updates per second per core (voxels of the
volume / median / threads), the thread count, the load average before and
after and the hypervisor steal share during the rounds (:mod:`bench.machine`),
since this machine is a shared VM.
"""

import numpy as np
import pytest

import synxray
from bench import machine
from synxray.kernels import project_dict
from synxray.kernels.threads import cpu_count
from synxray.parallel.projector import COUNT_CACHE
from synxray.parallel.rotation import rotation_matrix

ANGLES = (20.0, -10.0)
SIZES = (128, 256, 512)
CORES = cpu_count()
CONFIGS = {  # name: (backend, threads)
    "warp-1thread": ("warp", 1),
    "warp-allcores": ("warp", CORES),
    "numba-allcores": ("numba", CORES),
}


def view_case(vol, backend="numba", device="cpu", threads=None, counts="cold", angles=ANGLES):
    """A resident :class:`synxray.Projector` on ``vol`` and a call that renders one view at ``angles``.

    ``counts="cold"``: the count cache is off, every call computes S and D (a new
    angle); ``"warm"``: D is cached and the per-line extents are found, so a call is
    the S pass over the non-air voxels.  Kernels are compiled and the cache filled
    here, outside any timing.  Returns ``(projector, call)``; ``call()`` returns the
    (h, w) float32 tensor (on the projector's device).
    """
    COUNT_CACHE.clear()
    proj = synxray.Projector(vol, backend=backend, device=device, threads=threads, cache_counts=(counts == "warm"))
    proj.render(angles)  # compile, fill the count cache
    proj.render(angles)  # second pass: finds the per-line extents
    return proj, lambda: proj.render(angles)


@pytest.fixture(
    scope="module",
    params=[(k, s) for k in ("random", "phantom") for s in SIZES] + [("chest", 256)],
    ids=lambda p: f"{p[0]}-{p[1]}^3",
)
def volume(request):
    kind, n = request.param
    if kind == "chest":
        from bench.bench_carm import chest_ct_256

        chest = chest_ct_256()
        if chest is None:
            pytest.skip("chest CT not fetched: run `synxray fetch-example chest-ct-dicom` first")
        return kind, chest.gray
    if kind == "random":
        return kind, np.random.default_rng(0).integers(0, 256, (n, n, n), dtype=np.uint8)
    return kind, synxray.head_phantom(n)


@pytest.mark.parametrize("counts", ["cold", "warm"])
@pytest.mark.parametrize("config", list(CONFIGS))
def test_render(benchmark, volume, config, counts):
    kind, vol = volume
    backend, threads = CONFIGS[config]
    n = vol.shape[0]
    benchmark.group = f"one view (20, -10), {kind} {n}^3 -> {n}^2, counts {counts}"
    _, view = view_case(vol, backend, "cpu", threads, counts)
    snap = machine.snapshot()
    rounds = 5 if n >= 512 else 15
    benchmark.pedantic(view, rounds=rounds, iterations=1, warmup_rounds=1)
    med = benchmark.stats.stats.median
    benchmark.extra_info.update(
        {
            "threads": threads,
            "counts": counts,
            "volume": kind,
            "G_voxel_updates_per_s_per_core": round(vol.size / med / threads / 1e9, 3),
            "min_ms": round(benchmark.stats.stats.min * 1e3, 2),
            **machine.since(snap),
        }
    )


def test_dictionary(benchmark):
    vol = synxray.head_phantom(64)
    benchmark.group = "dictionary reference (thesis Algorithm 1 and 2), phantom 64^3"
    benchmark.pedantic(
        project_dict.project,
        args=(vol, rotation_matrix(*ANGLES), vol.shape[1:], synxray.LUT(), 3.6),
        rounds=1,
        iterations=1,
    )

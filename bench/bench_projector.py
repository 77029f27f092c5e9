"""Projector run time: Warp (each device present), Numba, and the dictionary reference.

Run with::

    python -m pytest bench/bench_projector.py --benchmark-columns=median,min,max,rounds

One view of the embedded head phantom (air included, as in real CT) at angles
(20, -10), detector = (h, w).  The first call (compilation, upload) is outside
the timed region: the Projector is built once, as a view loop would.

``test_warp`` / ``test_numba`` ``[full]`` time a full view (S and D, count
cache off): what every new angle of a sweep costs.  ``[cached]`` times a
repeat of a geometry whose counts D are cached: only the S pass over the
non-air box.
"""

import numpy as np
import pytest

import synxray
from synxray.kernels import project_dict
from synxray.geometry import fixed_matrix, rotation_matrix

ANGLES = (20.0, -10.0)
SIZES = (64, 128, 256, 512)


@pytest.fixture(scope="module", params=SIZES, ids=lambda s: f"{s}^3")
def volume(request):
    return synxray.head_phantom(request.param)


def _bench(benchmark, proj):
    proj.render(ANGLES)  # compile and warm up
    rounds = 5 if proj.shape[0] >= 512 else 20
    benchmark.pedantic(proj.render, args=(ANGLES,), rounds=rounds, iterations=1, warmup_rounds=1)


@pytest.mark.parametrize("cached", [False, True], ids=["full", "cached"])
def test_warp(benchmark, volume, device, cached):
    benchmark.group = f"render {volume.shape[0]}^3"
    _bench(benchmark, synxray.Projector(volume, backend="warp", device=device, cache_counts=cached))


@pytest.mark.parametrize("cached", [False, True], ids=["full", "cached"])
def test_numba(benchmark, volume, cached):
    benchmark.group = f"render {volume.shape[0]}^3"
    _bench(benchmark, synxray.Projector(volume, backend="numba", cache_counts=cached))


def test_dictionary(benchmark, volume):
    if volume.shape[0] > 128:
        pytest.skip("the dictionary reference takes minutes and GBs beyond 128^3")
    benchmark.group = f"render {volume.shape[0]}^3"
    m = rotation_matrix(*ANGLES)
    lut = synxray.LUT()
    det = volume.shape[1:]
    benchmark.pedantic(project_dict.project, args=(volume, m, det, lut, 3.6), rounds=1, iterations=1)

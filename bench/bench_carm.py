"""C-arm sweep frame rate: 256 x 256 cone-beam views of a 256^3 volume (real-time target 30 fps).

Run with::

    nice -n 10 python -m pytest bench/bench_carm.py --benchmark-columns=median,min,max,rounds

The volume is the embedded head phantom in HU (air -1000 HU around the
head, as in real CT; 22 % of the voxels are not air), 1 mm voxels.  The
C-arm orbits -60..+60 degrees LAO/RAO at 10 degrees cranial, SID 750 mm,
SDD 1200 mm, 256 x 256 pixels of 1.6 mm, so a voxel at the isocentre
projects to one pixel (``supersample=1``) and the head fills the detector.  The projector is built once (volume resident, kernels
compiled) outside the timed region; a round renders the whole sweep.
``extra_info["fps"]`` is frames per second of the median round.
"""

import time

import numpy as np
import pytest

import synxray
from synxray.carm import Geometry
from synxray.carm_render import CarmProjector

VIEWS = 13
BASE = Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, secondary=10.0)
SWEEP = [BASE.with_pose(float(a), 10.0) for a in np.linspace(-60.0, 60.0, VIEWS)]


@pytest.fixture(scope="module")
def hu256():
    return synxray.head_phantom(256, hu=True)


def _bench(benchmark, proj, model):
    benchmark.group = f"carm sweep {VIEWS} x 256^2 from 256^3 ({model})"
    proj.sweep(SWEEP[:2])  # compile and warm up
    benchmark.pedantic(proj.sweep, args=(SWEEP,), rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info["fps"] = VIEWS / benchmark.stats.stats.median
    # CPU seconds per view over all threads (the wall time above depends on what else runs)
    c = time.process_time()
    proj.sweep(SWEEP)
    benchmark.extra_info["cpu_s_per_view"] = (time.process_time() - c) / VIEWS
    benchmark.extra_info["views"] = VIEWS


@pytest.mark.parametrize("model", ["attenuation", "lut"])
def test_carm_numba(benchmark, hu256, model):
    _bench(benchmark, CarmProjector(hu256, model=model, supersample=1, backend="numba"), model)


@pytest.mark.parametrize("model", ["attenuation", "lut"])
def test_carm_warp(benchmark, hu256, device, model):
    _bench(benchmark, CarmProjector(hu256, model=model, supersample=1, backend="warp", device=device), model)


def test_carm_attenuation_nearest_numba(benchmark, hu256):
    _bench(benchmark, CarmProjector(hu256, model="attenuation", splat="nearest", supersample=1, backend="numba"),
           "attenuation, nearest")

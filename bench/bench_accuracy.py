"""Render modes: run time, with the error against the analytic reference recorded beside it.

Run with::

    python -m pytest bench/bench_accuracy.py --benchmark-columns=median,min,max,rounds

One view at (30, 15) of the analytic Shepp-Logan head voxelised at 128^3 on a
184^2 detector (oblique views uncropped), for every mode of issue 4 on every
(backend, device) pair present.  ``benchmark.extra_info`` carries the RMSE and
the max abs error (gray levels, ``clip(I, 0, 255)`` against the exact
``clip(I*, 0, 255)`` of :func:`synxray.parallel.analytic.reference_image`, over bins
whose ray meets the box), so ``--benchmark-json`` keeps both axes of the
run-time/error trade-off.  ``bench/accuracy_study.py`` is the full study
(256^3, five views, the table in ``bench/RESULTS.md``).
"""

import numpy as np
import pytest

import synxray
from synxray.parallel import analytic as an

SIZE = 128
DET = (184, 184)
ANGLES = (30.0, 15.0)
LAM = 3.6

MODES = {
    "nearest": dict(),
    "nearest-float64": dict(accumulate="float64"),
    "nearest-fixed": dict(accumulate="fixed"),
    "bilinear": dict(splat="bilinear"),
    "supersample2": dict(supersample=2),
    "supersample3": dict(supersample=3),
    "nearest-air64": dict(air_threshold=64),
    "nearest-cachedD": dict(cache_counts=True),
}


@pytest.fixture(scope="module")
def phantom():
    ph = an.shepp_logan_head()
    vol = an.voxelize(ph, (SIZE,) * 3)
    ref, chord = an.reference_image(ph, vol.shape, ANGLES, DET, lam=LAM, return_chords=True)
    return vol, np.clip(ref, 0, 255), chord > 0


@pytest.mark.parametrize("mode", list(MODES), ids=list(MODES))
def test_mode(benchmark, phantom, backend_device, mode):
    backend, device = backend_device
    vol, ref, hit = phantom
    kw = dict(MODES[mode])
    kw.setdefault("cache_counts", False)
    proj = synxray.Projector(vol, backend=backend, device=device, detector_shape=DET, lam=LAM, **kw)
    img = proj.render(ANGLES).cpu().numpy()  # compile, warm up (and fill the count cache when enabled)
    e = np.clip(img.astype(np.float64), 0, 255)[hit] - ref[hit]
    benchmark.group = f"modes {SIZE}^3 {backend}-{device}"
    benchmark.extra_info.update(rmse=float(np.sqrt(np.mean(e * e))), max_abs=float(np.abs(e).max()))
    rounds = 2 if mode == "supersample3" else 5
    benchmark.pedantic(proj.render, args=(ANGLES,), rounds=rounds, iterations=1, warmup_rounds=0)
    assert np.isfinite(img).all()

"""A fixed set of C-arm views, every model x method x backend x level, against values recorded before the engine
was split into prepared volume, renderers and preview policy (tests/data/carm_golden.npz).

The recording was made by the monolithic ``CarmProjector`` (commit 5274c9a; the attenuation cases that took its
default method name it now, ``method="ray"``, since the default became Joseph rays) with
``SYNXRAY_RECORD_GOLDEN=1 python -m pytest tests/carm/test_carm_golden.py``.  On the CPU backends the refactored
engine must give the same float32 bits.  The recording holds the CPU identity too (``cpu`` key): on another
CPU, where LLVM or Numba may pick other instructions, the check falls back to a tolerance and says so; CUDA
(atomics in another order) is compared with the same tolerance.  The lut views at ``counts="box"`` took the
float32 four-tap weights pass after the recording (``FAST_WEIGHTS``): they are held to the recorded float64
splat within 1e-4 relative.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import numpy as np
import pytest

from synxray.carm import CarmProjector, Geometry, Needle, render_carm
from synxray.physics import Spectrum

GOLDEN = Path(__file__).parent / "data" / "carm_golden.npz"
RECORD = os.environ.get("SYNXRAY_RECORD_GOLDEN") == "1"
SPACING = (0.9, 0.8, 1.1)


def _cpu_id() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                return line.split(":", 1)[1].strip()[:400]
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _hu() -> np.ndarray:
    """A 37 x 40 x 43 HU volume (odd axes: padded levels): a body of soft tissue with bone, lung and an air margin."""
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n) for n in (37, 40, 43)], indexing="ij")
    hu = np.full((37, 40, 43), -1000.0, np.float32)
    body = (y / 0.8) ** 2 + (x / 0.7) ** 2 < 1
    hu[body] = 40.0
    hu[body & ((y - 0.3) ** 2 + (x + 0.2) ** 2 < 0.05)] = 900.0
    hu[body & ((y + 0.2) ** 2 + (x - 0.25) ** 2 < 0.07) & (np.abs(z) < 0.6)] = -800.0
    hu[(np.abs(y + 0.9) < 0.04) & (np.abs(x) < 0.8)] = 100.0  # a couch apart from the body
    rng = np.random.default_rng(3)
    hu += rng.normal(0, 15, hu.shape).astype(np.float32) * body
    return hu


GEOMS = {
    "cone": Geometry(detector_shape=(24, 28), pixel_pitch=(2.2, 2.0), primary=25.0, secondary=-10.0, sid=300.0),
    "parallel": Geometry(detector_shape=(20, 22), pixel_pitch=(2.1, 2.4), primary=-40.0, projection="parallel"),
    "wide": Geometry(detector_shape=(16, 16), pixel_pitch=(6.0, 6.0), primary=70.0, secondary=20.0, sid=280.0),
    "coarse": Geometry(detector_shape=(24, 28), pixel_pitch=(5.0, 5.0), primary=-30.0, sid=300.0),
}
NEEDLE = Needle(hub=(5.0, 10.0, 12.0), tip=(25.0, 20.0, 30.0), radius=1.0)

# name -> (CarmProjector keywords, geometry names, render keywords)
_CASES = {}
for be in ("warp", "numba"):
    for sp in ("area", "nearest", "bilinear"):
        for L in (0, 1):
            _CASES[f"lut-{sp}-exact-L{L}-{be}"] = (dict(model="lut", splat=sp, counts="exact", lod=L), "cone", {})
        _CASES[f"att-{sp}-L0-{be}"] = (dict(model="attenuation", splat=sp), "cone", {})
    for L in (0, 1, 2):
        _CASES[f"lut-area-box-L{L}-{be}"] = (dict(model="lut", counts="box", lod=L), "coarse", {})
        _CASES[f"lut-area-exact-coarse-L{L}-{be}"] = (dict(model="lut", counts="exact", lod=L), "coarse", {})
        _CASES[f"att-ray-L{L}-{be}"] = (dict(model="attenuation", method="ray", lod=L), "cone", {})
        _CASES[f"att-area-L{L}-{be}"] = (dict(model="attenuation", splat="area", lod=L), "cone", {})
    _CASES[f"lut-parallel-{be}"] = (dict(model="lut"), "parallel", {})
    _CASES[f"att-ray-parallel-{be}"] = (dict(model="attenuation", method="ray"), "parallel", {})
    _CASES[f"att-area-parallel-{be}"] = (dict(model="attenuation", splat="area"), "parallel", {})
    _CASES[f"lut-auto-wide-{be}"] = (dict(model="lut", lod="auto"), "wide", {})
    _CASES[f"att-ray-auto-wide-{be}"] = (dict(model="attenuation", method="ray", lod="auto"), "wide", {})
    _CASES[f"lut-needle-{be}"] = (dict(model="lut"), "cone", {"needle": NEEDLE})
    _CASES[f"att-ray-needle-{be}"] = (dict(model="attenuation", method="ray"), "cone", {"needle": NEEDLE})
    _CASES[f"att-area-needle-L1-{be}"] = (dict(model="attenuation", splat="area", lod=1), "cone", {"needle": NEEDLE})
    _CASES[f"lut-body-{be}"] = (dict(model="lut", air_hu=-500.0, body=True), "cone", {})
    _CASES[f"att-body-{be}"] = (dict(model="attenuation", splat="area", air_hu=-500.0, body=True), "cone", {})
    _CASES[f"lut-nearest-ss2-{be}"] = (dict(model="lut", splat="nearest", supersample=2), "cone", {})
    _CASES[f"lut-sweep-{be}"] = (dict(model="lut"), ("cone", "cone"), {})
    _CASES[f"att-sweep-mixed-{be}"] = (dict(model="attenuation", method="ray", lod="auto"), ("cone", "coarse"), {})
for L in (0, 1):
    _CASES[f"physics-L{L}-warp"] = (
        dict(model="physics", spectrum=Spectrum.monochromatic(60.0), lod=L),
        "cone",
        {},
    )
_CASES["physics-needle-warp"] = (
    dict(model="physics", spectrum=Spectrum.monochromatic(60.0)),
    "cone",
    {"needle": NEEDLE},
)
_CASES["physics-noise-warp"] = (
    dict(model="physics", spectrum=Spectrum.monochromatic(60.0), noise=True, seed=5, mas=0.05),
    "cone",
    {},
)


#: lut views whose level-0 weights pass became the fast float32 one (``counts`` other than "exact", area splat)
#: after the recording: compared to it within float32 rounding of the positions, not bit for bit
FAST_WEIGHTS = {
    n
    for n, (kw, _, _) in _CASES.items()
    if kw.get("model") == "lut" and kw.get("counts") != "exact" and kw.get("splat", "area") == "area"
}


def _render(name, device):
    kw, gname, rkw = _CASES[name]
    backend = name.rsplit("-", 1)[1]
    kw = dict(kw, backend=backend)
    if backend == "warp":
        kw["device"] = device
    vol = _hu()
    if name.startswith("lut-parallel"):  # the one-call path, from a gray array
        from synxray.ct.volume import hu_to_gray

        return render_carm(hu_to_gray(vol), GEOMS[gname], spacing=SPACING, **kw)
    proj = CarmProjector(vol, spacing=SPACING, **kw)
    if isinstance(gname, tuple):
        return proj.sweep([GEOMS[g] for g in gname], **rkw)
    return proj.render(GEOMS[gname], **rkw)


def _arrays(out) -> dict:
    res = {"image": out.image}
    if out.integral is not None:
        res["integral"] = out.integral
    if out.path_lengths is not None:
        res["path_lengths"] = out.path_lengths
    return {k: v.detach().cpu().numpy() for k, v in res.items()}


def test_record_golden():
    """Only with SYNXRAY_RECORD_GOLDEN=1: writes the recording (run once, on the code the recording belongs to)."""
    if not RECORD:
        pytest.skip("recording is made with SYNXRAY_RECORD_GOLDEN=1 only")
    data = {"cpu": np.array(_cpu_id())}
    for name in _CASES:
        for k, v in _arrays(_render(name, "cpu")).items():
            data[f"{name}/{k}"] = v
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, **data)


@pytest.fixture(scope="module")
def golden():
    if not GOLDEN.exists():
        pytest.fail(f"{GOLDEN} is missing: the recording is committed with this test")
    with np.load(GOLDEN, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("name", sorted(_CASES))
def test_view_matches_recording(name, golden, device):
    if RECORD:
        pytest.skip("recording run")
    if name.endswith("-numba") and device != "cpu":
        pytest.skip("the Numba backend runs on the CPU only")
    got = _arrays(_render(name, device))
    want = {k.split("/", 1)[1]: v for k, v in golden.items() if k.startswith(name + "/")}
    assert sorted(got) == sorted(want), f"{name}: outputs {sorted(got)} against recorded {sorted(want)}"
    exact = device == "cpu" and str(golden["cpu"]) == _cpu_id() and name not in FAST_WEIGHTS
    for k, v in want.items():
        assert got[k].shape == v.shape and got[k].dtype == v.dtype
        assert np.isfinite(got[k]).all()
        if exact:
            np.testing.assert_array_equal(got[k], v, err_msg=f"{name}/{k}: not bit-identical to the recording")
        elif name in FAST_WEIGHTS:
            # the float32 four-tap weights pass against the recorded float64 nine-tap splat: the same splat to the
            # rounding of float32 positions
            np.testing.assert_allclose(got[k], v, rtol=1e-4, atol=1e-4 * float(np.abs(v).max()), err_msg=name)
        else:
            # another CPU or a GPU: float32 sums in another order
            np.testing.assert_allclose(got[k], v, rtol=2e-5, atol=2e-5 * float(np.abs(v).max()), err_msg=name)

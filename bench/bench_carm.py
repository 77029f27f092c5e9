"""C-arm frame rate: 256 x 256 cone-beam views of a 256^3 volume (real-time target 30 fps), and the air table.

Run the frame-rate benchmarks with::

    synxray fetch-example chest-ct-dicom          # once: the real chest CT (~/.cache/synxray)
    python -m pytest bench/bench_carm.py --benchmark-columns=median,min,max,rounds --benchmark-json=carm.json

the air-threshold / body-mask error table (bench/RESULTS.md) with::

    python bench/bench_carm.py --air-table

and a quick table of rates (5 views per case, one sweep each, printed as it goes) with::

    python bench/bench_carm.py --rates

Volumes: the embedded head phantom in HU (1 mm voxels, 22 % not air) and the
fetched chest CT (``load_ct(..., view="ap")``, 512 x 470 x 512 at 0.703 mm,
resampled by linear interpolation to 256^3: 1.41 x 1.29 x 1.41 mm).  The
C-arm orbits -60..+60 degrees LAO/RAO at 10 degrees cranial, SID 750 mm,
SDD 1200 mm, 256 x 256 pixels of 1.6 mm.  A round renders the 13-view sweep
with a resident ``CarmProjector`` built outside the timed region (volume
uploaded, kernels compiled).  ``lut`` rows are timed with the counts ``D``
cold (cleared before every round: every view computes them) and warm (kept
from the previous round: the same 13 geometries again).
``extra_info``: ``fps`` of the median round, CPU seconds per view over all
threads, the split, the cropped box.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry
from synxray.carm.projector import CarmProjector

VIEWS = 13
BASE = Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, secondary=10.0)
SWEEP = [BASE.with_pose(float(a), 10.0) for a in np.linspace(-60.0, 60.0, VIEWS)]
#: The scene-skipping setting recommended by the air table (bench/RESULTS.md).
SKIP = dict(air_hu=-900.0, body=True)


def chest_ct_256():
    """The fetched chest CT as a Volume resampled to 256^3 (HU and gray), or None if it is not fetched."""
    from scipy import ndimage

    from synxray.ct.examples import cache_dir
    from synxray.ct.volume import Volume

    folder = Path(cache_dir()) / "chest-ct-dicom"
    if not folder.is_dir():
        return None
    v = synxray.load_ct(folder, view="ap")
    hu = ndimage.zoom(v.hu, [256 / s for s in v.hu.shape], order=1).astype(np.float32)
    spacing = tuple(float(s * n / 256) for s, n in zip(v.spacing, v.hu.shape))
    return Volume(gray=synxray.ct.volume.hu_to_gray(hu), hu=hu, spacing=spacing)


@pytest.fixture(scope="module")
def volumes():
    out = {"phantom": synxray.head_phantom(256, hu=True)}
    chest = chest_ct_256()
    if chest is not None:
        out["chest"] = chest
    return out


def sweep_case(vol, model="lut", splat="area", backend="numba", device="cpu", cold=False, sweep=SWEEP, **kw):
    """A resident :class:`CarmProjector` on ``vol`` and a call that renders the views of ``sweep``.

    Kernels are compiled (two views) here.  ``cold``: the count cache is cleared before
    every call, so each view computes its counts ``D``; otherwise they are kept from a
    first sweep of the same geometries (a fluoroscopy loop over known poses).  Extra
    keywords go to :class:`CarmProjector`.  Returns ``(projector, call)``.
    """
    proj = CarmProjector(vol, model=model, splat=splat, backend=backend, device=device, **kw)
    proj.sweep(sweep[:2])  # compile and warm up
    setup = proj.clear_cache if cold else (lambda: None)
    if not cold:
        proj.sweep(sweep)

    def run():
        setup()
        proj.sweep(sweep)

    return proj, run


def _bench(benchmark, proj, run, label, cold):
    benchmark.group = f"carm sweep {VIEWS} x 256^2 from 256^3: {label}"
    benchmark.pedantic(run, rounds=3, iterations=1, warmup_rounds=0)
    benchmark.extra_info["fps"] = VIEWS / benchmark.stats.stats.median
    c = time.process_time()
    run()
    benchmark.extra_info["cpu_s_per_view"] = (time.process_time() - c) / VIEWS
    benchmark.extra_info["supersample"] = list(proj.supersample_for(SWEEP[0]))
    benchmark.extra_info["crop"] = list(proj.crop_shape)
    benchmark.extra_info["counts"] = "cold" if cold else "warm"


CASES = [  # (model, splat, skip air, counts cold)
    ("attenuation", "area", False, False),
    ("attenuation", "area", True, False),
    ("attenuation", "bilinear", True, False),
    ("attenuation", "nearest", True, False),
    ("lut", "area", False, True),
    ("lut", "area", False, False),
    ("lut", "area", True, False),
    ("lut", "nearest", True, False),
]


def _case_id(c):
    model, splat, skip, cold = c
    return f"{model}-{splat}-{'skip' if skip else 'default'}" + (
        f"-{'cold' if cold else 'warm'}" if model == "lut" else ""
    )


@pytest.mark.parametrize("volume", ["phantom", "chest"])
@pytest.mark.parametrize("case", CASES, ids=_case_id)
@pytest.mark.parametrize("backend", ["numba", "warp"])
def test_carm(benchmark, volumes, device, backend, volume, case):
    if volume not in volumes:
        pytest.skip("chest CT not fetched: run `synxray fetch-example chest-ct-dicom` first")
    if backend == "numba" and device != "cpu":
        pytest.skip("Numba runs on the CPU only")
    model, splat, skip, cold = case
    kw = dict(SKIP) if skip else {}
    proj, run = sweep_case(volumes[volume], model, splat, backend, device, cold, **kw)
    _bench(benchmark, proj, run, f"{volume}, {_case_id(case)}, {backend}", cold)


# -- air-threshold / body-mask error table ------------------------------------------------------------

TABLE_VIEWS = {"AP": (0.0, 0.0), "LAO30 CRA10": (30.0, 10.0), "lateral": (90.0, 0.0)}
TABLE_SETTINGS = [
    (None, False),
    (-990.0, False),
    (-950.0, False),
    (-900.0, False),
    (-800.0, False),
    (-700.0, False),
    (-500.0, False),
    (-990.0, True),
    (-950.0, True),
    (-900.0, True),
    (-800.0, True),
    (-500.0, True),
]


def air_table(vol, model="attenuation", settings=TABLE_SETTINGS, backend="numba"):
    """Rows: effect of ``air_hu``/``body`` on each view against keeping every voxel (same splat, same kernels)."""
    ref_proj = CarmProjector(vol, model=model, backend=backend)
    refs = {}
    for name, (p, s) in TABLE_VIEWS.items():
        out = ref_proj.render(BASE.with_pose(p, s))
        refs[name] = (out.integral if model == "attenuation" else out.image).numpy().astype(np.float64)
    rows = []
    for air, body in settings:
        proj = CarmProjector(vol, model=model, backend=backend, air_hu=air, body=body)
        kept = proj.voxels_kept / float(np.prod(proj.shape))
        errs, cpu = [], 0.0
        for name, (p, s) in TABLE_VIEWS.items():
            g = BASE.with_pose(p, s)
            proj.render(g)  # warm (counts, compile)
            c = time.process_time()
            out = proj.render(g)
            cpu += time.process_time() - c
            got = (out.integral if model == "attenuation" else out.image).numpy().astype(np.float64)
            ref = refs[name]
            body_px = ref > (0.05 if model == "attenuation" else 1.0)
            rel = np.abs(got - ref)[body_px] / ref[body_px]
            errs.append(
                (
                    100 * np.linalg.norm(got - ref) / np.linalg.norm(ref),
                    100 * float(rel.mean()),
                    100 * float(rel.max()),
                    100 * float((got - ref).sum() / ref.sum()),
                )
            )
        rows.append(
            dict(
                air_hu=air,
                body=body,
                kept=kept,
                crop=proj.crop_shape,
                cpu_s_per_view=cpu / len(TABLE_VIEWS),
                errors={n: e for n, e in zip(TABLE_VIEWS, errs)},
            )
        )
    return rows


def _print_table(rows, model):
    print(
        f"\n### {model}: effect against keeping every voxel (relative L2 % / mean |rel| % over the body / "
        f"max |rel| % / total %)\n"
    )
    print("| air_hu | body | voxels kept | crop | " + " | ".join(TABLE_VIEWS) + " | CPU s/view |")
    print("|---|---|---|---|" + "---|" * len(TABLE_VIEWS) + "---|")
    for r in rows:
        cells = [" / ".join(f"{x:.3f}" for x in r["errors"][n]) for n in TABLE_VIEWS]
        print(
            f"| {r['air_hu'] if r['air_hu'] is not None else 'none'} | {'yes' if r['body'] else 'no'} | "
            f"{100 * r['kept']:.1f} % | {'x'.join(map(str, r['crop']))} | "
            + " | ".join(cells)
            + f" | {r['cpu_s_per_view']:.3f} |"
        )


RATE_CASES = [  # label, backend, projector keywords, counts cold
    ("numba attenuation area", "numba", dict(model="attenuation", splat="area"), False),
    (
        "numba attenuation area, air -950 + body",
        "numba",
        dict(model="attenuation", splat="area", air_hu=-950.0, body=True),
        False,
    ),
    ("numba attenuation nearest", "numba", dict(model="attenuation", splat="nearest"), False),
    ("numba attenuation bilinear s=1", "numba", dict(model="attenuation", splat="bilinear", supersample=1), False),
    ("numba lut area (air auto), counts warm", "numba", dict(model="lut"), False),
    ("numba lut area (air auto), counts cold", "numba", dict(model="lut"), True),
    ("numba lut nearest (thesis), counts warm", "numba", dict(model="lut", splat="nearest"), False),
    ("warp-cpu attenuation area", "warp", dict(model="attenuation", splat="area"), False),
    ("warp-cpu attenuation ray (the attenuation default)", "warp", dict(model="attenuation"), False),
    ("warp-cpu lut area (air auto), counts warm", "warp", dict(model="lut"), False),
]


def rates(volumes, views=5, cases=RATE_CASES):
    """Wall fps and CPU s per view of a resident projector over ``views`` poses (one sweep after a warm sweep)."""
    sweep = [BASE.with_pose(float(a), 10.0) for a in np.linspace(-60.0, 60.0, views)]
    print("| volume | case | split | crop | fps (wall) | CPU s/view | load (1 min) |")
    print("|---|---|---|---|---|---|---|")
    for vname, vol in volumes.items():
        for label, backend, kw, cold in cases:
            proj = CarmProjector(vol, backend=backend, **kw)
            proj.sweep(sweep)  # compile, counts
            if cold:
                proj.clear_cache()
            w, c = time.perf_counter(), time.process_time()
            proj.sweep(sweep)
            w, c = time.perf_counter() - w, time.process_time() - c
            import os

            print(
                f"| {vname} | {label} | {'x'.join(map(str, proj.supersample_for(sweep[0])))} | "
                f"{'x'.join(map(str, proj.crop_shape))} | {views / w:.2f} | {c / views:.3f} | "
                f"{os.getloadavg()[0]:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    if "--rates" in sys.argv:
        vols = {"phantom": synxray.head_phantom(256, hu=True)}
        chest = chest_ct_256()
        if chest is not None:
            vols["chest"] = chest
        rates(vols)
        sys.exit(0)
    if "--air-table" not in sys.argv:
        sys.exit("usage: python bench/bench_carm.py --air-table | --rates   (the benchmarks run under pytest)")
    chest = chest_ct_256()
    if chest is None:
        sys.exit("the chest CT is not fetched: run `synxray fetch-example chest-ct-dicom` first")
    print(f"chest CT 256^3, spacing {chest.spacing} mm; geometry {BASE}")
    _print_table(air_table(chest, "attenuation"), "attenuation (line integral)")
    lut_settings = [(None, False), (-950.0, False), (-900.0, False), (-900.0, True), (-800.0, True)]
    _print_table(air_table(chest, "lut", lut_settings), "lut (I)")

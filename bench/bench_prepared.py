"""One-shot ``render_carm`` on a volume already prepared: time outside the kernels, by cProfile.

Run (about a minute on the 2-vCPU VM; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    nice -n 5 python bench/bench_prepared.py --json bench/prepared.json

For each model and method (``lut`` area splat, ``attenuation`` rays, ``attenuation`` area splat) on the
phantom and on the native chest CT, a ``PreparedVolume`` is made and rendered once (its fields, crops,
projectors and the lut counts of the pose are then built), then ``render_carm(prepared, g)`` of the same pose
runs ``--repeat`` times.  "kernel" is the wall time inside the kernel entry points (:mod:`synxray.kernels`
``accumulate_*``, ``finish_*``, ``integrate_poses``, timed by wrappers); "outside" is the rest of the call:
validation, the projector façade, tables and uploads, torch views.  One more call runs under cProfile for
the table of where the outside time goes (its own overhead inflates it).  Caches warm (the compiled kernels,
the prepared fields, the count cache).  The median per call is reported.

Also the cost the prepared volume saves: the same one-shot call on the raw array (every build paid).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import machine  # noqa: E402

KERNEL_FUNCS = (
    "accumulate_weights",
    "accumulate_attenuation",
    "accumulate_counts",
    "finish_lut",
    "finish_attenuation",
    "integrate_poses",
)
CASES = {
    "lut area": dict(model="lut"),
    "attenuation ray": dict(model="attenuation", method="ray"),
    "attenuation area": dict(model="attenuation", splat="area"),
}


class _KernelClock:
    """Wall seconds inside the kernel entry points (outermost calls), by wrapping them: no profiler overhead on
    the Python code around them (cProfile adds microseconds to each of the call's ~1500 function calls)."""

    def __init__(self):
        from synxray.kernels import cone_numba, cone_warp, ray_numba, ray_warp

        self.seconds, self._depth, self._saved = 0.0, 0, []
        for mod in (cone_warp, cone_numba, ray_warp, ray_numba):
            for name in KERNEL_FUNCS:
                if hasattr(mod, name):
                    self._saved.append((mod, name, getattr(mod, name)))
                    setattr(mod, name, self._wrap(getattr(mod, name)))

    def _wrap(self, fn):
        def timed(*a, **k):
            self._depth += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self._depth -= 1
                if self._depth == 0:
                    self.seconds += time.perf_counter() - t

        return timed

    def restore(self):
        for mod, name, fn in self._saved:
            setattr(mod, name, fn)


def profile_case(prepared, geometry, kw, repeat: int):
    """Median wall, kernel and outside milliseconds of ``repeat`` one-shot renders (warm); and one cProfile
    run's table of the Python functions outside the kernels, by their own time."""
    from synxray.carm import render_carm

    render_carm(prepared, geometry, **kw)  # builds the field, levels, projectors and counts once
    rows = []
    clock = _KernelClock()
    try:
        for _ in range(repeat):
            clock.seconds = 0.0
            t = time.perf_counter()
            render_carm(prepared, geometry, **kw)
            rows.append((time.perf_counter() - t, clock.seconds))
    finally:
        clock.restore()
    pr = cProfile.Profile()
    pr.enable()
    render_carm(prepared, geometry, **kw)
    pr.disable()
    top = sorted(
        ((v[2], f"{k[0].rsplit('/', 1)[-1]}:{k[2]}") for k, v in pstats.Stats(pr).stats.items()), reverse=True
    )[:6]
    return {
        "wall_ms": round(1e3 * statistics.median(r[0] for r in rows), 2),
        "kernel_ms": round(1e3 * statistics.median(r[1] for r in rows), 2),
        "outside_ms": round(1e3 * statistics.median(r[0] - r[1] for r in rows), 2),
        "outside_ms_max": round(1e3 * max(r[0] - r[1] for r in rows), 2),
        "profile_top_tottime_ms": [(name, round(1e3 * t, 3)) for t, name in top],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--size", type=int, default=256, help="detector pixels per side")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--backend", default="warp", choices=["warp", "numba"])
    ap.add_argument("--skip-ct", action="store_true", help="the phantom only")
    args = ap.parse_args(argv)

    import synxray
    from synxray.carm import Geometry, PreparedVolume, render_carm
    from synxray.serve.simulator import default_pitch

    out = {"argv": sys.argv, "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    out["machine_start"] = machine.snapshot()
    vols = {"phantom 256^3": synxray.load_ct("phantom:256")}
    if not args.skip_ct:
        vols["chest CT native"] = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    rows = []
    for vname, vol in vols.items():
        shape = tuple(vol.gray.shape)
        pitch = default_pitch(shape, vol.spacing, args.size, 750.0, 1200.0)
        g = Geometry(detector_shape=(args.size, args.size), pixel_pitch=(pitch, pitch), primary=21.0, secondary=11.0)
        for cname, kw in CASES.items():
            kw = dict(kw, backend=args.backend)
            pv = PreparedVolume(vol)
            row = {"volume": vname, "shape": shape, "case": cname, **profile_case(pv, g, kw, args.repeat)}
            t = time.perf_counter()
            render_carm(vol, g, **kw)  # raw input: the whole build, every call
            row["raw_one_shot_ms"] = round(1e3 * (time.perf_counter() - t), 1)
            rows.append(row)
            print(
                f"{vname:16s} {cname:18s} wall {row['wall_ms']:8.2f} ms  kernel {row['kernel_ms']:8.2f} ms  "
                f"outside {row['outside_ms']:6.2f} ms  (raw one-shot {row['raw_one_shot_ms']:.0f} ms)",
                flush=True,
            )
    out["rows"] = rows
    out["machine_end"] = machine.snapshot()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


def test_prepared_one_shot_outside_the_kernel(benchmark):
    """pytest-benchmark entry: the phantom at 128^3, lut, one-shot on a prepared volume (warm)."""
    import synxray
    from synxray.carm import Geometry, PreparedVolume, render_carm

    pv = PreparedVolume(synxray.load_ct("phantom:128"))
    g = Geometry(detector_shape=(128, 128), pixel_pitch=(2.0, 2.0), primary=21.0, secondary=11.0)
    render_carm(pv, g, model="lut", backend="numba")
    benchmark(lambda: render_carm(pv, g, model="lut", backend="numba"))


if __name__ == "__main__":
    main()

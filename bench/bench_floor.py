"""A new C-arm pose as a multiple of the memory floor: one streaming pass over the volume, measured in the same run.

Run (a few minutes on the 2-vCPU VM; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    nice -n 5 python bench/bench_floor.py --json bench/floor.json

The floor is the median of 7 parallel sums (Numba ``prange`` over slices, every core) of the CT's float32 mu
volume: the time to stream it from memory once.  Then, per model and method at its defaults
(``attenuation``: Joseph rays, trilinear rays, the area splat; ``lut``: the area splat with box counts),
backend and level, a resident ``CarmProjector`` renders ``--poses`` new poses (each unseen: the lut counts
are cold) at each detector size; the median is reported in ms and in floors.  Per-sample cost of the ray
methods: ns per (ray, slice of the dominant axis) per core, from the median and the rays' slab counts.
Also a one-shot ``render_carm`` of a raw volume at its defaults (the build included), and at the 256^2 poses
the gray-level error (images clipped to 0..255) of the lut default against its exact splat (``counts="exact"``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import machine  # noqa: E402

CASES = {
    "attenuation joseph (default)": dict(model="attenuation"),
    "attenuation ray (trilinear)": dict(model="attenuation", method="ray"),
    "attenuation area splat": dict(model="attenuation", splat="area"),
    "lut area splat, box counts (default)": dict(model="lut"),
}


def floor_seconds(mu: np.ndarray, repeat: int = 7) -> float:
    """Median seconds of one parallel pass summing ``mu`` (every core)."""
    import numba as nb

    @nb.njit(parallel=True, fastmath=True, cache=True)
    def _sum(a):
        n, m = a.shape
        part = np.zeros(n, np.float32)
        for i in nb.prange(n):
            acc = np.float32(0.0)
            for j in range(m):  # fastmath: a vectorised reduction, so the pass is bound by memory
                acc += a[i, j]
            part[i] = acc
        return part.sum()

    flat = mu.reshape(mu.shape[0], -1)
    _sum(flat)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        _sum(flat)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def poses(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(float(rng.uniform(-60, 60)), float(rng.uniform(-25, 25))) for _ in range(n)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--poses", type=int, default=5, help="new poses per row (median)")
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--backends", nargs="+", default=["numba", "warp"])
    ap.add_argument("--volume", default="chest", help="'chest' (the example CT at native resolution) or phantom:N")
    args = ap.parse_args(argv)

    import synxray
    from synxray.carm import CarmProjector, Geometry, PreparedVolume, render_carm
    from synxray.carm.volume import mu_of_hu
    from synxray.serve.simulator import default_pitch

    out = {"argv": sys.argv, "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    out["machine_start"] = machine.snapshot()
    if args.volume == "chest":
        vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    else:
        vol = synxray.load_ct(args.volume)
    shape, sp = tuple(vol.gray.shape), tuple(vol.spacing)
    mu = mu_of_hu(np.ascontiguousarray(vol.hu, dtype=np.float32), 0.02)
    fl = floor_seconds(mu)
    out.update(volume=args.volume, shape=shape, spacing=sp, mu_mb=mu.nbytes / 1e6, floor_s=fl)
    print(f"{args.volume} {shape}: floor {fl * 1e3:.1f} ms ({mu.nbytes / fl / 1e9:.1f} GB/s)", flush=True)
    del mu
    pv = PreparedVolume(vol)
    rows = []
    for size in args.sizes:
        pitch = default_pitch(shape, sp, size, 750.0, 1200.0)

        def geom(p, s, size=size, pitch=pitch):
            return Geometry(detector_shape=(size, size), pixel_pitch=(pitch, pitch), primary=p, secondary=s)

        for cname, kw in CASES.items():
            for backend in args.backends:
                proj = CarmProjector(pv, backend=backend, **({"device": "cpu"} if backend == "warp" else {}), **kw)
                for L in args.levels:
                    proj.render(geom(-7.0, 3.0), lod=L)  # compiles, builds the level, outside the timing
                    ts = []
                    for p, s in poses(args.poses, seed=size + L):
                        t = time.perf_counter()
                        proj.render(geom(p, s), lod=L)
                        ts.append(time.perf_counter() - t)
                    med = statistics.median(ts)
                    row = dict(size=size, case=cname, backend=backend, level=L, median_ms=round(1e3 * med, 1))
                    row["floors"] = round(med / fl, 2)
                    if proj.method != "splat":  # samples: one per slab of the dominant axis (about n per ray)
                        n = max(s_ // 2**L for s_ in shape)
                        row["ns_per_sample_core"] = round(1e9 * med * 2 / (size * size * n), 2)
                    rows.append(row)
                    print(
                        f"{size}^2 {cname:38s} {backend:5s} L{L}: {row['median_ms']:8.1f} ms = "
                        f"{row['floors']:6.2f} floors {row.get('ns_per_sample_core', '')}",
                        flush=True,
                    )
    if 256 in args.sizes:  # the lut default against the exact splat (counts="exact"), at the 256^2 poses timed
        pitch = default_pitch(shape, sp, 256, 750.0, 1200.0)
        fast = CarmProjector(pv, model="lut", backend="numba")
        exact = CarmProjector(pv, model="lut", backend="numba", counts="exact")
        acc = []
        for p, s in poses(args.poses, seed=256):
            g = Geometry(detector_shape=(256, 256), pixel_pitch=(pitch, pitch), primary=p, secondary=s)
            a = np.clip(fast.render(g).image.cpu().numpy().astype(np.float64), 0, 255)
            b = np.clip(exact.render(g).image.cpu().numpy().astype(np.float64), 0, 255)
            acc.append(dict(pose=(round(p, 2), round(s, 2)), gray_rmse=float(np.sqrt(((a - b) ** 2).mean())),
                            gray_max=float(np.abs(a - b).max())))  # fmt: skip
            print(f"lut default vs exact splat at {acc[-1]['pose']}: RMSE {acc[-1]['gray_rmse']:.4f}, "
                  f"max {acc[-1]['gray_max']:.3f} gray levels", flush=True)  # fmt: skip
        out["lut_default_vs_exact"] = acc
    for cname in ("attenuation joseph (default)", "lut area splat, box counts (default)"):
        g = Geometry(
            detector_shape=(256, 256), pixel_pitch=(default_pitch(shape, sp, 256, 750.0, 1200.0),) * 2, primary=21.0
        )
        t = time.perf_counter()
        render_carm(vol, g, backend="warp", device="cpu", **CASES[cname])
        dt = time.perf_counter() - t
        rows.append(dict(size=256, case=cname + ", one-shot render_carm (build included)", backend="warp", level=0,
                         median_ms=round(1e3 * dt, 1), floors=round(dt / fl, 2)))  # fmt: skip
        print(f"one-shot {cname}: {dt * 1e3:.0f} ms = {dt / fl:.1f} floors", flush=True)
    out["rows"] = rows
    out["machine_end"] = machine.snapshot()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()

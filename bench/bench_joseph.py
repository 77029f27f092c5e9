"""Joseph ray kernel against the trilinear ray kernel and the memory floor (script).

For each volume (a smooth random 256^3 field; the example chest CT at native
resolution when it is in the cache, ``~/.cache/synxray/chest-ct-dicom``, read
with ``view="ap"``, ``mu = 0.02 (1 + HU / 1000)`` clipped at 0, float32), times
the median of ``--poses`` new 256^2 cone-beam poses (pitch 1.6 mm, SID 750,
SDD 1200), one pose per call, of:

- ``joseph_numba``: :func:`synxray.kernels.joseph_numba.integrate_poses`;
- ``joseph_warp``: :func:`synxray.kernels.joseph_warp.integrate_poses` on the Warp CPU device;
- ``trilinear``: ``RayProjector(mu=..., backend="numba").sweep([g])`` (fast float32
  trilinear, step half the smallest spacing, the skip grid built before timing);
- ``floor``: one parallel pass summing the float32 volume (Numba, ``prange`` over slices);

and prints each in seconds and as a multiple of the floor measured in the same
run, with the load average and the hypervisor steal share, and the Joseph
images' relative L2 difference from the trilinear kernel's.  ``--accuracy``
adds, per pose, the Joseph image's relative L2 error against the float64
integrator (:func:`synxray.kernels.ray_numba.integrate_poses`, trilinear in
float64 at a step of 0.1 of the smallest spacing: the documented pixel), and
the trilinear kernel's for comparison.  Usage::

    python bench/bench_joseph.py [--threads 2] [--poses 5] [--no-ct] [--accuracy] [--out joseph.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numba as nb
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import machine  # noqa: E402

#: Pose angles (primary, secondary) in degrees: AP first, then obliques.
POSES = ((0.0, 0.0), (20.0, 10.0), (-35.0, 5.0), (50.0, -15.0), (90.0, 0.0), (-15.0, 25.0), (30.0, 30.0))


@nb.njit(parallel=True, nogil=True, cache=True)
def _sum_slices(mu):
    n = mu.shape[0]
    part = np.zeros(n)
    for i in nb.prange(n):
        s = np.float32(0.0)
        for j in range(mu.shape[1]):
            for k in range(mu.shape[2]):
                s += mu[i, j, k]
        part[i] = s
    return part.sum()


def smooth_volume(n=256, seed=0):
    """A smooth random mu volume (1/mm), float32 (n, n, n): gaussian-filtered noise in a ball, air outside."""
    from scipy.ndimage import gaussian_filter, zoom

    rng = np.random.default_rng(seed)
    coarse = gaussian_filter(rng.random((n // 4,) * 3), 1.5)
    field = zoom(coarse, n / (n // 4), order=1)[:n, :n, :n]
    x = (np.arange(n) - (n - 1) / 2) / (n / 2)
    r2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
    mu = np.where(r2 < 0.85, 0.02 * (0.5 + field), 0.0)
    return np.ascontiguousarray(mu, dtype=np.float32)


def chest_volume():
    """The example chest CT as float32 mu (native resolution) and its spacing, or None if not cached."""
    path = Path.home() / ".cache" / "synxray" / "chest-ct-dicom"
    if not path.is_dir():
        return None
    import synxray

    vol = synxray.load_ct(str(path), view="ap")
    hu = np.asarray(vol.hu, dtype=np.float32)
    mu = np.clip(0.02 * (1.0 + hu / 1000.0), 0.0, None).astype(np.float32)
    return np.ascontiguousarray(mu), tuple(float(s) for s in vol.spacing)


def float64_image(mu, spacing, table, box, threads):
    """The documented attenuation pixel: float64 trilinear midpoint rule at 0.1 of the smallest spacing."""
    from synxray.kernels import ray_numba

    out = np.empty(256 * 256, np.float32)
    step = 0.1 * min(spacing)
    ray_numba.integrate_poses(mu, spacing, table, (256, 256), 1, "trilinear", step, box, out, threads=threads)
    return out


def run_volume(name, mu, spacing, threads, poses, accuracy=False):
    """Times of the four rows on one volume, as a dict."""
    import warp as wp

    from synxray.carm.geometry import Geometry
    from synxray.carm.rays import RayProjector, pose_table
    from synxray.kernels import joseph_numba, joseph_warp, ray_warp

    geoms = [
        Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, primary=p, secondary=s)
        for p, s in POSES[:poses]
    ]
    box = ray_warp.support_box(mu, "trilinear")
    tables = {id(g): pose_table(g, mu.shape, spacing)[None] for g in geoms}
    out = np.empty(256 * 256, np.float32)
    mu_wp = wp.array(mu, device="cpu", copy=False)
    out_wp = wp.empty(256 * 256, dtype=wp.float32, device="cpu")
    poses_wp = {id(g): wp.array(tables[id(g)], dtype=wp.vec3d, device="cpu") for g in geoms}
    proj = RayProjector(mu=mu, spacing=spacing, backend="numba", threads=threads)
    images = {}

    def jn(g):
        joseph_numba.integrate_poses(mu, spacing, tables[id(g)], (256, 256), box, out, threads=threads)
        images.setdefault(("joseph", id(g)), out.copy())

    def jw(g):
        joseph_warp.integrate_poses(mu_wp, spacing, poses_wp[id(g)], (256, 256), box, out_wp, threads=threads)

    def tri(g):
        images.setdefault(("trilinear", id(g)), proj.sweep([g]).numpy()[0].ravel())

    before = nb.get_num_threads()
    nb.set_num_threads(threads)
    try:
        _sum_slices(mu)  # compile
        for fn in (jn, jw, tri):
            fn(geoms[0])  # compile, load, the skip grid
        snap = machine.snapshot()
        # rounds interleave the rows (one new pose per round), so a change in the machine's load
        # reaches every row alike
        rows = {k: [] for k in ("floor", "joseph_numba", "joseph_warp", "trilinear")}
        fns = {"floor": lambda _: _sum_slices(mu), "joseph_numba": jn, "joseph_warp": jw, "trilinear": tri}
        for g in geoms:
            for key, fn in fns.items():
                t = time.perf_counter()
                fn(g)
                rows[key].append(time.perf_counter() - t)
        rows = {k: (statistics.median(v), min(v)) for k, v in rows.items()}
        info = machine.since(snap)
    finally:
        nb.set_num_threads(before)
    floor = rows["floor"][0]
    diffs = [
        float(np.linalg.norm(images[("joseph", id(g))] - images[("trilinear", id(g))]))
        / max(float(np.linalg.norm(images[("trilinear", id(g))])), 1e-30)
        for g in geoms
    ]
    print(f"\n{name}: shape {mu.shape}, spacing {tuple(round(s, 3) for s in spacing)} mm, {mu.nbytes / 1e6:.0f} MB")
    print(f"  threads {threads}, {poses} poses, loadavg {os.getloadavg()}, steal {info.get('steal_pct')}%")
    for key, (med, low) in rows.items():
        print(f"  {key:13s} median {med * 1e3:8.1f} ms  min {low * 1e3:8.1f} ms  = {med / floor:6.2f} floors")
    print(f"  joseph vs trilinear relative L2 per pose: {', '.join(f'{d:.2e}' for d in diffs)}")
    errors = {}
    if accuracy:
        for key in ("joseph", "trilinear"):
            errors[key] = []
        for g in geoms:
            ref = float64_image(mu, spacing, tables[id(g)], box, threads).astype(np.float64)
            for key in ("joseph", "trilinear"):
                err = np.linalg.norm(images[(key, id(g))] - ref) / max(np.linalg.norm(ref), 1e-30)
                errors[key].append(float(err))
        for key, errs in errors.items():
            print(f"  {key} vs float64 integrator relative L2 per pose: {', '.join(f'{e:.2e}' for e in errs)}")
    return {
        "shape": list(mu.shape),
        "spacing": list(spacing),
        "threads": threads,
        "poses": [list(p) for p in POSES[:poses]],
        "median_s": {k: v[0] for k, v in rows.items()},
        "min_s": {k: v[1] for k, v in rows.items()},
        "floors": {k: v[0] / floor for k, v in rows.items()},
        "joseph_vs_trilinear_rel_l2": diffs,
        "rel_l2_vs_float64": errors,
        "machine": info,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default all cores)")
    ap.add_argument("--poses", type=int, default=5, help=f"new poses per row, 1..{len(POSES)}")
    ap.add_argument("--no-ct", action="store_true", help="skip the chest CT")
    ap.add_argument("--accuracy", action="store_true", help="also the error against the float64 integrator")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if not 1 <= args.poses <= len(POSES):
        ap.error(f"--poses must be in 1..{len(POSES)}")
    from synxray.kernels.threads import resolve_threads

    threads = min(resolve_threads(args.threads), nb.config.NUMBA_NUM_THREADS)
    results = {
        "smooth-256": run_volume("smooth 256^3", smooth_volume(), (1.0, 1.0, 1.0), threads, args.poses, args.accuracy)
    }
    ct = None if args.no_ct else chest_volume()
    if ct is not None:
        results["chest-native"] = run_volume("chest CT native", ct[0], ct[1], threads, args.poses, args.accuracy)
    elif not args.no_ct:
        print("\nchest CT not in ~/.cache/synxray/chest-ct-dicom: skipped (synxray fetch-example chest-ct-dicom)")
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()

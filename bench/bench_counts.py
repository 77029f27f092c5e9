"""lut counts ``D`` per new pose: the box closed form (``counts="box"``) against the exact splat, on the real
chest CT at native resolution.

Run (about 2 minutes on the 2-vCPU VM; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    nice -n 5 python bench/bench_counts.py --json bench/counts.json

What it measures (bench/RESULTS.md, "Live C-arm on the real chest CT")
--------------------------------------------------------------------
In a live view every frame is a new pose, so the ``lut`` model's counts ``D`` (voxels per pixel, geometry
only) are cold on every frame.  ``counts="exact"`` splats every voxel of the box a second time;
``counts="box"`` (the default ``"auto"`` for the area splat where a voxel's footprint at the isocentre is at
most ``BOX_MAX_FOOTPRINT`` pixels) takes each pixel's chord through the box in closed form and splats exactly
only the silhouette band.  Per pose (AP, LAO 30 / CRA 15, lateral) and zoom (``--pitches`` mm; 2.953 is the
``synxray serve`` default at 256^2), level 0, both projectors built once on the same volume:

* the gray RMSE and max abs difference of ``clip(I, 0, 255)`` (``lut`` image) box against exact;
* the relative difference of ``D`` on the pixels the exact image lights (where ``D`` reaches the image):
  median and max of ``|D_box - D_exact| / D_exact``;
* ms: one render of a pose the projector has not seen (counts included) and of the same pose again (counts
  cached); their difference is the count pass.  Median of ``--repeat`` new poses near the named one.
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
from bench.bench_lod import POSES, _counts  # noqa: E402


def _gray(a):
    return np.clip(np.asarray(a, dtype=np.float64), 0, 255)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--size", type=int, default=256, help="detector pixels per side (default 256)")
    ap.add_argument("--pitches", type=float, nargs="+", default=[1.0, 2.953, 11.81], help="pixel pitch, mm")
    ap.add_argument("--backend", default="numba", choices=["numba", "warp"])
    ap.add_argument("--repeat", type=int, default=3, help="new poses timed per row (default 3)")
    ap.add_argument("--path", default=os.path.expanduser("~/.cache/synxray/chest-ct-dicom"))
    args = ap.parse_args(argv)

    import synxray
    from synxray.carm.geometry import Geometry
    from synxray.carm.projector import CarmProjector

    before = machine.snapshot()
    vol = synxray.load_ct(args.path, view="ap")
    proj = {c: CarmProjector(vol, model="lut", counts=c, backend=args.backend) for c in ("exact", "box")}
    rows = []
    for pitch in args.pitches:
        g0 = Geometry(detector_shape=(args.size, args.size), pixel_pitch=(pitch, pitch), sid=750.0, sdd=1200.0)
        for name, (a, b) in POSES.items():
            row = {"pitch": pitch, "pose": name}
            g = g0.with_pose(a, b)
            img = {}
            for c, p in proj.items():
                p.render(g0.with_pose(a - 3.0, b))  # compiled, scratch sized
                img[c] = _gray(p.render(g).image)
                new, again = [], []
                for k in range(args.repeat):
                    gk = g0.with_pose(a + 0.37 * (k + 1), b + 0.11 * (k + 1))
                    t = time.perf_counter()
                    p.render(gk)
                    new.append(time.perf_counter() - t)
                    t = time.perf_counter()
                    p.render(gk)
                    again.append(time.perf_counter() - t)
                row[f"{c}_new_ms"] = round(1e3 * statistics.median(new), 1)
                row[f"{c}_cached_ms"] = round(1e3 * statistics.median(again), 1)
                row[f"{c}_count_ms"] = round(row[f"{c}_new_ms"] - row[f"{c}_cached_ms"], 1)
            row["box_tiles"] = proj["box"].last_count_tiles
            diff = img["box"] - img["exact"]
            row["gray_rmse"] = round(float(np.sqrt(np.mean(diff**2))), 4)
            row["gray_max"] = round(float(np.abs(diff).max()), 3)
            de, db = _counts(proj["exact"], g, 0), _counts(proj["box"], g, 0)  # the same scale: it cancels
            m = (img["exact"].reshape(-1) > 0) & (de > 0)
            rel = np.abs(db[m] - de[m]) / de[m]
            row["D_rel_median"] = float(f"{np.median(rel):.3g}")
            row["D_rel_max"] = float(f"{rel.max():.3g}")
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = {
        "shape": list(vol.hu.shape),
        "spacing": list(vol.spacing),
        "backend": args.backend,
        "rows": rows,
        "machine": {"before": before, "after": machine.snapshot()},
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()

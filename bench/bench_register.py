"""2D/3D registration benchmark (issue 11): 20 random target poses from the chest CT.

Targets: 128 x 128 cone-beam line integrals (SID 750, SDD 1200 mm, 3.2 mm pixels) rendered from
the chest CT at 256^3 with 2 x 2 rays per pixel; the registration sees the CT at 128^3 (another
resolution and pixel model, so not the renderer inverting itself).  True poses: primary
U(-45, 45), secondary U(-20, 20), inplane U(-10, 10) degrees, isocentre the volume centre +
U(-10, 10) mm per axis; starts offset by U(-10, 10) degrees per angle and U(-20, 20) mm per
isocentre coordinate.  Success: rotation error < 1 degree and isocentre error < 2 mm.  One
registration is run first and not counted (it pays torch's one-time optimiser imports).

Script (the study: success rate, median time per registration and per iteration)::

    python bench/bench_register.py [--n 20] [--seed 0] [--out bench/register.json]
    python bench/bench_register.py --native --n 10 --out bench/register_native.json  # the native CT, lod auto

pytest-benchmark (one registration, the first target)::

    python -m pytest bench/bench_register.py --benchmark-columns=median,min,max,rounds
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synxray.carm.geometry import Geometry

BASE = Geometry(detector_shape=(128, 128), pixel_pitch=(3.2, 3.2), sid=750.0, sdd=1200.0)


def volumes():
    """(hu 256^3, spacing), (hu 128^3, spacing) of the fetched chest CT (linear resampling)."""
    from scipy.ndimage import zoom

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere
    from bench.bench_raycast import chest256

    hu, sp = chest256()
    small = zoom(hu, 0.5, order=1).astype(np.float32)
    return (hu, sp), (small, tuple(s * 255 / 127 for s in sp))  # zoom keeps the corner voxels: same CT frame


def cases(n, seed, shape, spacing):
    """``n`` (true, start) geometry pairs; isocentres explicit (mm in the CT frame)."""
    rng = np.random.default_rng(seed)
    centre = (np.asarray(shape) - 1) / 2 * np.asarray(spacing)
    out = []
    for _ in range(n):
        true = dataclasses.replace(
            BASE,
            primary=rng.uniform(-45, 45),
            secondary=rng.uniform(-20, 20),
            inplane=rng.uniform(-10, 10),
            isocenter=tuple(centre + rng.uniform(-10, 10, 3)),
        )
        d = rng.uniform(-10, 10, 3)
        start = dataclasses.replace(
            true,
            primary=true.primary + d[0],
            secondary=true.secondary + d[1],
            inplane=true.inplane + d[2],
            isocenter=tuple(np.asarray(true.isocenter) + rng.uniform(-20, 20, 3)),
        )
        out.append((true, start))
    return out


def native_volume():
    """The example chest CT at its native resolution (512 x 470 x 512, 0.70 mm), HU, and its spacing."""
    import synxray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    return np.ascontiguousarray(vol.hu, dtype=np.float32), tuple(vol.spacing)


def study(n=20, seed=0, out=None, similarity="ncc", optimizer="lbfgs", native=False, lod="auto"):
    from synxray.carm.rays import RayProjector
    from synxray.carm.registration import pose_error, register

    if native:  # targets with 2 x 2 rays per pixel from the native CT; the fit on the same CT by its levels
        hu, sp = native_volume()
        render = RayProjector(hu, spacing=sp, pixel_samples=2)
        reg = RayProjector(hu, spacing=sp)
    else:
        (hu, sp), (small, sp_small) = volumes()
        render = RayProjector(hu, spacing=sp, pixel_samples=2)
        reg = RayProjector(small, spacing=sp_small)
    pairs = cases(n, seed, hu.shape, sp)
    # both volumes share the CT frame (voxel [0, 0, 0] and the far corner voxel coincide); isocentres
    # are compared in it
    targets = [render.integral(t) for t, _ in pairs]
    register(
        None, targets[0], pairs[0][1], projector=reg, similarity=similarity, optimizer=optimizer, max_iters=3, lod=lod
    )  # warm-up, not counted (it also makes the volume levels, once per projector)
    load = os.getloadavg()
    rows = []
    for (true, start), tgt in zip(pairs, targets):
        res = register(None, tgt, start, projector=reg, similarity=similarity, optimizer=optimizer, lod=lod)
        rot0, d0 = pose_error(true, start)
        rot, dist = pose_error(true, res.geometry)
        rows.append(
            dict(
                start_rot_deg=rot0,
                start_mm=d0,
                rot_deg=rot,
                mm=dist,
                seconds=res.seconds,
                iterations=res.iterations,
                levels=res.levels,
                final_loss=res.losses[-1],
                success=bool(rot < 1.0 and dist < 2.0),
            )
        )
        print(
            f"start {rot0:5.2f} deg {d0:5.1f} mm -> {rot:6.3f} deg {dist:6.2f} mm  {res.seconds:5.1f} s "
            f"{res.iterations:3d} it {res.levels}",
            flush=True,
        )
    secs = np.array([r["seconds"] for r in rows])
    its = np.array([r["iterations"] for r in rows])
    summary = dict(
        n=n,
        seed=seed,
        volume="native chest CT" if native else "chest CT at 128^3",
        lod=lod,
        similarity=similarity,
        optimizer=optimizer,
        success_rate=float(np.mean([r["success"] for r in rows])),
        median_seconds=float(np.median(secs)),
        median_seconds_per_iteration=float(np.median(secs / its)),
        median_rot_deg=float(np.median([r["rot_deg"] for r in rows])),
        median_mm=float(np.median([r["mm"] for r in rows])),
        load_before=load,
        load_after=os.getloadavg(),
        machine=subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
    )
    print(json.dumps(summary, indent=1))
    if out:
        with open(out, "w") as fh:
            json.dump(dict(summary=summary, rows=rows), fh, indent=1)
    return summary


@pytest.fixture(scope="module")
def setup():
    from synxray.carm.rays import RayProjector

    (hu, sp), (small, sp_small) = volumes()
    true, start = cases(1, 0, hu.shape, sp)[0]
    return RayProjector(small, spacing=sp_small), RayProjector(hu, spacing=sp, pixel_samples=2).integral(true), start


def test_register_one(benchmark, setup):
    from synxray.carm.registration import register

    reg, target, start = setup
    register(None, target, start, projector=reg, max_iters=3)
    benchmark.group = "registration: 128^2 target, chest CT at 128^3, Warp CPU"
    benchmark.pedantic(register, args=(None, target, start), kwargs=dict(projector=reg), rounds=3)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--similarity", default="ncc")
    ap.add_argument("--optimizer", default="lbfgs")
    ap.add_argument("--out", default="bench/register.json")
    ap.add_argument("--native", action="store_true", help="register on the native chest CT (by its volume levels)")
    ap.add_argument("--lod", default="auto", help="register's lod: 'auto' or an int level")
    a = ap.parse_args()
    study(a.n, a.seed, a.out, a.similarity, a.optimizer, a.native, a.lod if a.lod == "auto" else int(a.lod))

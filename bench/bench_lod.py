"""Level of detail on the real chest CT at native resolution: every level against native, and the defaults
against an independent float64 ray integral.

Run (about 4 minutes on the 2-vCPU VM; the chest CT from ``synxray fetch-example chest-ct-dicom``)::

    nice -n 5 python bench/bench_lod.py --json bench/lod.json

What it measures (bench/RESULTS.md, "Live C-arm on the real chest CT")
--------------------------------------------------------------------
The chest CT loaded with ``synxray.load_ct(path, view="ap")`` at its native 512 x h x 512 voxels of
0.63 mm, 256 x 256 cone-beam detector (SID 750 / SDD 1200 mm), three poses (AP, LAO 30 / CRA 15,
lateral) and the zooms of ``--pitches`` (mm; default: 1.0 = ``Geometry``'s default, the ``synxray
serve`` default at 256^2 where the widest axis fills the detector, and 4x that = zoomed out).

* **Levels** (``CarmProjector(..., backend="auto")``, the backend ``synxray serve`` uses: Numba on this
  CPU).  For each level ``L`` of the pyramid, at every pose and zoom: ``attenuation`` relative L2 of the
  line integral ``|p_L - p_0| / |p_0|`` against level 0 at the same pose, and ``lut`` gray RMSE of
  ``clip(I, 0, 255)`` against level 0 (gray levels of 255); the time of one render of a pose the
  projector has not seen (the level already built: its one-off build time is listed apart), so the
  ``lut`` time includes that pose's count pass, as every frame of a live view does; and for ``lut``
  the relative L2 of the level's counts ``D`` against the exact native counts, both normalised to
  fine voxels per pixel (module ``synxray.carm.levels``: the native counts carry ``sid**2`` and one
  term per sub-voxel, a level's carry the cell's voxel count per sub-voxel).
* **Defaults against float64.** ``render_carm(volume, g, model="attenuation")`` at its defaults (Warp,
  ``lod=0``: the native volume, as before levels existed) and with ``lod="auto"`` against the float64 NumPy
  integrator of ``kernels/ray_numpy.py`` (trilinear ``mu``, midpoint rule at ``--ref-step`` of the
  smallest spacing, rays from ``synxray.carm.geometry.pixel_rays``, ``mu`` computed here from HU in
  float64), on every ``--stride``-th pixel per axis (a 64 x 64 subset of the 256 x 256 image at the
  default 4: the float64 integral of the full image takes minutes per view).
* ``lod="auto"``'s level at each zoom.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench import machine  # noqa: E402

POSES = {"AP": (0.0, 0.0), "LAO30/CRA15": (30.0, 15.0), "lateral": (90.0, 0.0)}


def _rel(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _gray_rmse(a, b):
    a = np.clip(np.asarray(a, dtype=np.float64), 0, 255)
    b = np.clip(np.asarray(b, dtype=np.float64), 0, 255)
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _counts(proj, g, L):
    """The counts ``D`` of ``g`` at level ``L`` (:meth:`CarmProjector.lut_counts`), (H * W,) float64 in fine
    voxels per pixel / d**2: level 0 carries the footprint weight ``sid**2`` and both carry the split."""
    wscale = g.sid**2 if (L == 0 and g.projection == "cone") else 1.0
    scale = wscale * np.prod(proj.supersample_for(g, lod=L))
    return np.asarray(proj.lut_counts(g, lod=L), dtype=np.float64).reshape(-1) / scale


def reference_integral(mu64, spacing, g, stride, step_frac):
    """Float64 line integrals of ``mu64`` through every ``stride``-th pixel of ``g`` (from ``stride // 2``)."""
    from synxray.carm.geometry import pixel_rays
    from synxray.kernels import ray_numpy

    o, d = pixel_rays(g, mu64.shape, spacing)
    s = stride // 2
    o, d = o[s::stride, s::stride], d[s::stride, s::stride]
    step = step_frac * min(spacing)
    out = ray_numpy.integrate(mu64, spacing, o.reshape(-1, 3), d.reshape(-1, 3), "trilinear", step)
    return out.reshape(o.shape[:2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--size", type=int, default=256, help="detector pixels per side (default 256)")
    ap.add_argument(
        "--pitches",
        type=float,
        nargs="+",
        default=None,
        help="pixel pitches (mm); default 1.0, the serve default, 4x the serve default",
    )
    ap.add_argument("--levels", type=int, default=None, help="coarsest level measured (default: every level)")
    ap.add_argument("--stride", type=int, default=4, help="float64 reference on every N-th pixel (default 4)")
    ap.add_argument("--ref-step", type=float, default=0.1, help="reference step, fraction of the spacing")
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--poses", nargs="+", default=None, choices=list(POSES), help="poses measured (default: all three)")
    args = ap.parse_args(argv)

    import synxray
    from synxray.carm import levels as lv
    from synxray.carm.geometry import Geometry
    from synxray.carm.projector import MU_WATER, CarmProjector, render_carm
    from synxray.serve.simulator import default_pitch

    out = {
        "argv": sys.argv,
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "loadavg_start": os.getloadavg(),
    }
    t = time.perf_counter()
    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    out["load_s"] = round(time.perf_counter() - t, 2)
    shape, spacing = tuple(vol.hu.shape), tuple(float(s) for s in vol.spacing)
    out["shape"], out["spacing"] = shape, spacing
    print(f"chest CT {shape} spacing {spacing} loaded in {out['load_s']} s", flush=True)
    base = Geometry(detector_shape=(args.size, args.size), sid=750.0, sdd=1200.0)
    serve_pitch = round(default_pitch(shape, spacing, args.size, base.sid, base.sdd), 3)
    pitches = args.pitches or [1.0, serve_pitch, round(4 * serve_pitch, 3)]
    out["pitches"], out["serve_pitch"] = pitches, serve_pitch
    top = lv.max_level(shape) if args.levels is None else min(args.levels, lv.max_level(shape))
    out["auto_level"] = {
        str(p): lv.auto_level(Geometry(detector_shape=(args.size, args.size), pixel_pitch=(p, p)), shape, spacing)
        for p in pitches
    }
    print("lod='auto' per pitch:", out["auto_level"], flush=True)

    poses = {k: POSES[k] for k in (args.poses or POSES)}
    rows = []
    for model in ("attenuation", "lut"):
        snap = machine.snapshot()
        t = time.perf_counter()
        proj = CarmProjector(vol, model=model, backend="auto")
        build = {"projector_s": round(time.perf_counter() - t, 2), "backend": proj.backend}
        warm = base.with_pose(-7.0, 3.0)  # compiles the kernels and builds each level outside the timing
        for L in range(0, top + 1):
            t = time.perf_counter()
            proj.render(warm, lod=L)
            build[f"first_render_L{L}_s"] = round(time.perf_counter() - t, 3)
        out[f"build_{model}"] = build
        print(model, build, flush=True)
        for pname, (a, b) in poses.items():
            for p in pitches:
                g = Geometry(
                    detector_shape=(args.size, args.size),
                    pixel_pitch=(p, p),
                    sid=750.0,
                    sdd=1200.0,
                    primary=a,
                    secondary=b,
                )
                native = None
                for L in range(0, top + 1):
                    t = time.perf_counter()
                    res = proj.render(g, lod=L)
                    dt = time.perf_counter() - t
                    val = (res.integral if model == "attenuation" else res.image).numpy().copy()
                    row = {
                        "model": model,
                        "pose": pname,
                        "pitch": p,
                        "level": L,
                        "ms": round(1e3 * dt, 1),
                        "auto": L == proj.level_for(g, "auto"),
                    }
                    if L == 0:
                        native = val
                        if model == "lut":
                            d0 = _counts(proj, g, 0)
                    elif model == "attenuation":
                        row["rel_l2_vs_native"] = _rel(val, native)
                    else:
                        row["gray_rmse_vs_native"] = _gray_rmse(val, native)
                        dl = _counts(proj, g, L)
                        m = d0 > 0.01 * d0.max()  # pixels the box covers
                        row["counts_rel_l2"] = _rel(dl[m], d0[m])
                        row["counts_ratio_median"] = float(np.median(dl[m] / d0[m]))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
        out[f"machine_{model}"] = machine.since(snap)
        del proj
    out["levels"] = rows

    if not args.skip_reference:
        snap = machine.snapshot()
        mu64 = np.maximum(MU_WATER * (1.0 + vol.hu.astype(np.float64) / 1000.0), 0.0)
        ref_rows = []
        for pname, (a, b) in poses.items():
            for p in pitches:
                g = Geometry(
                    detector_shape=(args.size, args.size),
                    pixel_pitch=(p, p),
                    sid=750.0,
                    sdd=1200.0,
                    primary=a,
                    secondary=b,
                )
                t = time.perf_counter()
                ref = reference_integral(mu64, spacing, g, args.stride, args.ref_step)
                ref_s = time.perf_counter() - t
                s = args.stride // 2
                row = {
                    "pose": pname,
                    "pitch": p,
                    "auto_level": lv.auto_level(g, shape, spacing),
                    "ref_s": round(ref_s, 1),
                }
                for lod in ("auto", 0):
                    t = time.perf_counter()
                    res = render_carm(vol, g, model="attenuation", lod=lod)
                    row[f"lod_{lod}_s"] = round(time.perf_counter() - t, 2)  # includes building the projector
                    row[f"lod_{lod}_rel_l2"] = _rel(res.integral.numpy()[s :: args.stride, s :: args.stride], ref)
                ref_rows.append(row)
                print(json.dumps(row), flush=True)
        out["reference"] = ref_rows
        out["reference_setup"] = {
            "stride": args.stride,
            "ref_step_frac": args.ref_step,
            "pixels": (args.size // args.stride) ** 2,
        }
        out["machine_reference"] = machine.since(snap)
    out["loadavg_end"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Ray-driven attenuation projector (issue 11): speed and accuracy on the real chest CT.

Speed (pytest-benchmark), 256 x 256 cone-beam view of the chest CT resampled to 256^3, Warp CPU all cores::

    python -m pytest bench/bench_raycast.py --benchmark-columns=median,min,max,rounds

forward (trilinear, Siddon, and the voxel-driven splat of ``render_carm`` for comparison) and
forward + backward (pose gradients; pose + volume gradients) per view.

Warp CPU against Numba (script; forward, the 256^2 view above, rounds alternating the two backends)::

    python bench/bench_raycast.py --backends [--rounds 5] [--out bench/raycast_backends.json]
    python bench/bench_raycast.py --backends --raw   # the kernel launches alone, rays made once

Accuracy study (script): five poses (cone AP, LAO30/CRA15, lateral; parallel AP and oblique)
on a 128 x 128 detector, each renderer's relative L2 error against the float64 NumPy ray
integrator of :mod:`synxray.kernels.ray_numpy` (trilinear mu, step 0.1 of the smallest
spacing: the SPEC 5 definition of a pixel), with its time per view::

    python bench/bench_raycast.py [--det 128] [--out bench/raycast_accuracy.json]

Frame time before/after the in-kernel rays and empty-space skipping (issue 22.3), 256^2 cone view,
the chest CT at 64^3, 256^3 and native 512 x 470 x 512, Warp CPU and Numba (pytest-benchmark)::

    python -m pytest bench/bench_raycast.py -k "frame or fixed_cost" --benchmark-columns=median,min,rounds

("torch-rays" is the path before: rays built in torch per pixel, then the kernel; "in-kernel" and
"in-kernel+skip" make the rays in the kernel, without and with the 8^3 max-mu grid.)

Poses per launch against views/s (issue 24.4), 200^2 cone views of the chest CT subsampled 4x
(128 x 118 x 128, as tests/carm/test_diff.py), 1, 4, 16, 64 poses per ``RayProjector.sweep`` call::

    python -m pytest bench/bench_raycast.py -k batched --benchmark-columns=median,min,rounds
    python bench/bench_raycast.py --frames [--out bench/raycast_frames.json]    # both tables, printed
"""

import argparse
import json
import os
import subprocess
import time

import numpy as np
import pytest
import torch

from synxray.carm.geometry import Geometry

CONE = Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, secondary=10.0)


def chest256():
    """The fetched chest CT (``synxray fetch-example chest-ct-dicom``) resampled linearly to 256^3, HU and mm."""
    from scipy.ndimage import zoom

    import synxray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    f = [256 / n for n in vol.hu.shape]
    hu = zoom(vol.hu, f, order=1).astype(np.float32)
    # zoom maps the corner voxels onto each other: output voxel i sits at input i (n - 1) / 255
    return hu, tuple(s * (n - 1) / 255 for s, n in zip(vol.spacing, vol.hu.shape))


@pytest.fixture(scope="module")
def chest():
    return chest256()


@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_ray_forward(benchmark, chest, device, method):
    from synxray.carm.rays import RayProjector

    hu, sp = chest
    proj = RayProjector(hu, spacing=sp, method=method, device=device)
    proj.integral(CONE)
    benchmark.group = "256^2 from the 256^3 chest CT, one cone view: forward"
    benchmark.pedantic(proj.integral, args=(CONE,), rounds=5, warmup_rounds=1)


@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_ray_forward_numba(benchmark, chest, method):
    from synxray.carm.rays import RayProjector

    hu, sp = chest
    proj = RayProjector(hu, spacing=sp, method=method, backend="numba")
    proj.integral(CONE)
    benchmark.group = "256^2 from the 256^3 chest CT, one cone view: forward"
    benchmark.pedantic(proj.integral, args=(CONE,), rounds=5, warmup_rounds=1)


def backends(rounds=5, out=None):
    """Warp CPU against Numba, forward, 256^2 cone view of the 256^3 chest CT; rounds alternate the backends."""
    from synxray.carm.rays import RayProjector, geometry_rays

    hu, sp = chest256()
    rays = geometry_rays(CONE, hu.shape, sp)
    res = dict(
        detector=list(CONE.detector_shape),
        volume="chest CT resampled to 256^3",
        spacing=sp,
        threads=os.environ.get("SYNXRAY_THREADS", "all cores"),
        rounds=rounds,
        load_before=os.getloadavg(),
        machine=subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
        rows=[],
    )
    for method in ("trilinear", "siddon"):
        projs = {b: RayProjector(hu, spacing=sp, method=method, backend=b, device="cpu") for b in ("warp", "numba")}
        for p in projs.values():
            p.integral(CONE)  # warm-up (compile, load)
        imgs = {b: p.integrate_rays(*rays).numpy() for b, p in projs.items()}  # float64 per ray
        ts = {b: [] for b in projs}
        for _ in range(rounds):
            for b, p in projs.items():
                t = time.perf_counter()
                p.integral(CONE)
                ts[b].append(time.perf_counter() - t)
        diff = float(np.abs(imgs["numba"] - imgs["warp"]).max() / np.abs(imgs["warp"]).max())
        for b in projs:
            res["rows"].append(
                dict(
                    method=method,
                    backend=b,
                    median_s=float(np.median(ts[b])),
                    min_s=min(ts[b]),
                    max_s=max(ts[b]),
                    times_s=ts[b],
                    max_rel_diff_numba_vs_warp=diff,
                )
            )
            print(
                f"{method:10s} {b:6s} median {np.median(ts[b]):.3f} s (min {min(ts[b]):.3f}, max {max(ts[b]):.3f})"
                f"  numba vs warp (float64 rays) max |diff| / max {diff:.2e}",
                flush=True,
            )
    res["load_after"] = os.getloadavg()
    if out:
        with open(out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


def raw_kernels(rounds=5):
    """The kernel launches alone (rays made once, volume resident): Warp ``integrate`` against Numba ``integrate``."""
    from synxray._shared import devices
    from synxray.carm.rays import RayProjector, geometry_rays
    from synxray.kernels import ray_numba, ray_warp

    wp = devices._wp()
    hu, sp = chest256()
    o, d = (x.numpy() for x in geometry_rays(CONE, hu.shape, sp))
    ow, dw = wp.array(o, dtype=wp.vec3d, device="cpu"), wp.array(d, dtype=wp.vec3d, device="cpu")
    out_n, out_w = np.empty(len(o)), wp.empty(len(o), dtype=wp.float64, device="cpu")
    for method in ("siddon", "trilinear"):
        p = RayProjector(hu, spacing=sp, method=method, device="cpu")
        fns = {
            "warp": lambda: ray_warp.integrate(p._mu, sp, ow, dw, method, p.step, p.box, out_w, fast=True),
            "numba": lambda: ray_numba.integrate(p.mu_host, sp, o, d, method, p.step, p.box, out_n, fast=True),
        }
        ts = {b: [] for b in fns}
        for f in fns.values():
            f()
        load = os.getloadavg()
        for _ in range(rounds):
            for b, f in fns.items():
                t = time.perf_counter()
                f()
                ts[b].append(time.perf_counter() - t)
        print(
            f"{method:10s} kernels only, load {load[0]:.1f}: "
            + ", ".join(f"{b} median {np.median(v):.3f} s (min {min(v):.3f}, max {max(v):.3f})" for b, v in ts.items()),
            flush=True,
        )


def test_splat_forward(benchmark, chest, device):
    from synxray.carm.projector import CarmProjector

    hu, sp = chest
    proj = CarmProjector(hu, model="attenuation", spacing=sp, device=device, splat="bilinear", supersample="auto")
    proj.render(CONE)
    benchmark.group = "256^2 from the 256^3 chest CT, one cone view: forward"
    benchmark.pedantic(proj.render, args=(CONE,), rounds=5, warmup_rounds=1)


@pytest.mark.parametrize("what", ["pose", "pose+volume"])
@pytest.mark.parametrize("method", ["trilinear", "siddon"])
def test_ray_forward_backward(benchmark, chest, device, method, what):
    from synxray.carm.pose import Pose, render
    from synxray.carm.rays import RayProjector

    hu, sp = chest
    proj = RayProjector(hu, spacing=sp, method=method, device=device)
    mu = torch.from_numpy(proj.mu_host).requires_grad_(what == "pose+volume")

    def step():
        pose = Pose.from_geometry(CONE, proj.shape, proj.spacing, requires_grad=True)
        img = render(proj, pose, mu=mu if what == "pose+volume" else None)
        img.sum().backward()

    step()
    benchmark.group = "256^2 from the 256^3 chest CT, one cone view: forward + backward"
    benchmark.pedantic(step, rounds=3, warmup_rounds=1)


POSES = {
    "cone AP": dict(projection="cone"),
    "cone LAO30/CRA15": dict(projection="cone", primary=30.0, secondary=15.0),
    "cone lateral": dict(projection="cone", primary=90.0),
    "parallel AP": dict(projection="parallel"),
    "parallel oblique 30/15": dict(projection="parallel", primary=30.0, secondary=15.0),
}


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _timed(fn, reps=3):
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return out, float(np.median(ts))


def study(det=128, out=None, ref_step=0.1):
    from synxray.carm.geometry import pixel_rays
    from synxray.carm.projector import CarmProjector
    from synxray.carm.rays import RayProjector
    from synxray.kernels import ray_numpy

    hu, sp = chest256()
    load = os.getloadavg()
    renderers = {
        "ray trilinear (step 0.5 voxel)": RayProjector(hu, spacing=sp, method="trilinear"),
        "ray trilinear (step 1 voxel)": RayProjector(hu, spacing=sp, method="trilinear", step=min(sp)),
        "ray siddon": RayProjector(hu, spacing=sp, method="siddon"),
        "splat area (the splat's default)": CarmProjector(hu, model="attenuation", spacing=sp, method="splat"),
        "splat bilinear, supersample auto": CarmProjector(hu, model="attenuation", spacing=sp, splat="bilinear"),
        "splat bilinear, supersample 2": CarmProjector(
            hu, model="attenuation", spacing=sp, splat="bilinear", supersample=2
        ),
    }
    rows = []
    for name, kw in POSES.items():
        pitch = 3.2 if kw["projection"] == "cone" else 2.0
        g = Geometry(detector_shape=(det, det), pixel_pitch=(pitch, pitch), sid=750.0, sdd=1200.0, **kw)
        o, d = (x.reshape(-1, 3) for x in pixel_rays(g, hu.shape, sp))  # the documented rays
        mu = renderers["ray siddon"].mu_host
        t = time.perf_counter()
        cache = f"/tmp/synxray_raycast_ref_{det}_{ref_step}_{name.replace(' ', '_').replace('/', '-')}.npy"
        if os.path.exists(cache):  # the reference takes 15-60 s per pose; reuse it between runs
            ref = np.load(cache)
        else:
            ref = ray_numpy.integrate(mu, sp, o, d, "trilinear", ref_step * min(sp)).reshape(det, det)
            np.save(cache, ref)
        t_ref = time.perf_counter() - t
        for rname, r in renderers.items():
            if isinstance(r, RayProjector):
                img, sec = _timed(lambda: r.integral(g).numpy())
            else:
                img, sec = _timed(lambda: r.render(g).integral.numpy())
            rows.append(dict(pose=name, renderer=rname, rel_l2=_rel(img, ref), seconds=sec))
            print(f"{name:24s} {rname:34s} rel L2 {100 * rows[-1]['rel_l2']:.3f} %  {sec * 1e3:8.1f} ms", flush=True)
        print(f"{name:24s} float64 reference {t_ref:.1f} s", flush=True)
    from synxray.carm.projector import CarmProjector as _CP

    info = dict(
        splat_default=_CP(np.zeros((2, 2, 2), np.float32), model="attenuation").splat,
        detector=det,
        volume="chest CT resampled to 256^3",
        spacing=sp,
        reference_step_mm=ref_step * min(sp),
        load_before=load,
        load_after=os.getloadavg(),
        machine=subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
        rows=rows,
    )
    if out:
        with open(out, "w") as fh:
            json.dump(info, fh, indent=1)
    return info


# -- issue 22.3 / 24.4: in-kernel rays, empty-space skipping, batched poses -------------------------------

FRAME = Geometry(detector_shape=(256, 256), pixel_pitch=(1.6, 1.6), sid=750.0, sdd=1200.0, secondary=10.0)
PATHS = ("torch-rays", "in-kernel", "in-kernel+skip")


def chest_at(n):
    """The chest CT resampled linearly to ``n`` voxels per axis (0: native), HU float32 and mm."""
    import synxray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    if not n:
        return np.ascontiguousarray(vol.hu, dtype=np.float32), tuple(vol.spacing)
    from scipy.ndimage import zoom

    hu = zoom(vol.hu, [n / m for m in vol.hu.shape], order=1).astype(np.float32)
    return hu, tuple(s * (m - 1) / (n - 1) for s, m in zip(vol.spacing, vol.hu.shape))


def chest_sub4():
    """The chest CT subsampled 4x per axis (128 x 118 x 128, 2.8 mm), as tests/carm/test_diff.py."""
    import synxray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    return vol.hu[::4, ::4, ::4].copy(), tuple(4 * s for s in vol.spacing)


def frame_fn(hu, sp, backend, path, geometry=FRAME):
    """One new-pose frame through ``path`` (see :data:`PATHS`) as a zero-argument callable."""
    from synxray.carm.rays import RayProjector, geometry_rays

    p = RayProjector(hu, spacing=sp, device="cpu", backend=backend, skip_block=8 if path.endswith("skip") else 0)
    if path == "torch-rays":
        H, W = geometry.detector_shape
        return lambda: p.integrate_rays(*geometry_rays(geometry, p.shape, p.spacing)).view(H, W).to(torch.float32)
    return lambda: p.integral(geometry)


_VOLS = {}


def _vol(name):
    if name not in _VOLS:
        _VOLS.clear()  # one volume resident at a time (native is 1 GB as HU + mu)
        _VOLS[name] = chest_at({"64^3": 64, "256^3": 256, "native": 0}[name])
    return _VOLS[name]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("backend", ["warp", "numba"])
@pytest.mark.parametrize("volume", ["64^3", "256^3", "native"])
def test_frame(benchmark, volume, backend, path):
    fn = frame_fn(*_vol(volume), backend, path)
    fn()
    benchmark.group = f"256^2 cone frame, chest CT {volume}"
    benchmark.pedantic(fn, rounds=3 if volume == "native" else 5, warmup_rounds=0)


SMALL = Geometry(detector_shape=(128, 128), pixel_pitch=(3.2, 3.2), sid=750.0, sdd=1200.0, secondary=10.0)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("backend", ["warp", "numba"])
@pytest.mark.parametrize("volume", ["chest/8", "air"])
def test_fixed_cost(benchmark, volume, backend, path):
    """The issue's case, 128^2 from the chest CT subsampled 8x (64 x 59 x 64), and an all-air volume of that
    shape (every ray misses the support box: what is left is the per-frame fixed cost)."""
    import synxray

    vol = synxray.load_ct(str(synxray.fetch_example("chest-ct-dicom")), view="ap")
    hu, sp = vol.hu[::8, ::8, ::8].copy(), tuple(8 * s for s in vol.spacing)
    if volume == "air":
        hu[...] = -1000.0
    fn = frame_fn(hu, sp, backend, path, SMALL)
    fn()
    benchmark.group = f"128^2 cone frame, {volume} 64 x 59 x 64"
    benchmark.pedantic(fn, rounds=20, warmup_rounds=1)


BATCH = Geometry(detector_shape=(200, 200), pixel_pitch=(2.0, 2.0), sid=750.0, sdd=1200.0)


def batch_poses(v, seed=0, base=BATCH):
    """``v`` random poses of ``base``: primary uniform in +-40 degrees, secondary in +-20."""
    rng = np.random.default_rng(seed)
    return [base.with_pose(float(a), float(b)) for a, b in zip(rng.uniform(-40, 40, v), rng.uniform(-20, 20, v))]


def batch_case(vol, spacing=None, backend="warp", device="cpu", poses=16, base=BATCH, method="trilinear"):
    """A resident :class:`~synxray.carm.rays.RayProjector` and a call that renders ``poses`` views in one launch.

    ``vol``: HU array (with ``spacing`` in mm), or anything ``RayProjector`` reads
    (a ``Volume``, a gray array).  The poses are :func:`batch_poses` of ``base``.  The
    kernels are compiled here; ``call()`` returns the (poses, H, W) float32 stack.
    Returns ``(projector, call)``.
    """
    from synxray.carm.rays import RayProjector

    kw = {} if spacing is None else dict(spacing=spacing)
    p = RayProjector(vol, device=device, backend=backend, method=method, **kw)
    geoms = batch_poses(poses, base=base)
    p.sweep(geoms)
    return p, lambda: p.sweep(geoms)


@pytest.fixture(scope="module")
def chest4():
    return chest_sub4()


@pytest.mark.parametrize("per_launch", [1, 4, 16, 64])
@pytest.mark.parametrize("backend", ["warp", "numba"])
def test_batched(benchmark, chest4, backend, per_launch):
    hu, sp = chest4
    _, run = batch_case(hu, sp, backend, "cpu", per_launch)
    benchmark.group = "200^2 cone views of the chest CT /4, one sweep call (views/s = poses / time)"
    benchmark.extra_info["poses"] = per_launch
    benchmark.pedantic(run, rounds=3, warmup_rounds=0)


def _stats(fn, rounds):
    ts = []
    for _ in range(rounds):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(min(ts))


def _interleaved(fns, rounds):
    """Median and min seconds of each callable, rounds interleaved (round r runs every callable once), so
    that a shared machine's load changes hit every variant alike."""
    ts = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: (float(np.median(v)), float(min(v))) for k, v in ts.items()}


def frames(out=None, volumes=("64^3", "256^3", "native"), rounds=5):
    """Both tables of issue 22.3 / 24.4, rounds interleaved across the compared variants, printed (and JSON)."""
    from synxray.carm.rays import RayProjector
    from synxray.kernels import ray_warp

    res = dict(
        machine=subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
        cpus=len(os.sched_getaffinity(0)),
        load_before=os.getloadavg(),
        frames=[],
        batched=[],
    )
    for vname in volumes:
        hu, sp = _vol(vname)
        fns = {(b, path): frame_fn(hu, sp, b, path) for b in ("warp", "numba") for path in PATHS}
        ref = fns["warp", "torch-rays"]().numpy()
        diffs = {}
        for k, fn in fns.items():
            diffs[k] = float(np.abs(fn().numpy() - ref).max() / np.abs(ref).max())
        load = os.getloadavg()[0]
        stats = _interleaved(fns, 3 if vname == "native" else rounds)
        for (b, path), (med, mn) in stats.items():
            res["frames"].append(
                dict(
                    volume=vname,
                    shape=list(hu.shape),
                    backend=b,
                    path=path,
                    median_s=med,
                    min_s=mn,
                    load=load,
                    max_rel_diff_vs_warp_torch_rays=diffs[b, path],
                )
            )
            print(
                f"{vname:6s} {str(hu.shape):16s} {b:5s} {path:15s} median {med * 1e3:8.1f} ms  min {mn * 1e3:8.1f} ms"
                f"  load {load:.1f}  max|diff|/max {diffs[b, path]:.1e}",
                flush=True,
            )
        g = ray_warp.skip_grid(np.maximum(0.02 * (1 + hu / 1000.0), 0.0).astype(np.float32), 8)
        res.setdefault("skip_grid", {})[vname] = dict(
            shape=list(g.shape), bytes=int(g.nbytes), empty_fraction=float((g == 0).mean())
        )
        print(
            f"{vname}: 8^3 max-mu grid {g.shape}, {g.nbytes / 1e6:.3f} MB, empty blocks {100 * (g == 0).mean():.1f} %",
            flush=True,
        )
    _VOLS.clear()
    hu, sp = chest_sub4()
    for backend in ("warp", "numba"):
        p = RayProjector(hu, spacing=sp, device="cpu", backend=backend)
        fns = {}
        for v in (1, 4, 16, 64):
            geoms = batch_poses(v)
            p.sweep(geoms)
            fns[v] = lambda g=geoms: p.sweep(g)
        load = os.getloadavg()[0]
        for v, (med, mn) in _interleaved(fns, 3).items():
            res["batched"].append(
                dict(backend=backend, poses=v, median_s=med, min_s=mn, views_per_s=v / med, load=load)
            )
            print(
                f"batched {backend:5s} {v:3d} poses/launch  median {med * 1e3:8.1f} ms  {v / med:7.2f} views/s "
                f"(min {mn * 1e3:8.1f} ms, {v / mn:7.2f} views/s)  load {load:.1f}",
                flush=True,
            )
    res["load_after"] = os.getloadavg()
    if out:
        with open(out, "w") as fh:
            json.dump(res, fh, indent=1)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--det", type=int, default=128)
    ap.add_argument(
        "--out",
        default=None,
        help="JSON (default bench/raycast_accuracy.json, with --backends bench/raycast_backends.json)",
    )
    ap.add_argument("--backends", action="store_true", help="Warp CPU against Numba, forward, 256^2 (not the study)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--raw", action="store_true", help="with --backends: the kernel launches alone, printed")
    ap.add_argument(
        "--frames",
        action="store_true",
        help="frame times before/after (issue 22.3) and poses per launch against views/s (issue 24.4)",
    )
    ap.add_argument("--volumes", default="64^3,256^3,native", help="with --frames: comma-separated")
    a = ap.parse_args()
    if a.frames:
        frames(a.out or "bench/raycast_frames.json", tuple(a.volumes.split(",")), a.rounds)
    elif a.backends and a.raw:
        raw_kernels(a.rounds)
    elif a.backends:
        backends(a.rounds, a.out or "bench/raycast_backends.json")
    else:
        study(a.det, a.out or "bench/raycast_accuracy.json")

"""The prepared GPU check: CUDA tests, CUDA-against-CPU equality, headline benchmarks, one table.

On a machine with a GPU (at most 8 minutes; ``bench/gpu_check.sh`` wraps this)::

    python bench/gpu_check.py --device cuda:0

The same code on tiny sizes on the CPU (what ``tests/commands/test_gpu_check.py`` runs, so this script cannot rot)::

    python bench/gpu_check.py --device cpu --quick

Sections, one row each in the printed table (``--json PATH`` writes the rows too):

``tests``
    ``pytest -q tests -k cuda`` in a subprocess (every test parametrised on
    ``cuda:0`` by ``tests/conftest.py``, and ``tests/kernels/test_cuda_compile.py``):
    passed, and failed + errors (must be 0).  ``--quick`` runs one small
    selection of it instead.
``equal``
    The device under test against Warp on the CPU (one CPU thread), per model:
    ``max |a - b| / max |b|``.  Integer fixed point must be bit-identical
    (bound 0); float32 sums within 1e-5 (atomic adds in another order, FMA
    contraction on the GPU), float64 within 1e-9.
``bench``
    Headline figures (median of timed repeats after a warm-up; on CUDA with
    device synchronisation): one parallel view of a 256^3 and a 512^3 phantom,
    the 637-view grid sweep (counts cold, then cached), 200^2 DRRs per second
    from a CT with the rays of a batch of views in one launch, C-arm frames
    per second (lut model, area splat), SR training steps per second (TTSR).
    Each figure times the case that the benchmark itself times, built by its
    function (named in the row's note): ``bench_projector.view_case``,
    ``bench_sweep.sweep_case``, ``bench_raycast.batch_case``,
    ``bench_carm.sweep_case``, ``bench_sr_train.step_case``; only the sizes
    and the device are this script's.
    ``dev MiB`` is the device memory of the arrays one call keeps, computed
    from their sizes (:func:`memory_estimate`), not measured.

Exit status 0 when every row is ok, 1 when some check failed, 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # the benchmarks (bench.bench_*) when run as ``python bench/gpu_check.py``

#: Sizes of the full run (a GPU) and of ``--quick`` (tiny, the CPU path of the test suite).
SIZES = {
    False: dict(
        eq_n=48,
        eq_det=(40, 44),
        par=(256, 512),
        grid_n=256,
        drr=200,
        drr_batch=16,
        ct_n=256,
        carm_n=256,
        carm_det=256,
        sr_config="sr/configs/ttsr.yaml",
        sr_volume=256,
        sr_image=256,
        sr_crop=160,
        reps=5,
        cap_s=20.0,
    ),
    True: dict(
        eq_n=10,
        eq_det=(9, 11),
        par=(16, 24),
        grid_n=12,
        drr=12,
        drr_batch=2,
        ct_n=16,
        carm_n=12,
        carm_det=12,
        sr_config="sr/configs/cpu_ttsr.yaml",
        sr_volume=32,
        sr_image=64,
        sr_crop=32,
        reps=2,
        cap_s=5.0,
    ),
}

_DEADLINE = [math.inf]  # perf_counter() time past which no further check starts (--budget)


def _out_of_time(table, section, check, unit, need_s) -> bool:
    """Record ``check`` as not run (a failed row) when less than ``need_s`` seconds of the budget are left."""
    left = _DEADLINE[0] - time.perf_counter()
    if left >= need_s:
        return False
    table.add(section, check, math.nan, unit, ok=False, note=f"not run: {max(left, 0):.0f} s of the budget left")
    return True


EQ_BOUND = {"fixed": 0.0, "float32": 1e-5, "float64": 1e-9}
MIB = 1024.0**2


class Table:
    """Rows of (section, check, value, unit, bound, ok, dev MiB, note)."""

    def __init__(self):
        self.rows = []

    def add(self, section, check, value, unit, *, bound="", ok=True, mib=None, note=""):
        value = float(value)
        ok = bool(ok) and math.isfinite(value)
        self.rows.append(
            dict(
                section=section,
                check=check,
                value=value,
                unit=unit,
                bound=str(bound),
                ok=ok,
                mib=None if mib is None else float(mib),
                note=note,
            )
        )

    def fail(self, section, check, unit, exc):
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0][:160]
        self.add(section, check, math.nan, unit, ok=False, note=msg)

    def render(self) -> str:
        head = ("section", "check", "value", "unit", "bound", "ok", "dev MiB", "note")
        body = [
            (
                r["section"],
                r["check"],
                _fmt(r["value"]),
                r["unit"],
                r["bound"],
                "ok" if r["ok"] else "FAIL",
                "" if r["mib"] is None else f"{r['mib']:.3g}",
                r["note"],
            )
            for r in self.rows
        ]
        width = [max(len(str(x)) for x in col) for col in zip(head, *body)]
        line = lambda cells: "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, width)) + " |"  # noqa: E731
        return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in width) + "|", *map(line, body)])


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "nan"
    if v == 0 or v == int(v) and abs(v) < 1e6:
        return str(int(v))
    return f"{v:.3g}" if abs(v) < 1e-2 else f"{v:.4g}"


# -- device memory of one call, from the arrays the library allocates -----------------------------


def memory_estimate(
    kind: str, shape, detector=(0, 0), *, views=1, rays_per_view=None, accumulate="float32", channels=4
) -> int:
    """Bytes of device memory that one call keeps resident (volume, tables, counts, outputs).

    Parameters
    ----------
    kind : {"parallel", "sweep", "carm", "rays", "physics"}
        :class:`synxray.Projector` view or sweep, :class:`synxray.CarmProjector`
        ``lut`` view, :class:`synxray.RayProjector` batch, material path lengths.
    shape : (n, h, w)
        Volume voxels.
    detector : (H, W)
        Pixels per view.
    views : int
        Views of a sweep or of a ray batch.
    rays_per_view : int, optional
        Default ``H * W`` (one ray per pixel).
    accumulate : {"float32", "float64", "fixed"}
        Parallel accumulators: 4 B (float32 / int32 counts) or 8 B per bin.
    channels : int
        Materials of the physics model.
    """
    n, h, w = (int(v) for v in shape)
    H, W = (int(v) for v in detector)
    vox, px = n * h * w, H * W
    if kind in ("parallel", "sweep"):
        acc = 4 if accumulate == "float32" else 8
        # uint8 volume, weight table, S and D, their scratch pair (GPU slabs), the cached D clone,
        # per-line extents (int32 pairs), the float32 image; a sweep keeps every view's image and counts
        per_view = 2 * acc * px * 2 + acc * px + 4 * px
        total = vox + 256 * 8 + 2 * 4 * n * h + per_view
        if kind == "sweep":
            total += (views - 1) * (4 * px + acc * px)
        return total
    if kind == "carm":
        acc = (H + 4) * (W + 4) * 4  # padded float32 accumulators (PAD = 2 pixels per side)
        # uint8 volume, int32 extents, S + cached D, axis tables (vec3d per sub-voxel index), zero and image
        return vox + 2 * 4 * n * h + 2 * acc + 24 * (n + h + w) + 2 * 4 * px
    if kind == "rays":
        r = views * (rays_per_view or px)
        return 4 * vox + r * (2 * 24 + 8)  # float32 mu, vec3d origins + directions, float64 integrals
    if kind == "physics":
        r = views * (rays_per_view or px)
        return 4 * vox + vox + r * (2 * 24 + 4 * channels)  # float32 HU, uint8 labels, rays, float32 (R, M)
    raise ValueError(f"unknown kind {kind!r}")


# -- helpers ---------------------------------------------------------------------------------------


def _sync(device):
    import warp as wp

    wp.synchronize_device(device)
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def _timed(fn, device, reps, cap_s):
    """Median seconds of ``fn()`` over up to ``reps`` timed calls after one warm-up (stops past ``cap_s``)."""
    fn()
    _sync(device)
    times, start = [], time.perf_counter()
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
        if time.perf_counter() - start > cap_s:
            break
    return statistics.median(times)


def _host(x):
    import torch

    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    if hasattr(x, "numpy"):
        return x.numpy()
    return np.asarray(x)


def _rel(a, b) -> float:
    a = np.asarray(_host(a), dtype=np.float64)
    b = np.asarray(_host(b), dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    scale = np.max(np.abs(b)) if b.size else 0.0
    diff = np.max(np.abs(a - b)) if a.size else 0.0
    return 0.0 if diff == 0 else float(diff / scale) if scale > 0 else math.inf


def _ct(n, quick):
    """The volume of the DRR benchmark: the example chest CT if it is cached (no download), else the phantom.

    ``--quick`` always takes the ``n``^3 phantom (tiny sizes).
    """
    import synxray

    if quick:
        return synxray.head_phantom(n), f"phantom {n}^3"
    cache = Path(os.environ.get("SYNXRAY_CACHE", Path.home() / ".cache" / "synxray"))
    for name in ("chest-ct-dicom", "chest-ct-nifti"):
        if (cache / name).exists() or any(cache.glob(f"{name}*")):
            try:
                vol = synxray.load_ct(synxray.fetch_example(name))
                return vol, f"{name} {tuple(vol.hu.shape)}"
            except Exception:  # noqa: BLE001 - an incomplete cache: fall back to the phantom
                pass
    gray = synxray.head_phantom(n)
    return gray, f"phantom {n}^3 (no cached chest CT)"


# -- sections --------------------------------------------------------------------------------------


def run_tests(table, quick, timeout_s, pytest_args):
    args = pytest_args or (
        ["tests/kernels/test_cuda_compile.py", "-k", "generic"] if quick else ["tests", "-k", "cuda"]
    )
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args]
    label = "pytest " + " ".join(args)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
        out = proc.stdout + proc.stderr
    except subprocess.TimeoutExpired:
        for what, bound in ((": passed", "> 0"), (": failed+errors", "0")):
            table.add(
                "tests",
                label + what,
                math.nan,
                "tests",
                bound=bound,
                ok=False,
                note=f"timed out after {timeout_s:.0f} s",
            )
        return
    wall = time.perf_counter() - t0
    counts = {k: int(v) for v, k in re.findall(r"(\d+) (passed|failed|errors?|skipped|deselected)", out)}
    bad = counts.get("failed", 0) + counts.get("error", 0) + counts.get("errors", 0)
    passed = counts.get("passed", 0)
    ok_run = proc.returncode in (0, 1)
    table.add(
        "tests",
        label + ": passed",
        passed,
        "tests",
        bound="> 0",
        ok=passed > 0 and ok_run,
        note=f"{counts.get('skipped', 0)} skipped, {wall:.0f} s",
    )
    fails = [ln for ln in out.splitlines() if ln.startswith(("FAILED", "ERROR"))]
    table.add(
        "tests",
        label + ": failed+errors",
        bad,
        "tests",
        bound="0",
        ok=bad == 0 and ok_run,
        note="; ".join(fails[:3])[:200],
    )


def run_equal(table, device, quick):
    """The device under test against Warp on the CPU with one thread, for each model."""
    import warp as wp

    import synxray
    from synxray.kernels import ray_warp
    from synxray.physics import Spectrum

    sz = SIZES[quick]
    n = sz["eq_n"]
    vol = synxray.head_phantom(n)
    hu = vol.astype(np.float32) * np.float32(8.0) - np.float32(1000.0)
    det = sz["eq_det"]
    ang = (33.3, -61.7)
    g = synxray.Geometry(
        detector_shape=det, pixel_pitch=(2.0 * n / det[0],) * 2, sid=3.0 * n, sdd=4.5 * n, primary=12.0, secondary=-7.0
    )
    spec = Spectrum.monochromatic(60.0)

    def parallel(acc, splat, s, dev, threads):
        kw = dict(
            backend="warp",
            device=dev,
            accumulate=acc,
            splat=splat,
            supersample=s,
            detector_shape=det,
            cache_counts=False,
            threads=threads,
        )
        return synxray.project(vol, ang, **kw) if acc == "fixed" else synxray.render(vol, ang, **kw)

    def carm(kw, dev, threads):
        r = synxray.CarmProjector(hu, backend="warp", device=dev, threads=threads, **kw).render(g)
        return r.image if r.path_lengths is None else r.path_lengths

    def rays(dt, method, dev, threads):
        mu = (vol / 2550.0).astype(dt)
        return synxray.RayProjector(mu=mu, method=method, device=dev, threads=threads).integral(g)

    def adjoint(method, dev, threads):
        rng = np.random.default_rng(1)
        mu = wp.array(rng.random((n, n, n)), dtype=wp.float64, device=dev)
        R = 64
        o = np.column_stack([np.full(R, -2.0 * n), rng.uniform(0.2 * n, 0.8 * n, (R, 2))])
        d = np.column_stack([np.ones(R), rng.uniform(-0.3, 0.3, (R, 2))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        go, gd = (wp.zeros(R, dtype=wp.vec3d, device=dev) for _ in range(2))
        gmu = wp.zeros_like(mu)
        full = (np.zeros(3), np.full(3, float(n)))
        ray_warp.integrate_backward(
            mu,
            (1.0, 1.0, 1.0),
            wp.array(o, dtype=wp.vec3d, device=dev),
            wp.array(d, dtype=wp.vec3d, device=dev),
            method,
            0.5,
            full,
            wp.ones(R, dtype=wp.float64, device=dev),
            go,
            gd,
            gmu,
            threads=threads,
        )
        return np.concatenate([go.numpy().ravel(), gd.numpy().ravel(), gmu.numpy().ravel()])

    cases = []
    for splat, s in (("nearest", 1), ("bilinear", 1), ("nearest", 2)):
        cases.append(
            (f"parallel fixed {splat} s{s}", "fixed", lambda d, t, a=splat, b=s: parallel("fixed", a, b, d, t))
        )
    for splat, s in (("nearest", 1), ("bilinear", 1)):
        cases.append(
            (f"parallel float32 {splat} s{s}", "float32", lambda d, t, a=splat, b=s: parallel("float32", a, b, d, t))
        )
    cases.append(("parallel float64 nearest s2", "float64", lambda d, t: parallel("float64", "nearest", 2, d, t)))
    for label, kw in (
        ("lut area", dict(model="lut", splat="area")),
        ("lut nearest", dict(model="lut", splat="nearest")),
        ("attenuation bilinear", dict(model="attenuation", splat="bilinear", method="splat")),
        ("attenuation ray", dict(model="attenuation", method="ray")),
        ("physics path lengths", dict(model="physics", spectrum=spec)),
    ):
        cases.append((f"C-arm {label}", "float32", lambda d, t, k=kw: carm(k, d, t)))
    for dt, bound in ((np.float32, "float32"), (np.float64, "float64")):
        for method in ("siddon", "trilinear"):
            cases.append((f"rays {np.dtype(dt).name} {method}", bound, lambda d, t, a=dt, m=method: rays(a, m, d, t)))
    for method in ("siddon", "trilinear"):
        cases.append((f"ray adjoint float64 {method}", "float64", lambda d, t, m=method: adjoint(m, d, t)))

    for label, kind, fn in cases:
        if _out_of_time(table, "equal", label, "max rel", 5):
            continue
        try:
            got, ref = fn(device, None), fn("cpu", 1)
            if kind == "fixed":
                pairs = list(zip(got, ref))  # (S, D): int64 sums and counts, compared exactly
                value = max(_rel(a, b) for a, b in pairs)
                ok = all(np.array_equal(_host(a), _host(b)) for a, b in pairs)
            else:
                value = _rel(got, ref)
                ok = value <= EQ_BOUND[kind]
            table.add(
                "equal",
                label,
                value,
                "max rel",
                bound=("bit-identical" if kind == "fixed" else f"<= {EQ_BOUND[kind]:g}"),
                ok=ok,
            )
        except Exception as exc:  # noqa: BLE001 - one broken model must not hide the others
            table.fail("equal", label, "max rel", exc)


def _bench_parallel(table, device, sz, n):
    import synxray
    from bench import bench_projector

    vol = synxray.head_phantom(n)
    proj, view = bench_projector.view_case(vol, "warp", device, counts="cold")
    t = _timed(view, device, sz["reps"], sz["cap_s"])
    table.add(
        "bench",
        f"parallel {n}^3 view (20,-10)",
        1e3 * t,
        "ms/view",
        mib=memory_estimate("parallel", vol.shape, proj.detector_shape) / MIB,
        note="counts cold (S and D); bench_projector.view_case",
    )


def _bench_grid(table, device, sz, n):
    import synxray
    from bench import bench_sweep

    vol = synxray.head_phantom(n)
    bench_sweep.warm_kernels("warp", device)
    proj, run = bench_sweep.sweep_case(vol, "warp", device, bench_sweep.GRID)
    walls = []
    for _ in range(2):  # counts cold, then cached
        _sync(device)
        t0 = time.perf_counter()
        run()
        _sync(device)
        walls.append(time.perf_counter() - t0)
    bench_sweep.COUNT_CACHE.clear()
    views = len(bench_sweep.GRID)
    mib = memory_estimate("sweep", vol.shape, proj.detector_shape, views=views) / MIB
    for label, wall in (("cold", walls[0]), ("cached", walls[1])):
        table.add(
            "bench",
            f"{views}-view grid {n}^3, counts {label}",
            views / wall,
            "views/s",
            mib=mib,
            note=f"{wall:.2f} s, blocks of 16 views; bench_sweep.sweep_case",
        )


def _bench_drr(table, device, sz, quick):
    from bench import bench_raycast

    px, B = sz["drr"], sz["drr_batch"]
    ct, what = _ct(sz["ct_n"], quick)
    extent = _extent_mm(ct)
    base = bench_raycast.Geometry(
        detector_shape=(px, px), pixel_pitch=(1.5 * extent / px,) * 2, sid=2.0 * extent, sdd=3.0 * extent
    )
    proj, run = bench_raycast.batch_case(ct, backend="warp", device=device, poses=B, base=base)
    t = _timed(run, device, sz["reps"], sz["cap_s"])
    table.add(
        "bench",
        f"DRRs {px}^2, {B} views per ray launch",
        B / t,
        "DRR/s",
        mib=memory_estimate("rays", proj.shape, (px, px), views=B) / MIB,
        note=f"{what}; bench_raycast.batch_case",
    )


def _extent_mm(vol) -> float:
    """The longest side in mm of a ``Volume`` (its spacing) or of an array (1 mm voxels, the projectors' default)."""
    if hasattr(vol, "hu"):
        return float(max(s * n for s, n in zip(vol.spacing, vol.hu.shape)))
    return float(max(np.shape(vol)))


def _bench_carm(table, device, sz):
    import synxray
    from bench import bench_carm

    n, H = sz["carm_n"], sz["carm_det"]
    hu = synxray.head_phantom(n).astype(np.float32) * np.float32(8.0) - np.float32(1000.0)
    base = synxray.Geometry(detector_shape=(H, H), pixel_pitch=(1.5 * n / H,) * 2, sid=3.0 * n, sdd=4.5 * n)
    frames = [base.with_pose(float(a), 10.0) for a in range(-30, 31, 6)]
    # counts D cached per geometry, as in a fluoroscopy loop over known poses
    _, run = bench_carm.sweep_case(hu, "lut", "area", "warp", device, cold=False, sweep=frames)
    t = _timed(run, device, sz["reps"], sz["cap_s"])
    table.add(
        "bench",
        f"C-arm {n}^3 lut area, {H}^2 frames",
        len(frames) / t,
        "frames/s",
        mib=memory_estimate("carm", hu.shape, (H, H)) / MIB,
        note=f"counts cached, sweeps of {len(frames)} frames; bench_carm.sweep_case",
    )


def _bench_sr(table, device, sz):
    import torch

    from bench import bench_sr_train

    with tempfile.TemporaryDirectory(prefix="gpu_check_sr_") as tmp:
        overrides = [
            "data.source=phantom",
            f"data.volume_size={sz['sr_volume']}",
            f"data.image_size={sz['sr_image']}",
            "data.n_train=4",
            "data.n_val=1",
            "data.n_test=1",
            f"data.crop={sz['sr_crop']}",
            "data.crops_per_pair=1",
            f"data.cache_dir={tmp}",
            f"device={device}",
        ]
        _, cfg, step = bench_sr_train.step_case(ROOT / sz["sr_config"], overrides)  # past the warm-up
        t = _timed(step, device, sz["reps"], sz["cap_s"])
    note = f"batch {cfg['train']['batch_size']}, phantom views {sz['sr_image']}^2; bench_sr_train.step_case"
    if device.startswith("cuda"):
        note += f", torch peak {torch.cuda.max_memory_allocated() / MIB:.0f} MiB"
    table.add(
        "bench", f"SR training ({Path(sz['sr_config']).stem}, crop {sz['sr_crop']})", 1.0 / t, "steps/s", note=note
    )


def run_bench(table, device, quick):
    sz = SIZES[quick]
    jobs = [
        (f"parallel {n}^3 view (20,-10)", "ms/view", 20, lambda n=n: _bench_parallel(table, device, sz, n))
        for n in sz["par"]
    ]
    jobs += [
        (f"637-view grid {sz['grid_n']}^3", "views/s", 30, lambda: _bench_grid(table, device, sz, sz["grid_n"])),
        (
            f"DRRs {sz['drr']}^2, {sz['drr_batch']} views per ray launch",
            "DRR/s",
            30,
            lambda: _bench_drr(table, device, sz, quick),
        ),
        (
            f"C-arm {sz['carm_n']}^3 lut area, {sz['carm_det']}^2 frames",
            "frames/s",
            20,
            lambda: _bench_carm(table, device, sz),
        ),
        (
            f"SR training ({Path(sz['sr_config']).stem}, crop {sz['sr_crop']})",
            "steps/s",
            40,
            lambda: _bench_sr(table, device, sz),
        ),
    ]
    for label, unit, need, job in jobs:
        if _out_of_time(table, "bench", label, unit, need):
            continue
        try:
            job()
        except Exception as exc:  # noqa: BLE001 - one broken benchmark must not hide the others
            table.fail("bench", label, unit, exc)
        finally:
            import gc

            gc.collect()


def memory_table() -> str:
    """Per-view device memory of the headline sizes (the table of docs/cuda.md)."""
    rows = [
        ("parallel view 256^3, float32", memory_estimate("parallel", (256,) * 3, (256, 256))),
        ("parallel view 512^3, float32", memory_estimate("parallel", (512,) * 3, (512, 512))),
        ("parallel view 512^3, fixed", memory_estimate("parallel", (512,) * 3, (512, 512), accumulate="fixed")),
        ("637-view grid sweep 256^3", memory_estimate("sweep", (256,) * 3, (256, 256), views=637)),
        ("C-arm lut view 256^3, 256^2", memory_estimate("carm", (256,) * 3, (256, 256))),
        ("C-arm lut view 512^3, 1024^2", memory_estimate("carm", (512,) * 3, (1024, 1024))),
        ("rays: 16 DRRs 200^2, phantom 256^3", memory_estimate("rays", (256,) * 3, (200, 200), views=16)),
        ("rays: 16 DRRs 200^2, chest CT 470x512x512", memory_estimate("rays", (470, 512, 512), (200, 200), views=16)),
        ("rays: one 256^2 view, 512^3", memory_estimate("rays", (512,) * 3, (256, 256))),
        ("physics: one 256^2 view, 512^3, 4 materials", memory_estimate("physics", (512,) * 3, (256, 256))),
    ]
    w = max(len(r[0]) for r in rows)
    return "\n".join(
        [f"| {'call'.ljust(w)} |   MiB |", f"|{'-' * (w + 2)}|------:|"]
        + [f"| {name.ljust(w)} | {b / MIB:5.1f} |" for name, b in rows]
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--device", default="cuda:0", help="Warp device under test (default cuda:0; 'cpu' for the CPU path)"
    )
    ap.add_argument("--quick", action="store_true", help="tiny sizes (the CPU path of the test suite)")
    ap.add_argument("--sections", default="tests,equal,bench", help="comma-separated subset of tests,equal,bench")
    ap.add_argument(
        "--budget",
        type=float,
        default=460.0,
        help="seconds for the whole check (default 460); later checks past it are failed rows",
    )
    ap.add_argument("--tests-timeout", type=float, default=270.0, help="seconds for the pytest run (default 270)")
    ap.add_argument("--pytest-args", default=None, help="pytest arguments instead of 'tests -k cuda'")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    ap.add_argument("--memory", action="store_true", help="print the per-view device memory estimates and exit")
    args = ap.parse_args(argv)
    if args.memory:
        print(memory_table())
        return 0
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = sorted(set(sections) - {"tests", "equal", "bench"})
    if unknown:
        print(f"gpu_check: unknown section(s) {', '.join(unknown)}; choose from tests,equal,bench", file=sys.stderr)
        return 2
    import warp as wp

    wp.config.quiet = True
    import synxray

    present = synxray.warp_devices()
    if args.device not in present:
        print(
            f"gpu_check: Warp device {args.device!r} is not present here (present: {', '.join(present)}); "
            "pass --device cpu --quick for the CPU path",
            file=sys.stderr,
        )
        return 2
    t0 = time.perf_counter()
    _DEADLINE[0] = t0 + args.budget
    table = Table()
    if "tests" in sections:
        # leave about 150 s of the budget to the equality checks and the benchmarks
        timeout = min(args.tests_timeout, max(10.0, args.budget - 150.0))
        run_tests(table, args.quick, timeout, args.pytest_args.split() if args.pytest_args else None)
    if "equal" in sections:
        run_equal(table, args.device, args.quick)
    if "bench" in sections:
        run_bench(table, args.device, args.quick)
    import torch

    print(
        f"gpu_check on {args.device} ({'quick' if args.quick else 'full'}), Warp {wp.__version__}, "
        f"torch {torch.__version__}, {os.cpu_count()} CPUs, {time.perf_counter() - t0:.0f} s"
    )
    print(table.render())
    if args.json:
        Path(args.json).write_text(json.dumps(dict(device=args.device, quick=args.quick, rows=table.rows), indent=1))
    return 0 if all(r["ok"] for r in table.rows) else 1


if __name__ == "__main__":
    sys.exit(main())

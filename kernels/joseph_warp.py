"""Warp Joseph-style ray kernel (CPU and CUDA): the attenuation line integral, one bilinear sample per slice.

The sampling rule, frame, march box and arithmetic are those of
:mod:`synxray.kernels.joseph_numba` (its module docstring is the
specification): per ray, the dominant axis ``a`` (largest ``|direction /
spacing|``); the chord through the volume box cut into slab segments by the
planes ``u_a = k``; each segment's length times slice ``k``'s bilinear value
(edge value held in the outer half voxel) at the segment's midpoint, which for
an inner slab lies on the slice's centre plane.  Only slabs meeting the march
box are visited; the inner loop has no branch.  Geometry float64, inner
sample positions, values and sums float32, output float32.

One kernel thread per pixel of ``V`` views.  On the CPU a launch runs its
threads in one loop on one core, so :func:`integrate_poses` deals blocks of
detector rows to ``threads`` workers of :mod:`synxray.kernels.threads` as they
come free; a pixel reads only its own inputs and writes only itself, so the
result does not depend on the thread count or the order the blocks run.
"""

from __future__ import annotations

import threading

import numpy as np
import warp as wp

from synxray.kernels.joseph_numba import check_arguments
from synxray.kernels.threads import resolve_threads, run_parts

__all__ = ["integrate_poses", "default_threads"]

wp.set_module_options({"enable_backward": False})

#: Blocks of detector rows per CPU thread (pixels through the body cost far more than pixels through air).
PARTS_PER_THREAD = 16
#: Edge of the square pixel tiles the threads are numbered by (pixels).
TILE = 8
#: Fewest pixels in one CPU block (a CPU launch has a fixed cost).
MIN_PART_PIXELS = 4096

_BIG = 1.0e300


@wp.func
def slab_clip(uo: wp.float64, ud: wp.float64, lo: wp.float64, hi: wp.float64, t0: wp.float64, t1: wp.float64):
    # intersect [t0, t1] with lo <= uo + t ud <= hi along one axis
    r0 = t0
    r1 = t1
    if ud == wp.float64(0.0):
        if uo < lo or uo > hi:
            r1 = wp.float64(-1.0)
    else:
        ta = (lo - uo) / ud
        tb = (hi - uo) / ud
        r0 = wp.max(t0, wp.min(ta, tb))
        r1 = wp.min(t1, wp.max(ta, tb))
    return r0, r1


@wp.func
def chord(u: wp.vec3d, d: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d):
    t0, t1 = slab_clip(u[0], d[0], lo[0], hi[0], wp.float64(0.0), wp.float64(_BIG))
    t0, t1 = slab_clip(u[1], d[1], lo[1], hi[1], t0, t1)
    t0, t1 = slab_clip(u[2], d[2], lo[2], hi[2], t0, t1)
    return t0, t1


@wp.func
def bilinear(
    mu: wp.array(dtype=wp.float32),
    base: int,
    qb: float,
    qc: float,
    hb: float,
    hc: float,
    mb: int,
    mc: int,
    sb: int,
    sc: int,
    ob: int,
    oc: int,
):
    # slice value at voxel-centre coordinates (qb, qc); the edge value held beyond the end centres
    xb = wp.min(wp.max(qb, 0.0), hb)
    xc = wp.min(wp.max(qc, 0.0), hc)
    ib = wp.min(int(xb), mb)
    ic = wp.min(int(xc), mc)
    fb = xb - float(ib)
    fc = xc - float(ic)
    p = base + ib * sb + ic * sc
    v00 = mu[p]
    v01 = mu[p + oc]
    v10 = mu[p + ob]
    v11 = mu[p + ob + oc]
    lo = v00 + fc * (v01 - v00)
    hi = v10 + fc * (v11 - v10)
    return lo + fb * (hi - lo)


@wp.func
def bilinear_inside(
    mu: wp.array(dtype=wp.float32), base: int, qb: float, qc: float, sb: int, sc: int, ob: int, oc: int
):
    # bilinear where 0 <= q < n - 1 on both axes: no clamp binds, the same value bit for bit
    ib = int(qb)
    ic = int(qc)
    fb = qb - float(ib)
    fc = qc - float(ic)
    p = base + ib * sb + ic * sc
    v00 = mu[p]
    v01 = mu[p + oc]
    v10 = mu[p + ob]
    v11 = mu[p + ob + oc]
    lo = v00 + fc * (v01 - v00)
    hi = v10 + fc * (v11 - v10)
    return lo + fb * (hi - lo)


@wp.func
def inside_range(q0: wp.float64, e: wp.float64, hi: wp.float64, count: int):
    # offsets [s0, s1) within 0..count whose float32 position q0 + s e lies in [M, hi - M], M = 0.01 voxel
    # plus 1e-6 of the range (far above the float32 rounding of the position): no clamp of bilinear binds
    s0 = int(0)
    s1 = int(0)
    m = wp.float64(0.01) + wp.float64(1.0e-6) * (hi + wp.float64(count))
    lo_q = m
    hi_q = hi - m
    if hi >= wp.float64(1.0):
        if e == wp.float64(0.0):
            if q0 >= lo_q and q0 <= hi_q:
                s1 = count
        else:
            x = (lo_q - q0) / e
            y = (hi_q - q0) / e
            if e < wp.float64(0.0):
                z = x
                x = y
                y = z
            big = wp.float64(count) + wp.float64(1.0)
            s0 = int(wp.ceil(wp.clamp(x, wp.float64(-1.0), big)))
            s1 = int(wp.floor(wp.clamp(y, wp.float64(-1.0), big))) + 1
            s0 = wp.clamp(s0, 0, count)
            s1 = wp.min(wp.max(s1, s0), count)
    return s0, s1


@wp.func
def end_slab(
    mu: wp.array(dtype=wp.float32),
    k: int,
    ua: wp.float64,
    da: wp.float64,
    ub: wp.float64,
    db: wp.float64,
    uc: wp.float64,
    dc: wp.float64,
    t0: wp.float64,
    t1: wp.float64,
    sa: int,
    hb: float,
    hc: float,
    mb: int,
    mc: int,
    sb: int,
    sc: int,
    ob: int,
    oc: int,
):
    # the (possibly partial) segment of slab k: its length times the slice value at its midpoint
    fk = wp.float64(k)
    ta = (fk - ua) / da
    tb = (fk + wp.float64(1.0) - ua) / da
    s = wp.max(t0, wp.min(ta, tb))
    e = wp.min(t1, wp.max(ta, tb))
    res = wp.float64(0.0)
    if e > s:
        tm = wp.float64(0.5) * (s + e)
        qb = float(ub + tm * db - wp.float64(0.5))
        qc = float(uc + tm * dc - wp.float64(0.5))
        res = (e - s) * wp.float64(bilinear(mu, k * sa, qb, qc, hb, hc, mb, mc, sb, sc, ob, oc))
    return res


@wp.func
def joseph_ray(
    mu: wp.array(dtype=wp.float32),
    shape: wp.vec3i,
    strides: wp.vec3i,
    u: wp.vec3d,
    d: wp.vec3d,
    lo: wp.vec3d,
    hi: wp.vec3d,
):
    zero = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    full = wp.vec3d(wp.float64(shape[0]), wp.float64(shape[1]), wp.float64(shape[2]))
    t0, t1 = chord(u, d, zero, full)
    m0, m1 = chord(u, d, lo, hi)
    m0 = wp.max(m0, t0)
    m1 = wp.min(m1, t1)
    acc = wp.float64(0.0)
    if t1 > t0 and m1 > m0:
        # dominant axis a (ties: the lower axis), the others b < c
        a = int(0)
        b = int(1)
        c = int(2)
        x0 = wp.abs(d[0])
        x1 = wp.abs(d[1])
        x2 = wp.abs(d[2])
        if not (x0 >= x1 and x0 >= x2):
            if x1 >= x2:
                a = 1
                b = 0
            else:
                a = 2
                b = 0
                c = 1
        ua = u[a]
        da = d[a]
        ub = u[b]
        db = d[b]
        uc = u[c]
        dc = d[c]
        na = shape[a]
        nb = shape[b]
        nc = shape[c]
        sa = strides[a]
        sb = strides[b]
        sc = strides[c]
        ob = int(0)  # the upper neighbour's offset (0 for a single voxel: held value)
        if nb > 1:
            ob = sb
        oc = int(0)
        if nc > 1:
            oc = sc
        hb = float(nb - 1)
        hc = float(nc - 1)
        mb = wp.max(nb - 2, 0)
        mc = wp.max(nc - 2, 0)
        # slabs of the full chord (kf0..kf1) and those meeting the march box (km0..km1), inclusive
        y0 = ua + t0 * da
        y1 = ua + t1 * da
        kf0 = wp.clamp(int(wp.floor(wp.min(y0, y1))), 0, na - 1)
        kf1 = wp.min(wp.max(int(wp.ceil(wp.max(y0, y1))) - 1, kf0), na - 1)
        z0 = ua + m0 * da
        z1 = ua + m1 * da
        km0 = wp.min(wp.max(int(wp.floor(wp.min(z0, z1))), kf0), kf1)
        km1 = wp.min(wp.max(int(wp.ceil(wp.max(z0, z1))) - 1, km0), kf1)
        if km0 == kf0:
            acc += end_slab(mu, kf0, ua, da, ub, db, uc, dc, t0, t1, sa, hb, hc, mb, mc, sb, sc, ob, oc)
        if kf1 > kf0 and km1 == kf1:
            acc += end_slab(mu, kf1, ua, da, ub, db, uc, dc, t0, t1, sa, hb, hc, mb, mc, sb, sc, ob, oc)
        ka = wp.max(km0, kf0 + 1)
        kb = wp.min(km1, kf1 - 1) + 1
        if kb > ka:
            tk = (wp.float64(ka) + wp.float64(0.5) - ua) / da
            qb0 = float(ub + tk * db - wp.float64(0.5))
            qc0 = float(uc + tk * dc - wp.float64(0.5))
            eb = float(db / da)
            ec = float(dc / da)
            # slabs f0..f1-1 where no clamp binds take the unclamped sample (the same value)
            b0, b1 = inside_range(wp.float64(qb0), wp.float64(eb), wp.float64(hb), kb - ka)
            c0, c1 = inside_range(wp.float64(qc0), wp.float64(ec), wp.float64(hc), kb - ka)
            f0 = ka + wp.max(b0, c0)
            f1 = wp.max(ka + wp.min(b1, c1), f0)
            s = float(0.0)
            for k in range(ka, f0):
                fk = float(k - ka)
                s += bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
            for k in range(f0, f1):
                fk = float(k - ka)
                s += bilinear_inside(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, sb, sc, ob, oc)
            for k in range(f1, kb):
                fk = float(k - ka)
                s += bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
            acc += wp.float64(s) / wp.abs(da)
    return acc


@wp.kernel
def joseph_poses(
    mu: wp.array(dtype=wp.float32),
    shape: wp.vec3i,
    strides: wp.vec3i,
    inv_s: wp.vec3d,
    poses: wp.array2d(dtype=wp.vec3d),
    H: int,
    W: int,
    lo: wp.vec3d,
    hi: wp.vec3d,
    tile: int,
    first: int,
    out: wp.array(dtype=wp.float32),
):
    # one thread per pixel, numbered tile by tile (tile x tile pixels, row-major inside and between
    # tiles; the grid padded to whole tiles, padding threads return): on the CPU the threads of one
    # launch run in that order, so neighbouring rays in both detector directions follow each other
    q = first + wp.tid()
    ntc = (W + tile - 1) / tile
    tt = tile * tile
    per_view = ((H + tile - 1) / tile) * ntc * tt
    v = q / per_view
    rem = q - v * per_view
    t = rem / tt
    local = rem - t * tt
    r = (t / ntc) * tile + local / tile
    c = (t - (t / ntc) * ntc) * tile + local - (local / tile) * tile
    if r < H and c < W:
        rr = wp.float64(r)
        cc = wp.float64(c)
        o = poses[v, 0] + rr * poses[v, 1] + cc * poses[v, 2]
        e = poses[v, 3] + rr * poses[v, 4] + cc * poses[v, 5]
        d = e / wp.length(e)
        half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
        u = wp.cw_mul(o, inv_s) + half
        out[v * H * W + r * W + c] = wp.float32(joseph_ray(mu, shape, strides, u, wp.cw_mul(d, inv_s), lo, hi))


def default_threads() -> int:
    """CPU threads for a launch: ``$SYNXRAY_THREADS`` if set, else the cores this process may use."""
    return resolve_threads(None)


_LOADED = set()
_LOAD_LOCK = threading.Lock()


def _ensure_loaded(device):
    # compile/load the module once, before any worker launches it (a module must not load concurrently)
    key = str(device)
    if key in _LOADED:
        return
    with _LOAD_LOCK:
        if key not in _LOADED:
            wp.load_module(joseph_poses.module, device=device)
            _LOADED.add(key)


def _blocks(total, tile_pixels, threads):
    """Fixed blocks of whole tiles ``[(first, end), ...]`` of the padded thread grid for ``threads`` workers."""
    tiles = total // tile_pixels
    per = max(1, -(-MIN_PART_PIXELS // tile_pixels))
    count = max(1, min(threads * PARTS_PER_THREAD, -(-tiles // per)))
    edges = np.linspace(0, tiles, count + 1).astype(int)
    return [(int(a) * tile_pixels, int(b) * tile_pixels) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _run_balanced(parts, run, workers):
    """``run(a, b)`` for every part, taken in order by ``workers`` threads as each comes free."""
    todo = iter(parts)
    lock = threading.Lock()

    def worker(_p, _lo, _hi):
        while True:
            with lock:
                part = next(todo, None)
            if part is None:
                return
            run(*part)

    run_parts(worker, [(w, w + 1) for w in range(max(1, min(workers, len(parts))))])


def integrate_poses(mu, spacing, poses, detector_shape, box, out, threads=None, device=None) -> None:
    """Joseph line-integral images ``int mu ds`` of ``V`` views in one launch (per CPU block), rays from a pose table.

    Parameters
    ----------
    mu : warp.array, float32, (n, h, w), contiguous
        Attenuation per voxel (1/mm), axes (slice, row, column), as
        ``RayProjector`` keeps it; read through a flat view (no copy).
        Fewer than ``2**31`` voxels.
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    poses : warp.array of vec3d, (V, 6) or (V * 6,)
        Per view ``(o0, ob, oc, d0, db, dc)``, CT frame mm
        (:func:`synxray.carm.rays.pose_table`); ``wp.array(table,
        dtype=wp.vec3d)`` of a (V, 6, 3) table gives the (V, 6) form.
    detector_shape : (int, int)
        ``(H, W)`` pixels.
    box : (lo, hi)
        March box in voxel-edge space (:mod:`synxray.kernels.joseph_numba`).
    out : warp.array of float32, (V * H * W,)
        Written in place, ordered (view, row, column).
    threads : int, optional
        CPU threads (default :func:`default_threads`); ignored on CUDA.
    device : str, optional
        Warp device; default ``mu``'s.  ``poses`` and ``out`` must be on it.

    Raises
    ------
    ValueError
        For arrays of the wrong type, shape, device or layout.
    """
    device = wp.get_device(mu.device if device is None else device)
    if not isinstance(mu, wp.array) or mu.dtype != wp.float32 or mu.ndim != 3 or mu.size == 0:
        raise ValueError(
            f"mu must be a non-empty float32 Warp array (n, h, w), got {type(mu).__name__} "
            f"{getattr(mu, 'dtype', '')} {getattr(mu, 'shape', '')}"
        )
    if not mu.is_contiguous or mu.size >= 2**31:
        raise ValueError(f"mu must be a contiguous Warp array of fewer than 2**31 voxels, got shape {mu.shape}")
    sp, _, (H, W), lo, hi = check_arguments(spacing, None, detector_shape, box)
    if not isinstance(poses, wp.array) or poses.dtype != wp.vec3d or poses.size % 6 or poses.ndim > 2:
        raise ValueError("poses must be a Warp array of vec3d, (V, 6) or (V * 6,): wp.array(table, dtype=wp.vec3d)")
    V = poses.size // 6
    if poses.ndim == 1:
        poses = poses.reshape((V, 6))
    if not isinstance(out, wp.array) or out.dtype != wp.float32 or out.shape != (V * H * W,):
        raise ValueError(
            f"out must be a float32 Warp array ({V * H * W},), got {getattr(out, 'dtype', type(out).__name__)} "
            f"{getattr(out, 'shape', '')}"
        )
    for name, a in (("mu", mu), ("poses", poses), ("out", out)):
        if wp.get_device(a.device) != device:
            raise ValueError(f"{name} is on {a.device}, the launch is on {device}; make every array on one device")
    n = resolve_threads(threads)
    if V * H * W == 0:
        return
    _ensure_loaded(device)
    flat = mu.flatten()
    shape = wp.vec3i(*(int(x) for x in mu.shape))
    strides = wp.vec3i(int(mu.shape[1] * mu.shape[2]), int(mu.shape[2]), 1)
    inv_s = wp.vec3d(*(1.0 / float(s) for s in sp))
    wlo, whi = wp.vec3d(*(float(x) for x in lo)), wp.vec3d(*(float(x) for x in hi))

    def run(a, b):
        wp.launch(
            joseph_poses,
            dim=b - a,
            device=device,
            inputs=[flat, shape, strides, inv_s, poses, H, W, wlo, whi, TILE, int(a), out],
        )

    total = V * (-(-H // TILE) * TILE) * (-(-W // TILE) * TILE)  # the grid padded to whole tiles
    if device.is_cpu and n > 1:
        _run_balanced(_blocks(total, TILE * TILE, n), run, n)
    else:
        run(0, total)

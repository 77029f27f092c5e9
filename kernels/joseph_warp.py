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

Two kernels compute the same sums in the same order, so their images are
identical bit for bit (and identical to the Numba kernel's on the CPU):
``joseph_poses`` runs one thread per pixel (the CUDA path), numbered by small
square tiles so that neighbouring rays follow each other; ``joseph_tiles``
runs one thread per larger tile (the CPU path), which plans its rays into
scratch arrays and then visits the slabs in storage order by blocks, every ray
of the tile taking its samples from the block while it is in cache.  On the
CPU a launch runs its threads in one loop on one core, so
:func:`integrate_poses` deals fixed blocks of tiles to ``threads`` workers of
:mod:`synxray.kernels.threads` as they come free; a pixel reads only its own
inputs and writes only itself, so the result depends neither on the thread
count nor on the order the blocks run.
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
#: Edge of the square pixel tiles the per-pixel threads are numbered by (pixels).
TILE = 8
#: Edge of the square pixel tiles of the CPU storage-order kernel, one kernel thread each (pixels).
CPU_TILE = 16
#: Slabs per block of the storage-order walk.
KBLOCK = 16
#: Accepted visiting orders.
ORDERS = ("tiles", "rays")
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
def corners(mu: wp.array(dtype=wp.float32), p: int, fb: float, fc: float, ob: int, oc: int):
    # the bilinear blend of the four voxels from flat index p (offsets ob, oc along the slice's axes)
    v00 = mu[p]
    v01 = mu[p + oc]
    v10 = mu[p + ob]
    v11 = mu[p + ob + oc]
    lo = v00 + fc * (v01 - v00)
    hi = v10 + fc * (v11 - v10)
    return lo + fb * (hi - lo)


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
    return corners(mu, base + ib * sb + ic * sc, fb, fc, ob, oc)


@wp.func
def bilinear_inside(
    mu: wp.array(dtype=wp.float32), base: int, qb: float, qc: float, sb: int, sc: int, ob: int, oc: int
):
    # bilinear where 0 <= q < n - 1 on both axes: no clamp binds, the same value bit for bit
    ib = int(qb)
    ic = int(qc)
    fb = qb - float(ib)
    fc = qc - float(ic)
    return corners(mu, base + ib * sb + ic * sc, fb, fc, ob, oc)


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
def axis_params(shape: wp.vec3i, strides: wp.vec3i, a: int):
    # per dominant axis a: strides (a, b, c), upper-neighbour offsets (0 for a single voxel: the value
    # held), the largest centre coordinates and the largest lower stencil indices along b and c
    b = int(1)
    c = int(2)
    if a == 1:
        b = 0
    if a == 2:
        b = 0
        c = 1
    ob = int(0)
    if shape[b] > 1:
        ob = strides[b]
    oc = int(0)
    if shape[c] > 1:
        oc = strides[c]
    return (
        strides[a],
        strides[b],
        strides[c],
        ob,
        oc,
        float(shape[b] - 1),
        float(shape[c] - 1),
        wp.max(shape[b] - 2, 0),
        wp.max(shape[c] - 2, 0),
    )


@wp.func
def cell_exit(u: wp.float64, d: wp.float64, i: int, gb: wp.float64):
    # parameter where the ray leaves cell i of one axis (from the index: no accumulated rounding)
    if d > wp.float64(0.0):
        return (wp.float64(i + 1) * gb - u) / d
    if d < wp.float64(0.0):
        return (wp.float64(i) * gb - u) / d
    return wp.float64(1.0e300)


@wp.func
def occupied(u: wp.vec3d, d: wp.vec3d, m0: wp.float64, m1: wp.float64, grid: wp.array3d(dtype=wp.float32), gb: int):
    # [e0, e1] of [m0, m1]: from the entry of the first cell of the max-mu grid above 0 to the exit of the last
    # (e1 <= e0: none); joseph_numba._occupied
    g0 = grid.shape[0]
    g1 = grid.shape[1]
    g2 = grid.shape[2]
    fgb = wp.float64(gb)
    tm = m0 + wp.float64(1e-9) * (m1 - m0)
    i = wp.clamp(int(wp.floor((u[0] + tm * d[0]) / fgb)), 0, g0 - 1)
    j = wp.clamp(int(wp.floor((u[1] + tm * d[1]) / fgb)), 0, g1 - 1)
    k = wp.clamp(int(wp.floor((u[2] + tm * d[2]) / fgb)), 0, g2 - 1)
    si = int(1)
    if not d[0] > wp.float64(0.0):
        si = -1
    sj = int(1)
    if not d[1] > wp.float64(0.0):
        sj = -1
    sk = int(1)
    if not d[2] > wp.float64(0.0):
        sk = -1
    ti = cell_exit(u[0], d[0], i, fgb)
    tj = cell_exit(u[1], d[1], j, fgb)
    tk = cell_exit(u[2], d[2], k, fgb)
    e0 = m1
    e1 = m0
    t = m0
    for _step in range(g0 + g1 + g2 + 3):
        tn = wp.min(wp.min(ti, wp.min(tj, tk)), m1)
        if grid[i, j, k] > wp.float32(0.0):
            if e0 > e1:
                e0 = t
            e1 = tn
        if tn >= m1:
            break
        t = tn
        if ti <= tj and ti <= tk:
            i += si
            if i < 0 or i >= g0:
                break
            ti = cell_exit(u[0], d[0], i, fgb)
        elif tj <= tk:
            j += sj
            if j < 0 or j >= g1:
                break
            tj = cell_exit(u[1], d[1], j, fgb)
        else:
            k += sk
            if k < 0 or k >= g2:
                break
            tk = cell_exit(u[2], d[2], k, fgb)
    return e0, e1


@wp.func
def plan(
    mu: wp.array(dtype=wp.float32),
    shape: wp.vec3i,
    strides: wp.vec3i,
    u: wp.vec3d,
    d: wp.vec3d,
    lo: wp.vec3d,
    hi: wp.vec3d,
    grid: wp.array3d(dtype=wp.float32),
    gb: int,
):
    # one ray's plan: end-slab sum, axis a, inner slabs ka..kb-1, float32 start and step of (qb, qc),
    # 1/|u_d,a|, the inner slabs f0..f1-1 where no clamp binds, and the chord's first inner slab (where the
    # positions start)
    zero = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    full = wp.vec3d(wp.float64(shape[0]), wp.float64(shape[1]), wp.float64(shape[2]))
    t0, t1 = chord(u, d, zero, full)
    m0, m1 = chord(u, d, lo, hi)
    m0 = wp.max(m0, t0)
    m1 = wp.min(m1, t1)
    if gb > 0 and t1 > t0 and m1 > m0:
        m0, m1 = occupied(u, d, m0, m1, grid, gb)
    acc = wp.float64(0.0)
    a = int(0)
    ka = int(0)
    kb = int(0)
    qb0 = float(0.0)
    qc0 = float(0.0)
    eb = float(0.0)
    ec = float(0.0)
    w = wp.float64(0.0)
    f0 = int(0)
    f1 = int(0)
    first = int(0)
    if t1 > t0 and m1 > m0:
        # dominant axis a (ties: the lower axis), the others b < c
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
        sa, sb, sc, ob, oc, hb, hc, mb, mc = axis_params(shape, strides, a)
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
        first = kf0 + 1
        ka = wp.max(km0, first)
        kb = wp.max(wp.min(km1, kf1 - 1) + 1, ka)
        tk = (wp.float64(first) + wp.float64(0.5) - ua) / da
        qb0 = float(ub + tk * db - wp.float64(0.5))
        qc0 = float(uc + tk * dc - wp.float64(0.5))
        eb = float(db / da)
        ec = float(dc / da)
        w = wp.float64(1.0) / wp.abs(da)
        b0, b1 = inside_range(wp.float64(qb0), wp.float64(eb), wp.float64(hb), wp.max(kb - first, 0))
        c0, c1 = inside_range(wp.float64(qc0), wp.float64(ec), wp.float64(hc), wp.max(kb - first, 0))
        f0 = first + wp.max(b0, c0)
        f1 = wp.max(first + wp.min(b1, c1), f0)
    return acc, a, ka, kb, qb0, qc0, eb, ec, w, f0, f1, first


@wp.func
def march(
    mu: wp.array(dtype=wp.float32),
    k0: int,
    k1: int,
    first: int,
    f0: int,
    f1: int,
    qb0: float,
    qc0: float,
    eb: float,
    ec: float,
    s0: float,
    sa: int,
    sb: int,
    sc: int,
    ob: int,
    oc: int,
    hb: float,
    hc: float,
    mb: int,
    mc: int,
):
    # add the samples of slabs k0..k1-1 of a ray whose first inner slab is `first` to s0, in slab order:
    # clamped before f0 and from f1 on, unclamped in between
    lo = wp.min(wp.max(f0, k0), k1)
    hi = wp.min(wp.max(f1, lo), k1)
    s = s0
    for k in range(k0, lo):
        fk = float(k - first)
        s += bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
    for k in range(lo, hi):
        fk = float(k - first)
        s += bilinear_inside(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, sb, sc, ob, oc)
    for k in range(hi, k1):
        fk = float(k - first)
        s += bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
    return s


@wp.func
def pixel_ray(poses: wp.array2d(dtype=wp.vec3d), inv_s: wp.vec3d, v: int, r: int, c: int):
    # the ray of pixel (r, c) of view v in voxel-edge space: start and direction (voxels per mm)
    rr = wp.float64(r)
    cc = wp.float64(c)
    o = poses[v, 0] + rr * poses[v, 1] + cc * poses[v, 2]
    e = poses[v, 3] + rr * poses[v, 4] + cc * poses[v, 5]
    d = e / wp.length(e)
    half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
    return wp.cw_mul(o, inv_s) + half, wp.cw_mul(d, inv_s)


@wp.func
def joseph_ray(
    mu: wp.array(dtype=wp.float32),
    shape: wp.vec3i,
    strides: wp.vec3i,
    u: wp.vec3d,
    d: wp.vec3d,
    lo: wp.vec3d,
    hi: wp.vec3d,
    grid: wp.array3d(dtype=wp.float32),
    gb: int,
):
    acc, a, ka, kb, qb0, qc0, eb, ec, w, f0, f1, first = plan(mu, shape, strides, u, d, lo, hi, grid, gb)
    sa, sb, sc, ob, oc, hb, hc, mb, mc = axis_params(shape, strides, a)
    s = march(mu, ka, kb, first, f0, f1, qb0, qc0, eb, ec, float(0.0), sa, sb, sc, ob, oc, hb, hc, mb, mc)
    return acc + wp.float64(s) * w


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
    grid: wp.array3d(dtype=wp.float32),
    gb: int,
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
        u, d = pixel_ray(poses, inv_s, v, r, c)
        out[v * H * W + r * W + c] = wp.float32(joseph_ray(mu, shape, strides, u, d, lo, hi, grid, gb))


@wp.kernel
def joseph_tiles(
    mu: wp.array(dtype=wp.float32),
    shape: wp.vec3i,
    strides: wp.vec3i,
    inv_s: wp.vec3d,
    poses: wp.array2d(dtype=wp.vec3d),
    H: int,
    W: int,
    lo: wp.vec3d,
    hi: wp.vec3d,
    grid: wp.array3d(dtype=wp.float32),
    gb: int,
    tr: int,
    tc: int,
    kblock: int,
    first: int,
    axis: wp.array(dtype=int),
    fst: wp.array(dtype=int),
    ka: wp.array(dtype=int),
    kb: wp.array(dtype=int),
    f0: wp.array(dtype=int),
    f1: wp.array(dtype=int),
    qb: wp.array(dtype=wp.float32),
    qc: wp.array(dtype=wp.float32),
    eb: wp.array(dtype=wp.float32),
    ec: wp.array(dtype=wp.float32),
    sums: wp.array(dtype=wp.float32),
    ends: wp.array(dtype=wp.float64),
    weight: wp.array(dtype=wp.float64),
    out: wp.array(dtype=wp.float32),
):
    # one thread per tr x tc block of pixels (the CPU order): every ray of the tile planned into
    # its scratch slots, then the tile's slabs visited in storage order, kblock slabs at a time, each
    # ray adding its samples in the block (the sums of joseph_ray, bit for bit)
    t = first + wp.tid()
    ntc = (W + tc - 1) / tc
    per_view = ((H + tr - 1) / tr) * ntc
    v = t / per_view
    rem = t - v * per_view
    r0 = (rem / ntc) * tr
    c0 = (rem - (rem / ntc) * ntc) * tc
    n = tr * tc
    base = t * n
    big = shape[0] + shape[1] + shape[2]
    lo0 = big
    lo1 = big
    lo2 = big
    hi0 = int(0)
    hi1 = int(0)
    hi2 = int(0)
    for j in range(n):
        g = base + j
        r = r0 + j / tc
        c = c0 + j - (j / tc) * tc
        axis[g] = -1
        if r < H and c < W:
            u, d = pixel_ray(poses, inv_s, v, r, c)
            acc, a, k0, k1, qb0, qc0, eb0, ec0, w, g0, g1, k_first = plan(mu, shape, strides, u, d, lo, hi, grid, gb)
            ends[g] = acc
            weight[g] = w
            sums[g] = float(0.0)
            if k1 > k0:
                axis[g] = a
                ka[g] = k0
                kb[g] = k1
                f0[g] = g0
                f1[g] = g1
                fst[g] = k_first
                qb[g] = qb0
                qc[g] = qc0
                eb[g] = eb0
                ec[g] = ec0
                if a == 0:
                    lo0 = wp.min(lo0, k0)
                    hi0 = wp.max(hi0, k1)
                elif a == 1:
                    lo1 = wp.min(lo1, k0)
                    hi1 = wp.max(hi1, k1)
                else:
                    lo2 = wp.min(lo2, k0)
                    hi2 = wp.max(hi2, k1)
    for a in range(3):
        k_lo = lo0
        k_hi = hi0
        if a == 1:
            k_lo = lo1
            k_hi = hi1
        if a == 2:
            k_lo = lo2
            k_hi = hi2
        sa, sb, sc, ob, oc, hb, hc, mb, mc = axis_params(shape, strides, a)
        for blk in range((k_hi - k_lo + kblock - 1) / kblock):
            k0 = k_lo + blk * kblock
            for j in range(n):
                g = base + j
                if axis[g] == a:
                    s0 = wp.max(k0, ka[g])
                    s1 = wp.min(k0 + kblock, kb[g])
                    if s1 > s0:
                        sums[g] = march(
                            mu, s0, s1, fst[g], f0[g], f1[g], qb[g], qc[g], eb[g], ec[g], sums[g],
                            sa, sb, sc, ob, oc, hb, hc, mb, mc,
                        )  # fmt: skip
    for j in range(n):
        r = r0 + j / tc
        c = c0 + j - (j / tc) * tc
        if r < H and c < W:
            g = base + j
            out[v * H * W + r * W + c] = wp.float32(ends[g] + wp.float64(sums[g]) * weight[g])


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


def _blocks(total, unit, unit_pixels, threads):
    """Fixed blocks ``[(first, end), ...]`` of ``total`` kernel threads, cut at multiples of ``unit``
    (``unit_pixels`` pixels), for ``threads`` workers."""
    units = total // unit
    per = max(1, -(-MIN_PART_PIXELS // unit_pixels))
    count = max(1, min(threads * PARTS_PER_THREAD, -(-units // per)))
    edges = np.linspace(0, units, count + 1).astype(int)
    return [(int(a) * unit, int(b) * unit) for a, b in zip(edges[:-1], edges[1:]) if b > a]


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


def _check_arrays(mu, spacing, poses, detector_shape, box, out, device):
    """The validated arguments of :func:`integrate_poses`: ``(device, spacing, (H, W), lo, hi, poses (V, 6), V)``."""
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
    return device, sp, (H, W), lo, hi, poses, V


def integrate_poses(
    mu, spacing, poses, detector_shape, box, out, threads=None, device=None, order=None, tile=None, grid=None, block=0
) -> None:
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
    order : {"tiles", "rays"}, optional
        ``"tiles"`` (default on the CPU): one kernel thread per tile of
        pixels (``tile``), which plans its rays into scratch arrays
        and then visits the slabs in storage order by blocks of ``KBLOCK``, as
        :func:`synxray.kernels.joseph_numba.integrate_poses`; ``"rays"``
        (default on CUDA): one thread per pixel, numbered by ``TILE`` x
        ``TILE`` tiles.  The images are identical, bit for bit.
    tile : (int, int), optional
        ``"tiles"``: the tile ``(rows, columns)``, e.g.
        :func:`synxray.kernels.joseph_numba.tile_shape` of the first view (default square ``CPU_TILE``: the
        pose table stays on its device); any tile gives the same image.
    grid, block : warp.array3d float32, int
        The max-mu grid and its cell (voxels), as
        :func:`synxray.kernels.joseph_numba.integrate_poses`: each ray clipped to
        its cells above 0, the same image bit for bit.  None: the box only.

    Raises
    ------
    ValueError
        For arrays of the wrong type, shape, device or layout, or an unknown order.
    """
    device, sp, (H, W), lo, hi, poses, V = _check_arrays(mu, spacing, poses, detector_shape, box, out, device)
    if order is None:
        order = "tiles" if device.is_cpu else "rays"
    if order not in ORDERS:
        raise ValueError(f"unknown order {order!r}; choose one of {', '.join(ORDERS)}")
    n = resolve_threads(threads)
    if V * H * W == 0:
        return
    _ensure_loaded(device)
    flat = mu.flatten()
    shape = wp.vec3i(*(int(x) for x in mu.shape))
    strides = wp.vec3i(int(mu.shape[1] * mu.shape[2]), int(mu.shape[2]), 1)
    inv_s = wp.vec3d(*(1.0 / float(s) for s in sp))
    wlo, whi = wp.vec3d(*(float(x) for x in lo)), wp.vec3d(*(float(x) for x in hi))

    if grid is None or int(block) <= 0:
        grid, gb = wp.zeros((1, 1, 1), dtype=wp.float32, device=device), 0
    else:
        gb = int(block)
        want = tuple(-(-int(s) // gb) for s in mu.shape)
        if not isinstance(grid, wp.array) or grid.dtype != wp.float32 or tuple(grid.shape) != want:
            raise ValueError(f"grid must be a float32 Warp array of shape ceil(mu.shape / block) = {want}")
    common = [flat, shape, strides, inv_s, poses, H, W, wlo, whi, grid, gb]
    if order == "tiles":
        if tile is None:  # the caller holds the host pose table (RayProjector passes tile_shape's pick)
            tile = (CPU_TILE, CPU_TILE)
        tr, tc = (int(x) for x in tile)
        count = V * -(-H // tr) * -(-W // tc)
        scratch = [wp.empty(count * tr * tc, dtype=dt, device=device) for dt in (int,) * 6 + (wp.float32,) * 5]
        scratch += [wp.empty(count * tr * tc, dtype=wp.float64, device=device) for _ in range(2)]

        def run(a, b):
            wp.launch(joseph_tiles, dim=b - a, device=device, inputs=[*common, tr, tc, KBLOCK, int(a), *scratch, out])

        unit, unit_pixels = 1, tr * tc
    else:
        T = TILE
        count = V * (-(-H // T) * T) * (-(-W // T) * T)  # the grid padded to whole tiles

        def run(a, b):
            wp.launch(joseph_poses, dim=b - a, device=device, inputs=[*common, T, int(a), out])

        unit = unit_pixels = T * T
    if device.is_cpu and n > 1:
        _run_balanced(_blocks(count, unit, unit_pixels, n), run, n)
    else:
        run(0, count)

"""Numba Joseph-style ray kernel: the attenuation line integral, one bilinear sample per slice.

The rule below is the specification of this module and of
:mod:`synxray.kernels.joseph_warp`; both implement it with the same arithmetic,
and on the CPU their images agree bit for bit:

Frame
    CT frame mm; the voxel-edge space of :mod:`synxray.kernels.ray_warp`: ``u =
    x / spacing + 0.5``, voxel ``[i, j, k]`` fills ``[i, i+1) x [j, j+1) x [k,
    k+1)``, the volume box is ``[0, n] x [0, h] x [0, w]`` and ``mu`` is 0
    outside it.  Rays from a pose table ``(o0, ob, oc, d0, db, dc)`` per view
    (:func:`synxray.carm.rays.pose_table`): the ray through the pixel centre
    ``(r, c)`` starts at ``o0 + r ob + c oc`` with direction ``d0 + r db + c
    dc`` (normalised here); only ``t >= 0`` counts.
Dominant axis
    ``a``: the axis with the largest ``|u_d|`` (the direction in voxels per
    mm; ties go to the lower axis).  The other two axes are ``b < c``.
Slabs
    The ray's chord ``[t0, t1]`` through the volume box is cut by the planes
    ``u_a = k`` into slab segments, slab ``k`` holding slice ``k``.  Within slab
    ``k`` the integrand is slice ``k`` interpolated bilinearly over ``(b, c)``
    between voxel centres, the edge value held in the outer half voxel (the
    trilinear field of :mod:`synxray.kernels.ray_warp` restricted to the
    slice's centre plane).  Each segment contributes its length times that value
    at the segment's midpoint.  An inner slab's segment is the full slab: its
    midpoint lies on the slice's centre plane ``u_a = k + 1/2`` and its length is
    ``1 / |u_d,a|`` = ``spacing_a / |cos|`` mm.  The first and last slab of the
    chord may be cut by a side face of the box (or by the ray's start at ``t =
    0``); their partial segments keep the same rule, so a constant volume
    integrates to ``mu`` times the chord length.
March box
    ``box = (lo, hi)`` (voxel-edge space, as ``RayProjector.box``): only the
    slabs whose part of the chord meets the box are visited; the sample
    positions and weights stay those of the full volume box (as the trilinear
    kernel's).  With a box outside of which the trilinear field is 0
    (:func:`synxray.kernels.ray_warp.support_box` with ``"trilinear"``) the
    result equals the full-box result; a smaller box (a clip) may count one
    slab beyond it at each face crossed.
Empty-space grid
    With the max-mu grid of :func:`synxray.kernels.ray_warp.skip_grid`
    (cells of ``block`` voxels and a one-voxel apron), each ray's part of the
    march box is cut further to the span from the entry of its first cell
    above 0 to the exit of its last: a sample outside it reads only zeros, so
    the image is the same, bit for bit.
Arithmetic
    Geometry (ray, chord, slab ranges, end segments) in float64; the inner
    slabs' sample positions are float32 (start at the chord's first inner slab,
    whatever the box or grid clip, plus a float32 step per slab), their bilinear values and their sum float32, the
    sum times the slab length in float64; the output is float32.  The inner
    loops have no branch: the slab range is clipped before they start, and
    split in three, the middle part being the slabs where the position lies a
    margin inside the interpolated range on both axes, which take the sample
    without its clamps (the same value, bit for bit: only fewer
    instructions).

Work is parallel (``prange``, one task per tile of pixels, dynamic
schedule) and, by default, slice-ordered: a tile's rays are planned first
(dominant axis, slab range, float32 start and step), then its slabs are
visited in storage order by blocks, so each block of slices is read while it
sits in cache and serves every ray of the tile.  A ray reads only its own
inputs and writes its own pixel, and its samples are added in slab order in
either visiting order, so the result depends neither on the thread count nor
on the order.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from synxray.kernels.ray_numba import _plane  # where a ray leaves a grid cell (the trilinear walk's rule)

__all__ = ["integrate_poses", "default_threads"]

#: Edge of the square pixel tiles (one tile per task of the dynamic schedule) where the ray runs along the
#: volume's contiguous axis; otherwise :func:`tile_shape` stretches the tile along the detector axis that
#: the contiguous axis follows, same pixel count.
TILE = 16
#: The stretched tile, (short, long) pixels: a tile's samples in one slice then lie on a few long runs of
#: each storage row, which the hardware prefetcher streams (1.3x faster on the chest CT's AP views).
LONG_TILE = (4, 64)
#: Slabs per block of the storage-order walk (a tile's rays read a block of slabs while it is in cache).
KBLOCK = 16
#: Accepted visiting orders: ``"tiles"`` (storage order per tile, default) and ``"rays"`` (pixel order).
ORDERS = ("tiles", "rays")


@nb.njit(inline="always", nogil=True, cache=True)
def _slab(uo, ud, lo, hi, t0, t1):
    # intersect [t0, t1] with lo <= uo + t ud <= hi along one axis
    if ud == 0.0:
        if uo < lo or uo > hi:
            return t0, -1.0
        return t0, t1
    ta = (lo - uo) / ud
    tb = (hi - uo) / ud
    return max(t0, min(ta, tb)), min(t1, max(ta, tb))


@nb.njit(inline="always", nogil=True, cache=True)
def _chord(u0, u1, u2, d0, d1, d2, lo0, lo1, lo2, hi0, hi1, hi2):
    t0, t1 = _slab(u0, d0, lo0, hi0, 0.0, np.inf)
    t0, t1 = _slab(u1, d1, lo1, hi1, t0, t1)
    return _slab(u2, d2, lo2, hi2, t0, t1)


@nb.njit(inline="always", nogil=True, cache=True)
def _bilinear(mu, base, qb, qc, hb, hc, mb, mc, sb, sc, ob, oc):
    # slice value at voxel-centre coordinates (qb, qc), float32; the edge value held beyond the end centres
    qb = min(max(qb, np.float32(0.0)), hb)
    qc = min(max(qc, np.float32(0.0)), hc)
    ib = min(int(qb), mb)
    ic = min(int(qc), mc)
    fb = qb - np.float32(ib)
    fc = qc - np.float32(ic)
    p = np.uint64(base + ib * sb + ic * sc)  # unsigned: no negative-index wraparound test per load
    v00 = mu[p]
    v01 = mu[p + np.uint64(oc)]
    v10 = mu[p + np.uint64(ob)]
    v11 = mu[p + np.uint64(ob + oc)]
    lo = v00 + fc * (v01 - v00)
    hi = v10 + fc * (v11 - v10)
    return lo + fb * (hi - lo)


@nb.njit(inline="always", nogil=True, cache=True)
def _bilinear_inside(mu, base, qb, qc, sb, sc, ob, oc):
    # _bilinear where 0 <= q < n - 1 on both axes (no clamp binds there: the same value, bit for bit)
    ib = int(qb)
    ic = int(qc)
    fb = qb - np.float32(ib)
    fc = qc - np.float32(ic)
    p = np.uint64(base + ib * sb + ic * sc)
    v00 = mu[p]
    v01 = mu[p + np.uint64(oc)]
    v10 = mu[p + np.uint64(ob)]
    v11 = mu[p + np.uint64(ob + oc)]
    lo = v00 + fc * (v01 - v00)
    hi = v10 + fc * (v11 - v10)
    return lo + fb * (hi - lo)


@nb.njit(inline="always", nogil=True, cache=True)
def _inside(q0, e, hi, count):
    # offsets [s0, s1) within 0..count whose float32 position q0 + s e lies in [M, hi - M], M = 0.01 voxel
    # plus 1e-6 of the range (far above the float32 rounding of the position): no clamp of _bilinear binds
    if hi < 1.0:
        return 0, 0
    m = 0.01 + 1e-6 * (hi + count)
    lo_q = m
    hi_q = hi - m
    if e == 0.0:
        if lo_q <= q0 <= hi_q:
            return 0, count
        return 0, 0
    x = (lo_q - q0) / e
    y = (hi_q - q0) / e
    if e < 0.0:
        x, y = y, x
    s0 = int(math.ceil(min(max(x, -1.0), count + 1.0)))
    s1 = int(math.floor(min(max(y, -1.0), count + 1.0))) + 1
    s0 = min(max(s0, 0), count)
    return s0, min(max(s1, s0), count)


@nb.njit(inline="always", nogil=True, cache=True)
def _march(mu, k0, k1, first, f0, f1, qb0, qc0, eb, ec, s, sa, sb, sc, ob, oc, hb, hc, mb, mc):
    # add the samples of slabs k0..k1-1 of a ray whose first inner slab is `first` to s, in slab order:
    # clamped before f0 and from f1 on, unclamped in between
    a = min(max(f0, k0), k1)
    b = min(max(f1, a), k1)
    for k in range(k0, a):
        fk = np.float32(k - first)
        s += _bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
    for k in range(a, b):
        fk = np.float32(k - first)
        s += _bilinear_inside(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, sb, sc, ob, oc)
    for k in range(b, k1):
        fk = np.float32(k - first)
        s += _bilinear(mu, k * sa, qb0 + fk * eb, qc0 + fk * ec, hb, hc, mb, mc, sb, sc, ob, oc)
    return s


@nb.njit(inline="always", nogil=True, cache=True)
def _end(mu, k, ua, da, ub, db, uc, dc, t0, t1, sa, hb, hc, mb, mc, sb, sc, ob, oc):
    # contribution of the (possibly partial) segment of slab k: length times the value at its midpoint
    ta = (k - ua) / da
    tb = (k + 1.0 - ua) / da
    s = max(t0, min(ta, tb))
    e = min(t1, max(ta, tb))
    if not e > s:
        return 0.0
    tm = 0.5 * (s + e)
    qb = np.float32(ub + tm * db - 0.5)
    qc = np.float32(uc + tm * dc - 0.5)
    return (e - s) * np.float64(_bilinear(mu, k * sa, qb, qc, hb, hc, mb, mc, sb, sc, ob, oc))


@nb.njit(inline="always", nogil=True, cache=True)
def _axes(shape, strides, a):
    # per dominant axis a: strides (a, b, c), upper-neighbour offsets (0 for a single voxel: the value
    # held), the largest centre coordinates and the largest lower stencil indices along b and c
    b = 1 if a == 0 else 0
    c = 1 if a == 2 else 2
    nb_, nc = shape[b], shape[c]
    ob = strides[b] if nb_ > 1 else 0
    oc = strides[c] if nc > 1 else 0
    return (
        strides[a],
        strides[b],
        strides[c],
        ob,
        oc,
        np.float32(nb_ - 1),
        np.float32(nc - 1),
        max(nb_ - 2, 0),
        max(nc - 2, 0),
    )


@nb.njit(inline="always", nogil=True, cache=True)
def _occupied(u0, u1, u2, d0, d1, d2, m0, m1, grid, gb):
    """The part ``[e0, e1]`` of ``[m0, m1]`` from the entry of the first cell of the max-mu grid whose value is
    > 0 to the exit of the last one (``e1 <= e0``: none).  A sample outside it lies in a zero cell and reads
    only zeros (the grid's one-voxel apron, :func:`synxray.kernels.ray_warp.skip_grid`)."""
    g0, g1, g2 = grid.shape
    fgb = float(gb)
    tm = m0 + 1e-9 * (m1 - m0)  # the cell the ray is in just after m0 (m0 may lie on a cell plane)
    i = min(max(int(math.floor((u0 + tm * d0) / fgb)), 0), g0 - 1)
    j = min(max(int(math.floor((u1 + tm * d1) / fgb)), 0), g1 - 1)
    k = min(max(int(math.floor((u2 + tm * d2) / fgb)), 0), g2 - 1)
    si, sj, sk = (1 if d0 > 0 else -1), (1 if d1 > 0 else -1), (1 if d2 > 0 else -1)
    ti, tj, tk = _plane(u0, d0, i, fgb), _plane(u1, d1, j, fgb), _plane(u2, d2, k, fgb)
    e0, e1 = m1, m0
    t = m0
    for _ in range(g0 + g1 + g2 + 3):
        tn = min(ti, min(tj, tk), m1)
        if grid[i, j, k] > 0.0:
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
            ti = _plane(u0, d0, i, fgb)
        elif tj <= tk:
            j += sj
            if j < 0 or j >= g1:
                break
            tj = _plane(u1, d1, j, fgb)
        else:
            k += sk
            if k < 0 or k >= g2:
                break
            tk = _plane(u2, d2, k, fgb)
    return e0, e1


@nb.njit(inline="always", nogil=True, cache=True)
def _setup(mu, shape, strides, inv_s, poses, v, rr, cc, lo, hi, grid, gb):
    """One ray's plan: (end-slab sum, axis a, inner slabs ka..kb-1, float32 start and step of (qb, qc),
    1/|u_d,a|, the inner slabs f0..f1-1 where no clamp binds)."""
    f0 = np.float32(0.0)
    e0 = poses[v, 3, 0] + rr * poses[v, 4, 0] + cc * poses[v, 5, 0]
    e1 = poses[v, 3, 1] + rr * poses[v, 4, 1] + cc * poses[v, 5, 1]
    e2 = poses[v, 3, 2] + rr * poses[v, 4, 2] + cc * poses[v, 5, 2]
    nrm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    u0 = (poses[v, 0, 0] + rr * poses[v, 1, 0] + cc * poses[v, 2, 0]) * inv_s[0] + 0.5
    u1 = (poses[v, 0, 1] + rr * poses[v, 1, 1] + cc * poses[v, 2, 1]) * inv_s[1] + 0.5
    u2 = (poses[v, 0, 2] + rr * poses[v, 1, 2] + cc * poses[v, 2, 2]) * inv_s[2] + 0.5
    d0 = e0 / nrm * inv_s[0]
    d1 = e1 / nrm * inv_s[1]
    d2 = e2 / nrm * inv_s[2]
    t0, t1 = _chord(u0, u1, u2, d0, d1, d2, 0.0, 0.0, 0.0, float(shape[0]), float(shape[1]), float(shape[2]))
    m0, m1 = _chord(u0, u1, u2, d0, d1, d2, lo[0], lo[1], lo[2], hi[0], hi[1], hi[2])
    m0 = max(m0, t0)
    m1 = min(m1, t1)
    if gb > 0 and t1 > t0 and m1 > m0:
        m0, m1 = _occupied(u0, u1, u2, d0, d1, d2, m0, m1, grid, gb)
    if not (t1 > t0 and m1 > m0):
        return 0.0, 0, 0, 0, f0, f0, f0, f0, 0.0, 0, 0, 0
    # dominant axis a (ties: the lower axis), the others b < c
    if abs(d0) >= abs(d1) and abs(d0) >= abs(d2):
        a = 0
        ua, da, ub, db, uc, dc = u0, d0, u1, d1, u2, d2
    elif abs(d1) >= abs(d2):
        a = 1
        ua, da, ub, db, uc, dc = u1, d1, u0, d0, u2, d2
    else:
        a = 2
        ua, da, ub, db, uc, dc = u2, d2, u0, d0, u1, d1
    na = shape[a]
    sa, sb, sc, ob, oc, hb, hc, mb, mc = _axes(shape, strides, a)
    # slabs of the full chord (kf0..kf1) and those meeting the march box (km0..km1), inclusive
    x0, x1 = ua + t0 * da, ua + t1 * da
    kf0 = min(max(int(math.floor(min(x0, x1))), 0), na - 1)
    kf1 = min(max(int(math.ceil(max(x0, x1))) - 1, kf0), na - 1)
    y0, y1 = ua + m0 * da, ua + m1 * da
    km0 = min(max(int(math.floor(min(y0, y1))), kf0), kf1)
    km1 = min(max(int(math.ceil(max(y0, y1))) - 1, km0), kf1)
    acc = 0.0
    if km0 == kf0:
        acc += _end(mu, kf0, ua, da, ub, db, uc, dc, t0, t1, sa, hb, hc, mb, mc, sb, sc, ob, oc)
    if kf1 > kf0 and km1 == kf1:
        acc += _end(mu, kf1, ua, da, ub, db, uc, dc, t0, t1, sa, hb, hc, mb, mc, sb, sc, ob, oc)
    # positions start at the chord's first inner slab whatever the clip, so that a clip changes which samples
    # are taken, never their float32 values
    first = kf0 + 1
    ka = max(km0, first)
    kb = max(min(km1, kf1 - 1) + 1, ka)
    tk = (first + 0.5 - ua) / da
    qb0 = np.float32(ub + tk * db - 0.5)
    qc0 = np.float32(uc + tk * dc - 0.5)
    eb = np.float32(db / da)
    ec = np.float32(dc / da)
    b0, b1 = _inside(np.float64(qb0), np.float64(eb), np.float64(hb), max(kb - first, 0))
    c0, c1 = _inside(np.float64(qc0), np.float64(ec), np.float64(hc), max(kb - first, 0))
    f0 = first + max(b0, c0)
    f1 = max(first + min(b1, c1), f0)
    return acc, a, ka, kb, qb0, qc0, eb, ec, 1.0 / abs(da), f0, f1, first


@nb.njit(inline="always", nogil=True, cache=True)
def _ray(mu, shape, strides, inv_s, poses, v, rr, cc, lo, hi, grid, gb):
    # one ray in pixel order (the reference order of the tiled kernel: the same sums, bit for bit)
    acc, a, ka, kb, qb0, qc0, eb, ec, w, f0, f1, first = _setup(
        mu, shape, strides, inv_s, poses, v, rr, cc, lo, hi, grid, gb
    )
    sa, sb, sc, ob, oc, hb, hc, mb, mc = _axes(shape, strides, a)
    s = _march(mu, ka, kb, first, f0, f1, qb0, qc0, eb, ec, np.float32(0.0), sa, sb, sc, ob, oc, hb, hc, mb, mc)
    return acc + np.float64(s) * w


@nb.njit(parallel=True, nogil=True, cache=True)
def _integrate_rays(mu, shape, strides, inv_s, poses, H, W, lo, hi, grid, gb, out):
    for row in nb.prange(poses.shape[0] * H):
        v = row // H
        r = row - v * H
        for c in range(W):
            out[row * W + c] = np.float32(
                _ray(mu, shape, strides, inv_s, poses, v, float(r), float(c), lo, hi, grid, gb)
            )


@nb.njit(parallel=True, nogil=True, cache=True)
def _integrate_tiles(mu, shape, strides, inv_s, poses, H, W, lo, hi, grid, gb, out, tr, tc, kblock):
    # one tr x tc block of pixels per iteration: every ray planned first, then the tile's slabs
    # visited in storage order, kblock slabs at a time, each ray taking its samples in that block
    ntr = (H + tr - 1) // tr
    ntc = (W + tc - 1) // tc
    per_view = ntr * ntc
    for t in nb.prange(poses.shape[0] * per_view):
        v = t // per_view
        r0 = (t - v * per_view) // ntc * tr
        c0 = (t - v * per_view - (r0 // tr) * ntc) * tc
        tw = min(tc, W - c0)
        n = min(tr, H - r0) * tw
        axis = np.empty(n, np.int64)
        ka = np.empty(n, np.int64)
        kb = np.empty(n, np.int64)
        qb = np.empty(n, np.float32)
        qc = np.empty(n, np.float32)
        eb = np.empty(n, np.float32)
        ec = np.empty(n, np.float32)
        ends = np.empty(n)
        weight = np.empty(n)
        sums = np.zeros(n, np.float32)
        f0 = np.empty(n, np.int64)
        f1 = np.empty(n, np.int64)
        first = np.empty(n, np.int64)
        for j in range(n):
            rr = float(r0 + j // tw)
            cc = float(c0 + j % tw)
            ends[j], axis[j], ka[j], kb[j], qb[j], qc[j], eb[j], ec[j], weight[j], f0[j], f1[j], first[j] = _setup(
                mu, shape, strides, inv_s, poses, v, rr, cc, lo, hi, grid, gb
            )
        members = np.empty(n, np.int64)
        for a in range(3):
            m = 0
            k_lo = shape[a]
            k_hi = 0
            for j in range(n):
                if axis[j] == a and kb[j] > ka[j]:
                    members[m] = j
                    m += 1
                    k_lo = min(k_lo, ka[j])
                    k_hi = max(k_hi, kb[j])
            sa, sb, sc, ob, oc, hb, hc, mb, mc = _axes(shape, strides, a)
            for k0 in range(k_lo, k_hi, kblock):
                for i in range(m):
                    j = members[i]
                    sums[j] = _march(
                        mu, max(k0, ka[j]), min(k0 + kblock, kb[j]), first[j], f0[j], f1[j], qb[j], qc[j], eb[j], ec[j],
                        sums[j], sa, sb, sc, ob, oc, hb, hc, mb, mc,
                    )  # fmt: skip
        base = v * H * W + r0 * W + c0
        for j in range(n):
            out[base + (j // tw) * W + j % tw] = np.float32(ends[j] + np.float64(sums[j]) * weight[j])


def tile_shape(pose, shape, spacing, detector_shape) -> tuple[int, int]:
    """Pixel tile ``(rows, columns)`` of the storage-order walk for one view's pose row ``(o0, ob, oc, d0, db, dc)``.

    Where the central ray runs along the volume's contiguous axis 2, a square :data:`TILE`; otherwise
    :data:`LONG_TILE`, long along the detector axis whose step moves the sample most along axis 2 (at the
    volume's centre).  Only the visiting order changes: every ray's sum is the same, bit for bit.
    """
    pose = np.asarray(pose, dtype=np.float64).reshape(6, 3)
    inv = 1.0 / np.asarray(spacing, dtype=np.float64)
    H, W = (int(x) for x in detector_shape)
    centre = (
        np.asarray(shape, dtype=np.float64) * np.asarray(spacing, dtype=np.float64) / 2.0
        - np.asarray(spacing, dtype=np.float64) / 2.0
    )

    def at(r, c):
        o = pose[0] + r * pose[1] + c * pose[2]
        d = pose[3] + r * pose[4] + c * pose[5]
        d = d / max(np.linalg.norm(d), 1e-300)
        return o + float(np.dot(centre - o, d)) * d, d

    rm, cm = (H - 1) / 2.0, (W - 1) / 2.0
    p, d = at(rm, cm)
    if int(np.argmax(np.abs(d * inv))) == 2:
        return TILE, TILE
    dr = abs(at(rm + 1.0, cm)[0][2] - p[2])
    dcol = abs(at(rm, cm + 1.0)[0][2] - p[2])
    short, long_ = LONG_TILE
    return (short, long_) if dcol >= dr else (long_, short)


def default_threads() -> int:
    """CPU threads for a call: ``SYNXRAY_THREADS`` if set, else the cores this process may use (Numba's at most)."""
    from synxray.kernels.threads import resolve_threads

    return min(resolve_threads(None), nb.config.NUMBA_NUM_THREADS)


def check_arguments(spacing, poses, detector_shape, box):
    """Validate the common arguments; returns ``(spacing, poses, (H, W), lo, hi)`` as float64 NumPy values.

    Raises
    ------
    ValueError
        For a spacing that is not three positive finite numbers, a pose table
        that is not (V, 6, 3), a detector shape that is not two integers >= 0,
        or a box that is not two triples.
    """
    sp = np.asarray(spacing, dtype=np.float64)
    if sp.shape != (3,) or not np.isfinite(sp).all() or (sp <= 0).any():
        raise ValueError(f"spacing must be three positive finite numbers (mm per voxel), got {spacing!r}")
    if poses is not None:
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (6, 3):
            raise ValueError(f"poses must be (V, 6, 3) float64 (o0, ob, oc, d0, db, dc per view), got {poses.shape}")
    H, W = (int(x) for x in detector_shape)
    if H < 0 or W < 0:
        raise ValueError(f"detector_shape must be two integers >= 0, got {detector_shape!r}")
    lo, hi = (np.asarray(x, dtype=np.float64).reshape(3) for x in box)
    return sp, poses, (H, W), lo, hi


def _grid_argument(grid, block, shape):
    """``(grid, block)`` for the kernels: the checked max-mu grid, or a 1-cell dummy and 0 (no grid)."""
    if grid is None or int(block) <= 0:
        return np.zeros((1, 1, 1), np.float32), 0
    grid, gb = np.ascontiguousarray(grid, dtype=np.float32), int(block)
    want = tuple(-(-int(s) // gb) for s in shape)
    if grid.shape != want:
        raise ValueError(f"grid must be ceil(mu.shape / block) = {want}, got {grid.shape}")
    return grid, gb


def integrate_poses(
    mu, spacing, poses, detector_shape, box, out, threads=None, order="tiles", tile=None, grid=None, block=0
) -> None:
    """Joseph line-integral images ``int mu ds`` of ``V`` views, rays made per pixel from a pose table.

    Parameters
    ----------
    mu : ndarray, float32, (n, h, w), C-contiguous
        Attenuation per voxel (1/mm), axes (slice, row, column); read in place.
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    poses : ndarray, float64, (V, 6, 3)
        Per view ``(o0, ob, oc, d0, db, dc)``, CT frame mm
        (:func:`synxray.carm.rays.pose_table`).
    detector_shape : (int, int)
        ``(H, W)`` pixels; pixel ``(r, c)`` is the ray through continuous pixel ``(r, c)``.
    box : (lo, hi)
        March box in voxel-edge space (module docstring); ``((0, 0, 0), mu.shape)`` if unknown.
    out : ndarray, float32, (V * H * W,)
        Written in place, ordered (view, row, column): dimensionless line integrals.
    threads : int, optional
        CPU threads (default :func:`default_threads`; at most ``NUMBA_NUM_THREADS``).
    order : {"tiles", "rays"}
        ``"tiles"``: tiles of ``tile`` pixels, one per task; in a
        tile every ray is planned, then the slabs are visited in storage order
        by blocks of ``KBLOCK`` (per dominant axis), each ray adding its samples
        in the block.  ``"rays"``: one detector row per task, each ray from start
        to end.  Both add each ray's samples in the same order: the images are
        identical, bit for bit.
    tile : (int, int), optional
        ``"tiles"``: the tile ``(rows, columns)``; default :func:`tile_shape` of
        the first view (any tile gives the same image).
    grid, block : ndarray float32 (G0, G1, G2), int
        The max-mu grid of ``mu`` in cells of ``block`` voxels
        (:func:`synxray.kernels.ray_warp.skip_grid`); each ray's slabs are then
        clipped to the span from its first to its last cell above 0 (the
        samples cut off read only zeros: the same image, bit for bit).  None
        (default): the march box only.

    Raises
    ------
    ValueError
        For arrays of the wrong type, shape or layout, or an unknown order.
    """
    if not isinstance(mu, np.ndarray) or mu.ndim != 3 or mu.dtype != np.float32 or mu.size == 0:
        raise ValueError(
            f"mu must be a non-empty float32 NumPy array (n, h, w), got "
            f"{type(mu).__name__} {getattr(mu, 'dtype', '')} {getattr(mu, 'shape', '')}"
        )
    if not mu.flags.c_contiguous:
        raise ValueError("mu must be C-contiguous; pass np.ascontiguousarray(mu)")
    sp, poses, (H, W), lo, hi = check_arguments(spacing, poses, detector_shape, box)
    if (
        not isinstance(out, np.ndarray)
        or out.dtype != np.float32
        or out.shape != (len(poses) * H * W,)
        or not out.flags.c_contiguous
    ):
        raise ValueError(
            f"out must be a contiguous float32 NumPy array ({len(poses) * H * W},), got "
            f"{getattr(out, 'dtype', type(out).__name__)} {getattr(out, 'shape', '')}"
        )
    if order not in ORDERS:
        raise ValueError(f"unknown order {order!r}; choose one of {', '.join(ORDERS)}")
    n = default_threads() if threads is None else min(max(1, int(threads)), nb.config.NUMBA_NUM_THREADS)
    if len(out) == 0:
        return
    shape = np.array(mu.shape, dtype=np.int64)
    strides = np.array([mu.shape[1] * mu.shape[2], mu.shape[2], 1], dtype=np.int64)
    grid, gb = _grid_argument(grid, block, mu.shape)
    before = nb.get_num_threads()
    nb.set_num_threads(n)  # thread-local in Numba: other Python threads keep theirs
    try:
        with nb.parallel_chunksize(1):
            args = (mu.reshape(-1), shape, strides, 1.0 / sp, poses, H, W, lo, hi, grid, gb, out)
            if order == "tiles":
                tr, tc = tile_shape(poses[0], mu.shape, sp, (H, W)) if tile is None else tile
                _integrate_tiles(*args, int(tr), int(tc), KBLOCK)
            else:
                _integrate_rays(*args)
    finally:
        nb.set_num_threads(before)

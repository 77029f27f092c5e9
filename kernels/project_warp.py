"""Warp kernels: voxel binning into (S, D) and the intensity pass (SPEC 2, 4).

Coordinates are exact int64 fixed point (see :mod:`synxray.parallel.rotation`),
stepped incrementally along a line of voxels, so no (N, 4) coordinate array
exists anywhere.

On the CPU (:func:`accumulate_cpu`) the default nearest mode bins line by
line (:func:`accumulate_rows`): with ``M = Rx(tx) Ry(ty)`` the
detector row ``x' = x cos(ty) + z sin(ty)`` does not depend on the column
index, so each line ``vol[i, j, :]`` falls in one detector row; its column
advances by a fixed-point step per voxel, the running sum stays in a register
and is written once per column bin (its count is the run's length), and the
voxels whose column misses the detector are never read.  Warp runs a CPU
launch on one core, so the slices are split into fixed partitions launched
from Python threads (:mod:`synxray.kernels.threads`), each into private
float64 sums added up in partition order.  Bilinear, supersampled and fixed
modes use the general kernels over the same partitions.

On a GPU one thread walks one line along the volume axis most aligned with
the rays (``accumulate_lines``), keeps the running sum of its bin and
flushes it with one atomic add when the bin changes; float32 sums are formed
in 64-voxel slabs (:func:`accumulate_blocked`).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
import warp as wp

from synxray.kernels.fixed_point import FRAC_BITS, fixed_matrix
from synxray.kernels.threads import partition, reduce_in_order, resolve_threads, run_parts

log = logging.getLogger("synxray.kernels")

__all__ = [
    "LinePlan",
    "SplatPlan",
    "line_plan",
    "splat_plan",
    "sub_offsets",
    "slabs",
    "accumulate",
    "accumulate_blocked",
    "accumulate_cpu",
    "line_extents",
    "threads_ok",
    "intensity",
    "METHODS",
    "BLOCK",
]

METHODS = ("lines", "direct", "splat", "fixed")

wp.set_module_options({"enable_backward": False})

_SHIFT = wp.constant(wp.int64(FRAC_BITS + 1))
# Warp wraps negative array indices (a compare and add per access); an index ANDed with this mask is
# provably non-negative, so the compiler drops that code.  Only for indices known to be >= 0.
_NONNEG = wp.constant(0x7FFFFFFF)


@wp.struct
class LinePlan:
    # fixed-point coordinates of voxel (0, 0, 0) of the walk, doubled, scaled by 2**FRAC_BITS
    x0: wp.int64
    y0: wp.int64
    # their steps along the walk axis (a) and the two line axes (b, c)
    dxa: wp.int64
    dya: wp.int64
    dxb: wp.int64
    dyb: wp.int64
    dxc: wp.int64
    dyc: wp.int64
    # detector half-size offsets H * 2**F and W * 2**F
    xoff: wp.int64
    yoff: wp.int64
    rows: int
    cols: int
    # walk length, length of axis c, and element strides of a, b, c
    la: int
    lc: int
    sa: int
    sb: int
    sc: int
    # element index of the box's first voxel (crops start past 0)
    base: int


def line_plan(q: np.ndarray, shape: tuple, detector_shape: tuple, axis: int, box=None) -> tuple[LinePlan, int]:
    """Build the walk parameters for one view.

    Parameters
    ----------
    q : ndarray (2, 3) int64
        Fixed-point matrix rows from :func:`synxray.kernels.fixed_point.fixed_matrix`.
    shape : (n, h, w)
        Volume shape (the centre of the coordinates is the centre of this box).
    detector_shape : (H, W)
        Detector bins.
    axis : int
        Volume axis to walk (0, 1 or 2).
    box : ((i0, i1), (j0, j1), (k0, k1)), optional
        Half-open index ranges of the sub-box to visit (a crop); default all.

    Returns
    -------
    plan : LinePlan
    lines : int
        Number of threads to launch (product of the box's two other axes).
    """
    n, h, w = shape
    if box is None:
        box = ((0, n), (0, h), (0, w))
    lo = [int(b[0]) for b in box]
    size = [int(b[1]) - int(b[0]) for b in box]
    strides = (h * w, w, 1)
    # volume axis -> column of q: axis 0 is z (col 2), 1 is x (col 0), 2 is y (col 1)
    qcol = (2, 0, 1)
    b, c = [a for a in range(3) if a != axis]
    p = LinePlan()
    x0 = 0
    y0 = 0
    for a in range(3):
        x0 += int(q[0, qcol[a]]) * (2 * lo[a] - (shape[a] - 1))
        y0 += int(q[1, qcol[a]]) * (2 * lo[a] - (shape[a] - 1))
    p.x0, p.y0 = wp.int64(x0), wp.int64(y0)
    p.dxa, p.dya = wp.int64(2 * int(q[0, qcol[axis]])), wp.int64(2 * int(q[1, qcol[axis]]))
    p.dxb, p.dyb = wp.int64(2 * int(q[0, qcol[b]])), wp.int64(2 * int(q[1, qcol[b]]))
    p.dxc, p.dyc = wp.int64(2 * int(q[0, qcol[c]])), wp.int64(2 * int(q[1, qcol[c]]))
    H, W = detector_shape
    p.xoff, p.yoff = wp.int64(H << FRAC_BITS), wp.int64(W << FRAC_BITS)
    p.rows, p.cols = int(H), int(W)
    p.la, p.lc = size[axis], size[c]
    p.sa, p.sb, p.sc = strides[axis], strides[b], strides[c]
    p.base = lo[0] * strides[0] + lo[1] * strides[1] + lo[2] * strides[2]
    return p, size[b] * size[c]


@wp.func
def _line_start(tid: int, p: LinePlan):
    # fixed-point x', y' (doubled, before offsets) and element index of the first voxel of line tid
    ib = tid // p.lc
    ic = tid - ib * p.lc
    x = p.x0 + wp.int64(ib) * p.dxb + wp.int64(ic) * p.dxc
    y = p.y0 + wp.int64(ib) * p.dyb + wp.int64(ic) * p.dyc
    return x, y, p.base + ib * p.sb + ic * p.sc


@wp.func
def _bin_of(x: wp.int64, y: wp.int64, p: LinePlan):
    # flat bin index, or -1 when the voxel misses the detector
    tx = x + p.xoff
    ty = y + p.yoff
    b = int(-1)
    if tx >= wp.int64(0) and ty >= wp.int64(0):
        r = int(tx >> _SHIFT)
        c = int(ty >> _SHIFT)
        if r < p.rows and c < p.cols:
            b = r * p.cols + c
    return b


@wp.kernel
def accumulate_lines(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float32),
    p: LinePlan,
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.int32),
):
    x, y, idx = _line_start(wp.tid(), p)
    dxa = p.dxa
    dya = p.dya
    sa = p.sa
    cur = int(-1)
    acc = float(0.0)
    cnt = int(0)
    for t in range(p.la):
        b = _bin_of(x, y, p)
        # bin changed: flush the run
        if b != cur:
            if cnt > 0:
                wp.atomic_add(S, cur, acc)
                wp.atomic_add(D, cur, cnt)
            cur = b
            acc = float(0.0)
            cnt = int(0)
        if b >= 0:
            acc += wtab[int(vol[idx])]
            cnt += 1
        x += dxa
        y += dya
        idx += sa
    if cnt > 0:
        wp.atomic_add(S, cur, acc)
        wp.atomic_add(D, cur, cnt)


@wp.kernel
def accumulate_direct(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float32),
    p: LinePlan,
    count: int,
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.int32),
):
    x, y, idx = _line_start(wp.tid(), p)
    # offsets folded in: a voxel is on the detector when both are >= 0 and below the size
    x += p.xoff
    y += p.yoff
    dxa = p.dxa
    dya = p.dya
    sa = p.sa
    rows = p.rows
    cols = p.cols
    for t in range(p.la):
        wv = wtab[int(vol[idx])]
        # with counts cached (count == 0) zero-weight voxels add nothing
        if (count != 0 or wv != 0.0) and x >= wp.int64(0) and y >= wp.int64(0):
            r = int(x >> _SHIFT)
            c = int(y >> _SHIFT)
            if r < rows and c < cols:
                b = r * cols + c
                wp.atomic_add(S, b, wv)
                if count != 0:
                    wp.atomic_add(D, b, 1)
        x += dxa
        y += dya
        idx += sa


@wp.func
def _floor_div(a: wp.int64, b: wp.int64):
    # floor(a / b) for b > 0, whichever way // rounds
    q = a // b
    if q * b > a:
        q = q - wp.int64(1)
    return q


@wp.func
def _row_span(tid: int, p: LinePlan, ext: wp.array(dtype=wp.int32), use_ext: int):
    # line tid of the walk along axis 2: x' is constant along it (M[0, 1] == 0), so it falls in one
    # detector row.  Returns the row's first bin, the voxel range ka..kb-1 to visit (kb <= ka: none),
    # the fixed-point column of voxel ka and its element index.
    x, y, idx = _line_start(tid, p)
    tx = x + p.xoff
    ka = int(0)
    kb = int(0)
    r = int(0)
    if tx >= wp.int64(0):
        r = int(tx >> _SHIFT)
        if r < p.rows:
            kb = p.la
    if kb > 0 and use_ext != 0:
        # extents are absolute columns of line i * h + j; idx is the line's first voxel in the box
        li = idx // p.sc
        k0 = idx - li * p.sc
        ka = wp.max(ka, int(ext[2 * li]) - k0)
        kb = wp.min(kb, int(ext[2 * li + 1]) - k0)
    # clip to the columns on the detector: 0 <= t0 + k * dy < cols * 2**(F+1)
    t0 = y + p.yoff
    dy = p.dya
    top = wp.int64(p.cols) << _SHIFT
    if dy > wp.int64(0):
        ka = wp.max(ka, int(_floor_div(dy - wp.int64(1) - t0, dy)))
        kb = wp.min(kb, int(_floor_div(top - t0 + dy - wp.int64(1), dy)))
    elif dy < wp.int64(0):
        ka = wp.max(ka, int(_floor_div(t0 - top, -dy)) + 1)
        kb = wp.min(kb, int(_floor_div(t0, -dy)) + 1)
    elif t0 < wp.int64(0) or t0 >= top:
        kb = 0
    return r * p.cols, ka, kb, t0 + wp.int64(ka) * dy, idx + ka


# The loops below AND their indices with _NONNEG and come in an S-and-D and an S-only kernel (no
# runtime count flag): both keep the loop's pointers in registers instead of reloading them from the
# stack per voxel.  The run sum stays in a register and is added once per column bin, with the run
# length as its count; plain adds on the CPU (every partition has private sums).
@wp.kernel
def accumulate_rows(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float64),
    p: LinePlan,
    S: wp.array(dtype=wp.float64),
    D: wp.array(dtype=wp.int32),
):
    base, ka, kb, t, idx = _row_span(wp.tid(), p, D, 0)  # D stands in for the unused extents
    if ka >= kb:
        return
    dy = p.dya
    cur = int(t >> _SHIFT)
    # walk by element index (one induction variable besides t); a run's count is idx - start
    start = idx
    end = idx + (kb - ka)
    acc = wp.float64(0.0)
    while idx < end:
        c = int(t >> _SHIFT)
        if c != cur:
            b = (base + cur) & _NONNEG
            S[b] += acc
            D[b] += idx - start
            cur = c
            start = idx
            acc = wp.float64(0.0)
        acc += wtab[int(vol[idx & _NONNEG])]
        t += dy
        idx += 1
    b = (base + cur) & _NONNEG
    S[b] += acc
    D[b] += end - start


@wp.kernel
def accumulate_rows_s(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float64),
    p: LinePlan,
    ext: wp.array(dtype=wp.int32),
    use_ext: int,
    S: wp.array(dtype=wp.float64),
):
    # S only, optionally inside the per-line extents
    base, ka, kb, t, idx = _row_span(wp.tid(), p, ext, use_ext)
    if ka >= kb:
        return
    dy = p.dya
    cur = int(t >> _SHIFT)
    end = idx + (kb - ka)
    acc = wp.float64(0.0)
    while idx < end:
        c = int(t >> _SHIFT)
        if c != cur:
            S[(base + cur) & _NONNEG] += acc
            cur = c
            acc = wp.float64(0.0)
        acc += wtab[int(vol[idx & _NONNEG])]
        t += dy
        idx += 1
    S[(base + cur) & _NONNEG] += acc


@wp.kernel
def accumulate_rows_bilinear(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float64),
    p: LinePlan,
    count: int,
    buf: wp.array(dtype=wp.float64),
    S: wp.array(dtype=wp.float64),
    D: wp.array(dtype=wp.float64),
):
    # CPU only (a launch runs its threads one after another, so one scratch line serves them all):
    # bilinear, s = 1, walk axis 2; the row fraction is constant along the line, the voxels splat
    # into the scratch line over columns, which then goes to rows r0 and r0 + 1
    x, y, idx = _line_start(wp.tid(), p)
    one = wp.int64(1) << _SHIFT
    mask = one - wp.int64(1)
    scale = wp.float64(1.0) / wp.float64(one)
    # bilinear bin centres at integers: offsets (H - 1) * 2**F, not H * 2**F
    px = x + p.xoff - (one >> wp.int64(1))
    r0 = int(px >> _SHIFT)
    if r0 < -1 or r0 >= p.rows:
        return
    fr = wp.float64(px & mask) * scale
    t = y + p.yoff - (one >> wp.int64(1))
    cols = p.cols
    lo = cols + 1
    hi = int(-1)
    for k in range(p.la):
        wv = wtab[int(vol[idx])]
        c0 = int(t >> _SHIFT)
        fc = wp.float64(t & mask) * scale
        t += p.dya
        idx += 1
        if c0 >= -1 and c0 < cols and (count != 0 or wv != wp.float64(0.0)):
            # slot c + 1 holds column c; the second half of buf holds the counts
            buf[c0 + 1] += (wp.float64(1.0) - fc) * wv
            buf[c0 + 2] += fc * wv
            if count != 0:
                buf[cols + 2 + c0 + 1] += wp.float64(1.0) - fc
                buf[cols + 2 + c0 + 2] += fc
            lo = wp.min(lo, c0 + 1)
            hi = wp.max(hi, c0 + 2)
    for b in range(wp.max(lo, 1), wp.min(hi, cols) + 1):
        for dr in range(2):
            r = r0 + dr
            a = wp.where(dr == 0, wp.float64(1.0) - fr, fr)
            if r >= 0 and r < p.rows and a > wp.float64(0.0):
                wp.atomic_add(S, r * cols + b - 1, a * buf[b])
                if count != 0:
                    wp.atomic_add(D, r * cols + b - 1, a * buf[cols + 2 + b])
    for b in range(wp.max(lo, 0), wp.min(hi, cols) + 1):
        buf[b] = wp.float64(0.0)
        buf[cols + 2 + b] = wp.float64(0.0)


@wp.kernel
def find_extents(
    vol: wp.array(dtype=wp.uint8), nonzero: wp.array(dtype=wp.int32), w: int, ext: wp.array(dtype=wp.int32)
):
    # first and one-past-last column of non-zero weight of line tid = i * h + j; (0, 0) when none
    li = wp.tid()
    base = li * w
    lo = int(0)
    while lo < w and nonzero[int(vol[base + lo])] == 0:
        lo += 1
    hi = w
    while hi > lo and nonzero[int(vol[base + hi - 1])] == 0:
        hi -= 1
    if lo == w:
        lo = 0
        hi = 0
    ext[2 * li] = lo
    ext[2 * li + 1] = hi


@wp.struct
class SplatPlan:
    # supersampling factor s, and the size s * 2**(F+1) of a bin in scaled fixed-point units
    s: wp.int64
    den: wp.int64
    # bilinear (1) or nearest (0)
    bilinear: int
    # nearest: s * H * 2**F ; bilinear: s * (H - 1) * 2**F  (bin centres at integers)
    xoff: wp.int64
    yoff: wp.int64
    # 1: also accumulate D; 0: S only, skipping zero-weight voxels
    count: int


@wp.func
def _split(pos: wp.int64, den: wp.int64):
    # floor(pos / den) and the remainder, valid for pos >= -den
    q = (pos + den) // den - wp.int64(1)
    return int(q), pos - q * den


@wp.kernel
def accumulate_splat(
    vol: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float64),
    p: LinePlan,
    sp: SplatPlan,
    subx: wp.array(dtype=wp.int64),
    suby: wp.array(dtype=wp.int64),
    S: wp.array(dtype=Any),
    D: wp.array(dtype=Any),
):
    x, y, idx = _line_start(wp.tid(), p)
    rows = p.rows
    cols = p.cols
    nsub = subx.shape[0]
    for t in range(p.la):
        wv = wtab[int(vol[idx])]
        if sp.count != 0 or wv != wp.float64(0.0):
            for m in range(nsub):
                # sub-voxel centre, fixed point scaled by s
                px = sp.s * x + subx[m] + sp.xoff
                py = sp.s * y + suby[m] + sp.yoff
                if sp.bilinear == 0:
                    if px >= wp.int64(0) and py >= wp.int64(0):
                        r = int(px // sp.den)
                        c = int(py // sp.den)
                        if r < rows and c < cols:
                            wp.atomic_add(S, r * cols + c, S.dtype(wv))
                            if sp.count != 0:
                                wp.atomic_add(D, r * cols + c, D.dtype(1.0))
                elif px >= -sp.den and py >= -sp.den:
                    r0, remr = _split(px, sp.den)
                    c0, remc = _split(py, sp.den)
                    fr = wp.float64(remr) / wp.float64(sp.den)
                    fc = wp.float64(remc) / wp.float64(sp.den)
                    for dr in range(2):
                        rr = r0 + dr
                        ar = wp.where(dr == 0, wp.float64(1.0) - fr, fr)
                        if rr >= 0 and rr < rows:
                            for dc in range(2):
                                cc = c0 + dc
                                a = ar * wp.where(dc == 0, wp.float64(1.0) - fc, fc)
                                if cc >= 0 and cc < cols and a > wp.float64(0.0):
                                    wp.atomic_add(S, rr * cols + cc, S.dtype(a * wv))
                                    if sp.count != 0:
                                        wp.atomic_add(D, rr * cols + cc, D.dtype(a))
        x += p.dxa
        y += p.dya
        idx += p.sa


@wp.func
def _corner(ar: wp.int64, ac: wp.int64, dr: int, dc: int):
    # integer bilinear weights in units of 2**-16 summing to exactly 2**16 over the 4 corners
    ar0 = wp.int64(65536) - ar
    a11 = (ar * ac) >> wp.int64(16)
    a01 = (ar0 * ac) >> wp.int64(16)
    out = ar0 - a01
    if dr == 0 and dc == 1:
        out = a01
    if dr == 1 and dc == 0:
        out = ar - a11
    if dr == 1 and dc == 1:
        out = a11
    return out


@wp.kernel
def accumulate_fixed(
    vol: wp.array(dtype=wp.uint8),
    wq: wp.array(dtype=wp.int64),
    p: LinePlan,
    sp: SplatPlan,
    subx: wp.array(dtype=wp.int64),
    suby: wp.array(dtype=wp.int64),
    S: wp.array(dtype=wp.int64),
    D: wp.array(dtype=wp.int64),
):
    # S in units of 2**-32 of w (weight 2**-16 times a 2**-16 splat fraction), D in 2**-16 of a count
    x, y, idx = _line_start(wp.tid(), p)
    rows = p.rows
    cols = p.cols
    nsub = subx.shape[0]
    for t in range(p.la):
        wv = wq[int(vol[idx])]
        if sp.count != 0 or wv != wp.int64(0):
            for m in range(nsub):
                px = sp.s * x + subx[m] + sp.xoff
                py = sp.s * y + suby[m] + sp.yoff
                if sp.bilinear == 0:
                    if px >= wp.int64(0) and py >= wp.int64(0):
                        r = int(px // sp.den)
                        c = int(py // sp.den)
                        if r < rows and c < cols:
                            wp.atomic_add(S, r * cols + c, wv * wp.int64(65536))
                            if sp.count != 0:
                                wp.atomic_add(D, r * cols + c, wp.int64(65536))
                elif px >= -sp.den and py >= -sp.den:
                    r0, remr = _split(px, sp.den)
                    c0, remc = _split(py, sp.den)
                    ar = (remr * wp.int64(65536)) // sp.den
                    ac = (remc * wp.int64(65536)) // sp.den
                    for dr in range(2):
                        rr = r0 + dr
                        if rr >= 0 and rr < rows:
                            for dc in range(2):
                                cc = c0 + dc
                                a = _corner(ar, ac, dr, dc)
                                if cc >= 0 and cc < cols and a > wp.int64(0):
                                    wp.atomic_add(S, rr * cols + cc, wv * a)
                                    if sp.count != 0:
                                        wp.atomic_add(D, rr * cols + cc, a)
        x += p.dxa
        y += p.dya
        idx += p.sa


@wp.kernel
def evaluate_intensity(
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.int32),
    lam: wp.float32,
    out: wp.array2d(dtype=wp.float32),
):
    r, c = wp.tid()
    t = r * out.shape[1] + c
    d = D[t]
    # empty bins stay exactly 0
    v = wp.float32(0.0)
    if d > 0:
        v = lam * S[t] / wp.float32(d)
    out[r, c] = v


@wp.kernel
def evaluate_intensity_ratio(
    S: wp.array(dtype=Any),
    D: wp.array(dtype=Any),
    scale: wp.float64,
    out: wp.array2d(dtype=wp.float32),
):
    # scale * S / D in float64 (scale folds lam and fixed-point units), 0 where D == 0
    r, c = wp.tid()
    t = r * out.shape[1] + c
    d = wp.float64(D[t])
    v = wp.float64(0.0)
    if d > wp.float64(0.0):
        v = scale * wp.float64(S[t]) / d
    out[r, c] = wp.float32(v)


def splat_plan(q: np.ndarray, detector_shape: tuple, splat: str, supersample: int, count: bool):
    """Parameters and sub-voxel offset tables of the general (splat / supersample) kernels.

    Sub-voxel ``m = (mi, mj, mk)`` of a voxel sits at offsets ``(2 m + 1) / (2 s) - 1/2``
    voxel per axis; in the kernels' doubled fixed-point units scaled by ``s`` that is the
    exact integer ``sum_c q[:, c] * (2 m_c + 1 - s)``.

    Returns
    -------
    plan : SplatPlan
    subx, suby : ndarray (s**3,) int64
    """
    s = int(supersample)
    H, W = detector_shape
    sp = SplatPlan()
    sp.s = wp.int64(s)
    sp.den = wp.int64(s << (FRAC_BITS + 1))
    sp.bilinear = 1 if splat == "bilinear" else 0
    # nearest: floor(x' + (H-1)/2 + 1/2) = floor((2x' + H) / 2); bilinear: floor(x' + (H-1)/2)
    hx = H if splat == "nearest" else H - 1
    wy = W if splat == "nearest" else W - 1
    sp.xoff = wp.int64((s * hx) << FRAC_BITS)
    sp.yoff = wp.int64((s * wy) << FRAC_BITS)
    sp.count = 1 if count else 0
    subx, suby = sub_offsets(q, s)
    return sp, subx, suby


def sub_offsets(q: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-point offsets (scaled by s) of the s**3 sub-voxel centres, x and y, int64 (s**3,)."""
    m = 2 * np.arange(s, dtype=np.int64) + 1 - s
    mi, mj, mk = np.meshgrid(m, m, m, indexing="ij")
    # volume axis 0 is z (q column 2), 1 is x (column 0), 2 is y (column 1)
    subx = q[0, 2] * mi + q[0, 0] * mj + q[0, 1] * mk
    suby = q[1, 2] * mi + q[1, 0] * mj + q[1, 1] * mk
    return subx.ravel(), suby.ravel()


#: Float32 sums are formed in blocks of this many voxels along the rays, then added up, so
#: a 2048-deep ray carries ~(64 + 32) roundings instead of 2048 (relative error < 1e-5).
BLOCK = 64


def slabs(box, shape, axis: int, block: int = BLOCK):
    """Split a box into slabs of ``block`` absolute indices along ``axis`` (empty ones dropped)."""
    if box is None:
        box = tuple((0, s) for s in shape)
    lo, hi = box[axis]
    out = []
    for start in range((lo // block) * block, hi, block):
        sub = list(box)
        sub[axis] = (max(lo, start), min(hi, start + block))
        if sub[axis][1] > sub[axis][0]:
            out.append(tuple(sub))
    return out


@wp.kernel
def add_into(dst: wp.array(dtype=Any), src: wp.array(dtype=Any)):
    t = wp.tid()
    dst[t] = dst[t] + src[t]


def accumulate_blocked(
    vol: wp.array,
    wtab: wp.array,
    q: np.ndarray,
    shape: tuple,
    detector_shape: tuple,
    axis: int,
    S: wp.array,
    D: wp.array,
    method: str,
    *,
    ray_axis: int,
    count: bool = True,
    box=None,
    scratch=None,
    **mode,
) -> None:
    """:func:`accumulate` in slabs of :data:`BLOCK` along ``ray_axis`` for float32 sums.

    ``scratch`` is an optional pair of zeroable block arrays shaped like ``S``
    and ``D`` (allocated when absent).  Integer and float64 sums are not blocked.
    """
    if S.dtype != wp.float32:
        accumulate(vol, wtab, q, shape, detector_shape, axis, S, D, method, count=count, box=box, **mode)
        return
    dev = S.device
    if scratch is None:
        scratch = (wp.empty_like(S), wp.empty_like(D))
    Sb, Db = scratch
    block_d = count and D.dtype == wp.float32  # int32 counts are exact already
    for sub in slabs(box, shape, ray_axis):
        Sb.zero_()
        if block_d:
            Db.zero_()
        accumulate(
            vol, wtab, q, shape, detector_shape, axis, Sb, Db if block_d else D, method, count=count, box=sub, **mode
        )
        wp.launch(add_into, dim=S.shape[0], inputs=[S, Sb], device=dev)
        if block_d:
            wp.launch(add_into, dim=D.shape[0], inputs=[D, Db], device=dev)


def accumulate(
    vol: wp.array,
    wtab: wp.array,
    q: np.ndarray,
    shape: tuple,
    detector_shape: tuple,
    axis: int,
    S: wp.array,
    D: wp.array,
    method: str = "lines",
    *,
    count: bool = True,
    box=None,
    splat: str = "nearest",
    supersample: int = 1,
) -> None:
    """Add one view's voxels into flat accumulation arrays ``S`` and ``D`` (zeroed by the caller).

    Parameters
    ----------
    vol : warp.array, uint8, flat (n * h * w,)
        The volume in C order.
    wtab : warp.array (256,)
        Weight table: float32 ``w(g)`` for ``lines``/``direct``, float64 for
        ``splat``, int64 ``round(w * 2**16)`` for ``fixed``.
    q, shape, detector_shape, axis, box
        See :func:`line_plan`.
    S, D : warp.array, flat (H * W,)
        float32/int32 for ``lines`` and ``direct``; float32 or float64 for
        ``splat``; int64 for ``fixed``.
    method : {"lines", "direct", "splat", "fixed"}
        Run accumulator with flushes (nearest, float32), one add per voxel
        (nearest, float32), the general float kernel (bilinear and/or
        supersampled, float32 or float64 sums), or exact int64 fixed point.
    count : bool
        Accumulate ``D`` too; when False only ``S`` is summed and voxels of
        zero weight are skipped (for counts reused from a cache).
    splat, supersample
        Used by ``splat`` and ``fixed`` only.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    plan, lines = line_plan(q, shape, detector_shape, axis, box)
    if lines == 0 or plan.la == 0:
        return
    dev = vol.device
    if method == "lines":
        if not count:
            raise ValueError("method 'lines' always accumulates counts; use 'direct' for an S-only pass")
        wp.launch(accumulate_lines, dim=lines, inputs=[vol, wtab, plan, S, D], device=dev)
    elif method == "direct":
        wp.launch(accumulate_direct, dim=lines, inputs=[vol, wtab, plan, int(count), S, D], device=dev)
    else:
        sp, subx, suby = splat_plan(q, detector_shape, splat, supersample, count)
        subx = wp.array(subx, dtype=wp.int64, device=dev)
        suby = wp.array(suby, dtype=wp.int64, device=dev)
        kernel = accumulate_splat if method == "splat" else accumulate_fixed
        wp.launch(kernel, dim=lines, inputs=[vol, wtab, plan, sp, subx, suby, S, D], device=dev)


def intensity(S: wp.array, D: wp.array, lam: float, out: wp.array, scale: float | None = None) -> None:
    """``out[r, c] = lam * S / D`` as float32, 0 where ``D == 0``; ``out`` is (H, W).

    float32/int32 inputs are evaluated in float32 (thesis-exact default);
    others in float64 with ``scale`` (default ``lam``) multiplying ``S / D``.
    """
    if S.dtype == wp.float32 and D.dtype == wp.int32 and scale is None:
        wp.launch(evaluate_intensity, dim=out.shape, inputs=[S, D, wp.float32(lam), out], device=out.device)
    else:
        sc = float(lam if scale is None else scale)
        wp.launch(evaluate_intensity_ratio, dim=out.shape, inputs=[S, D, wp.float64(sc), out], device=out.device)


# Every concrete type of the generic kernels, declared up front: an overload added at a first launch
# changes the module and reloads it, which must not happen while another thread runs its kernels.
for _t in (wp.float32, wp.float64):
    wp.overload(accumulate_splat, {"S": wp.array(dtype=_t), "D": wp.array(dtype=_t)})
    wp.overload(add_into, {"dst": wp.array(dtype=_t), "src": wp.array(dtype=_t)})
wp.overload(add_into, {"dst": wp.array(dtype=wp.int32), "src": wp.array(dtype=wp.int32)})
for _t in (wp.float32, wp.float64, wp.int64):
    wp.overload(evaluate_intensity_ratio, {"S": wp.array(dtype=_t), "D": wp.array(dtype=_t)})
wp.overload(evaluate_intensity_ratio, {"S": wp.array(dtype=wp.float32), "D": wp.array(dtype=wp.int32)})


# -- CPU: partitions on threads --------------------------------------------------------------------

_warm = set()
_warm_lock = threading.Lock()
_threads_state: dict = {}


def _launch_parts(key, fn, parts):
    """Run ``fn(p, lo, hi)`` over ``parts`` on threads; the first use of ``key`` runs serially.

    A kernel's first launch compiles or loads its module; that stays on one thread.
    """
    with _warm_lock:
        first = key not in _warm
        if first:
            out = [fn(p, lo, hi) for p, (lo, hi) in enumerate(parts)]
            _warm.add(key)
            return out
    return run_parts(fn, parts)


def threads_ok(device="cpu") -> bool:
    """Whether concurrent Warp CPU launches from Python threads give the serial result (checked once).

    Launches :func:`accumulate_rows` over 4 partitions of a random volume on
    threads, three times, against a serial run.  On a mismatch or an error it
    logs a warning and returns False: the launcher then runs on one thread.
    """
    if device in _threads_state:
        return _threads_state[device]
    rng = np.random.default_rng(12345)
    shape = (16, 12, 40)
    vol = wp.array(rng.integers(0, 256, shape, dtype=np.uint8).ravel(), dtype=wp.uint8, device=device)
    wtab = wp.array(rng.random(256), dtype=wp.float64, device=device)
    # any rotation will do for the self-check; an orthonormal Q of a fixed random matrix
    q = fixed_matrix(np.linalg.qr(rng.normal(size=(3, 3)))[0])
    det = (20, 44)
    parts = partition(shape[0], 4)

    def run(parallel):
        S = np.zeros(det[0] * det[1])
        D = np.zeros(det[0] * det[1], np.int32)
        res = _rows_parts(vol, wtab, q, shape, det, None, None, True, parts, parallel)
        return reduce_in_order([r[0] for r in res], out=S), reduce_in_order([r[1] for r in res], out=D)

    ok = True
    try:
        S0, D0 = run(False)
        for _ in range(3):
            S1, D1 = run(True)
            ok = ok and np.array_equal(S0, S1) and np.array_equal(D0, D1)
    except Exception as exc:  # noqa: BLE001 - any failure means: do not thread
        log.warning(
            "Warp %s: CPU launches from several threads failed (%s); running on one thread", wp.__version__, exc
        )
        ok = False
    else:
        if not ok:
            log.warning(
                "Warp %s: CPU launches from several threads gave a result different from one thread; "
                "running on one thread",
                wp.__version__,
            )
    _threads_state[device] = ok
    return ok


def _part_box(box, lo, hi):
    (i0, i1), jj, kk = box
    return ((max(i0, lo), min(i1, hi)), jj, kk)


def _rows_parts(vol, wtab, q, shape, detector_shape, box, ext, count, parts, parallel=True):
    dev = vol.device
    n, h, w = shape
    box = box or ((0, n), (0, h), (0, w))
    H, W = detector_shape
    use_ext = ext is not None and not count
    ext_arr = ext if use_ext else wp.zeros(2, dtype=wp.int32, device=dev)

    def one(p, lo, hi):
        S = wp.zeros(H * W, dtype=wp.float64, device=dev)
        D = wp.zeros(H * W if count else 1, dtype=wp.int32, device=dev)
        plan, lines = line_plan(q, shape, detector_shape, 2, _part_box(box, lo, hi))
        if lines > 0 and plan.la > 0:
            if count:
                wp.launch(accumulate_rows, dim=lines, inputs=[vol, wtab, plan, S, D], device=dev)
            else:
                wp.launch(accumulate_rows_s, dim=lines, inputs=[vol, wtab, plan, ext_arr, int(use_ext), S], device=dev)
        return S.numpy(), D.numpy()

    if not parallel:
        return [one(p, lo, hi) for p, (lo, hi) in enumerate(parts)]
    return _launch_parts(("rows", str(dev)), one, parts)


def accumulate_cpu(
    vol: wp.array,
    wtab: wp.array,
    q: np.ndarray,
    shape: tuple,
    detector_shape: tuple,
    S: np.ndarray,
    D: np.ndarray | None,
    method: str,
    *,
    threads=None,
    count: bool = True,
    box=None,
    ext: wp.array | None = None,
    splat: str = "nearest",
    supersample: int = 1,
) -> None:
    """One view on the CPU: partitions of absolute slice index on threads, private sums, fixed-order reduction.

    Parameters
    ----------
    vol, wtab, q, shape, detector_shape, box, splat, supersample
        As for :func:`accumulate`; ``wtab`` is float64 ``w(g)`` for
        ``rows`` and ``splat``, int64 for ``fixed``.
    S, D : ndarray, flat (H * W,)
        Outputs, overwritten (not added to): float32 S / int32 D for ``rows``,
        float32 or float64 for ``splat``, int64 for ``fixed``.  ``D`` is left
        untouched when ``count`` is False.
    method : {"rows", "splat", "fixed"}
        ``rows``: nearest, line-wise run accumulation (:func:`accumulate_rows`);
        the others as in :func:`accumulate`.
    threads : int, optional
        Partitions, one thread each (:func:`synxray.kernels.threads.resolve_threads`);
        one thread when :func:`threads_ok` found concurrent launches unsafe.
    ext : warp.array int32 (n * h * 2,), optional
        Per-line extents (:func:`line_extents`); an S-only ``rows`` pass reads only inside them.

    Float partial sums are float64 and rounded to ``S``'s dtype once, after
    the reduction, so results do not depend on timing; ``fixed`` sums do not
    depend on the thread count either.
    """
    dev = vol.device
    nthreads = resolve_threads(threads)
    if nthreads > 1 and not threads_ok(str(dev)):
        nthreads = 1
    parts = partition(shape[0], nthreads)
    if method == "rows":
        if q[0, 1] != 0:
            raise ValueError("line-wise binning needs q[0, 1] == 0 (every M = Rx(tx) @ Ry(ty) has it)")
        res = _rows_parts(vol, wtab, q, shape, detector_shape, box, ext, count, parts)
    elif method == "splat" and splat == "bilinear" and int(supersample) == 1 and q[0, 1] == 0:
        H, W = detector_shape
        n, h, w = shape
        full = box or ((0, n), (0, h), (0, w))

        def one(p, lo, hi):
            Sp = wp.zeros(H * W, dtype=wp.float64, device=dev)
            Dp = wp.zeros(H * W if count else 1, dtype=wp.float64, device=dev)
            buf = wp.zeros(2 * (W + 2), dtype=wp.float64, device=dev)
            plan, lines = line_plan(q, shape, detector_shape, 2, _part_box(full, lo, hi))
            if lines > 0 and plan.la > 0:
                wp.launch(
                    accumulate_rows_bilinear, dim=lines, inputs=[vol, wtab, plan, int(count), buf, Sp, Dp], device=dev
                )
            return Sp.numpy(), Dp.numpy()

        res = _launch_parts(("rows_bilinear", str(dev)), one, parts)
    elif method in ("splat", "fixed"):
        acc = wp.int64 if method == "fixed" else wp.float64
        kernel = accumulate_fixed if method == "fixed" else accumulate_splat
        H, W = detector_shape
        n, h, w = shape
        full = box or ((0, n), (0, h), (0, w))
        sp, subx, suby = splat_plan(q, detector_shape, splat, supersample, count)
        subx = wp.array(subx, dtype=wp.int64, device=dev)
        suby = wp.array(suby, dtype=wp.int64, device=dev)

        def one(p, lo, hi):
            Sp = wp.zeros(H * W, dtype=acc, device=dev)
            Dp = wp.zeros(H * W, dtype=acc, device=dev)
            plan, lines = line_plan(q, shape, detector_shape, 2, _part_box(full, lo, hi))
            if lines > 0 and plan.la > 0:
                wp.launch(kernel, dim=lines, inputs=[vol, wtab, plan, sp, subx, suby, Sp, Dp], device=dev)
            return Sp.numpy(), Dp.numpy()

        res = _launch_parts((method, str(dev)), one, parts)
    else:
        raise ValueError(f"unknown method {method!r}; choose one of rows, splat, fixed")
    reduce_in_order([r[0] for r in res], out=S)
    if count and D is not None:
        reduce_in_order([r[1] for r in res], out=D)


def line_extents(vol: wp.array, weights: np.ndarray, shape: tuple) -> wp.array:
    """Per-line extents of the voxels of non-zero weight: int32 ``(n * h * 2,)`` on ``vol``'s device.

    ``ext[2 (i h + j)] = e0``, ``ext[2 (i h + j) + 1] = e1``: ``w(vol[i, j, k]) == 0``
    outside ``e0 <= k < e1``; ``(0, 0)`` for a line without any.
    """
    n, h, w = shape
    dev = vol.device
    nonzero = wp.array((np.asarray(weights) != 0).astype(np.int32), dtype=wp.int32, device=dev)
    ext = wp.empty(2 * n * h, dtype=wp.int32, device=dev)
    if n * h > 0:
        wp.launch(find_extents, dim=n * h, inputs=[vol, nonzero, int(w), ext], device=dev)
    return ext

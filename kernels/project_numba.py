"""Numba implementation of the projector: the independent cross-check.

Same conventions and modes as :mod:`synxray.kernels.project_warp`, formulated
separately: bins come from per-axis tables of exact int64 fixed-point terms
(:func:`axis_terms`, no incremental walk along the rays), loops run in memory
order, and every partition (a fixed range of absolute slice index, see
:mod:`synxray.kernels.threads`) fills its own float64 ``(S, D)`` pair on its
own thread (``nogil`` kernels, no Numba threading layer), added up in
partition order.  Bins agree exactly with the Warp kernels; float sums agree
to the rounding of another summation order, and ``fixed`` sums bit for bit.

Nearest mode, the default, bins line by line: with ``M = Rx Ry``
the detector row ``x' = x cos(ty) + z sin(ty)`` does not depend on the column
index k, so a line ``vol[i, j, :]`` falls into one detector row; its column
advances by ``2 q[1, 1]`` fixed-point units per voxel.  The running sum stays
in a register and is written when the column bin changes, and the count of
the run is its length.  With per-line extents of the non-zero voxels
(:func:`line_extents`) an S-only pass reads only ``vol[i, j, e0:e1]``.

Partitions are ranges of absolute slice index, so a crop visits each
partition's voxels in the same order as the full volume does: skipping
zero-weight voxels leaves float sums bit-identical.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from synxray.kernels.fixed_point import FRAC_BITS
from synxray.kernels.threads import partition, reduce_in_order, resolve_threads, run_parts

__all__ = ["axis_terms", "sub_terms", "accumulate", "intensity", "line_extents", "extents_box", "nonzero_box"]

_SHIFT = FRAC_BITS + 1


def axis_terms(q: np.ndarray, shape: tuple) -> tuple[np.ndarray, ...]:
    """Per-axis int64 terms ``(xi, yi, xj, yj, xk, yk)`` whose sums give the fixed-point x', y'."""
    n, h, w = shape
    z2 = 2 * np.arange(n, dtype=np.int64) - (n - 1)
    x2 = 2 * np.arange(h, dtype=np.int64) - (h - 1)
    y2 = 2 * np.arange(w, dtype=np.int64) - (w - 1)
    return (q[0, 2] * z2, q[1, 2] * z2, q[0, 0] * x2, q[1, 0] * x2, q[0, 1] * y2, q[1, 1] * y2)


def sub_terms(q: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """x', y' offsets of the ``s**3`` sub-voxel centres, in fixed-point units scaled by ``s``.

    Sub-voxel ``(a, b, c)`` of voxel ``(i, j, k)`` sits at ``i + (2a + 1) / (2s) - 1/2``
    (and likewise per axis); its doubled coordinate times ``s`` is
    ``s * (2i - (n - 1)) + (2a + 1 - s)``, so the offset is the matrix applied to
    ``2a + 1 - s`` per axis.  Order: a (slices) slowest, c (columns) fastest.
    """
    offx, offy = [], []
    for a in range(s):
        for b in range(s):
            for c in range(s):
                dz, dx, dy = 2 * a + 1 - s, 2 * b + 1 - s, 2 * c + 1 - s
                offx.append(int(q[0, 0]) * dx + int(q[0, 1]) * dy + int(q[0, 2]) * dz)
                offy.append(int(q[1, 0]) * dx + int(q[1, 1]) * dy + int(q[1, 2]) * dz)
    return np.array(offx, dtype=np.int64), np.array(offy, dtype=np.int64)


@nb.njit(cache=True, nogil=True, inline="always")
def _on_detector(t0, dy, ka, kb, W):
    # the k in [ka, kb) with 0 <= t0 + k * dy < W * 2**(F+1), i.e. a column bin on the detector
    top = np.int64(W) << _SHIFT
    if dy > 0:
        lo = (dy - 1 - t0) // dy  # ceil(-t0 / dy), floor division
        hi = (top - t0 + dy - 1) // dy
    elif dy < 0:
        lo = (t0 - top) // -dy + 1
        hi = t0 // -dy + 1
    else:
        lo = np.int64(0)
        hi = kb if 0 <= t0 < top else np.int64(0)
    return max(ka, lo), min(kb, hi)


# The line loops index with unsigned integers: Numba emits negative-index wraparound code for every
# signed index (3 extra instructions per access), and in one big loop nest the array pointers and
# lengths were spilled to the stack and reloaded per run.  A separate small function per line keeps
# them in registers.  Together this halved the time per voxel (bench/RESULTS.md, "Concluded probes").
@nb.njit(cache=True, nogil=True, inline="never")
def _line_sd(line, wtab, srow, drow, t, dy, ka, kb):
    # voxels ka..kb-1 of one line into its detector row: the run sum of a column bin stays in a
    # register and is added once per bin, with the run length as its count.  Caller guarantees
    # 0 <= ka < kb <= line.size and every column t >> (F + 1) in [0, srow.size).
    cur = t >> _SHIFT
    start = ka
    acc = 0.0
    for k in range(ka, kb):
        c = t >> _SHIFT
        if c != cur:
            srow[np.uint64(cur)] += acc
            drow[np.uint64(cur)] += np.int32(k - start)
            cur = c
            start = k
            acc = 0.0
        acc += wtab[line[np.uint64(k)]]
        t += dy
    srow[np.uint64(cur)] += acc
    drow[np.uint64(cur)] += np.int32(kb - start)


@nb.njit(cache=True, nogil=True, inline="never")
def _line_s(line, wtab, srow, t, dy, ka, kb):
    # as _line_sd, S only
    cur = t >> _SHIFT
    acc = 0.0
    for k in range(ka, kb):
        c = t >> _SHIFT
        if c != cur:
            srow[np.uint64(cur)] += acc
            cur = c
            acc = 0.0
        acc += wtab[line[np.uint64(k)]]
        t += dy
    srow[np.uint64(cur)] += acc


@nb.njit(cache=True, nogil=True)
def _rows(vol, wtab, xi, yi, xj, yj, dy, y0, H, W, box, ext, use_ext, count, S, D):
    # one detector row per line vol[i, j, :]; S float64, D int32 (count == 1 only)
    i0, i1, j0, j1, k0, k1 = box
    xoff = np.int64(H) << FRAC_BITS
    yoff = (np.int64(W) << FRAC_BITS) + y0
    for i in range(i0, i1):
        for j in range(j0, j1):
            X = xi[i] + xj[j] + xoff
            if X < 0:
                continue
            r = X >> _SHIFT
            if r >= H:
                continue
            ka = k0
            kb = k1
            if use_ext:
                ka = max(ka, np.int64(ext[i, j, 0]))
                kb = min(kb, np.int64(ext[i, j, 1]))
            t0 = yi[i] + yj[j] + yoff
            # voxels whose column misses the detector are never read
            ka, kb = _on_detector(t0, dy, ka, kb, W)
            if ka >= kb:
                continue
            base = r * W
            if count:
                _line_sd(vol[i, j], wtab, S[base : base + W], D[base : base + W], t0 + ka * dy, dy, ka, kb)
            else:
                _line_s(vol[i, j], wtab, S[base : base + W], t0 + ka * dy, dy, ka, kb)


@nb.njit(cache=True, nogil=True)
def _rows_bilinear(vol, wtab, xi, yi, xj, yj, dy, y0, H, W, box, count, S, D):
    # bilinear, s = 1: the row fraction is constant along a line vol[i, j, :], so each voxel splats
    # into a line buffer over columns (weights 1 - fc, fc), and the buffer goes to rows r0 and r0 + 1
    # with weights 1 - fr, fr.  Positions in units of 2**-(F+1) voxel; bin centres at integers.
    i0, i1, j0, j1, k0, k1 = box
    one = np.int64(1) << _SHIFT
    mask = one - 1
    scale = 1.0 / np.float64(one)
    xoff = np.int64(H - 1) << FRAC_BITS
    yoff = (np.int64(W - 1) << FRAC_BITS) + y0
    ls = np.zeros(W + 1)
    ld = np.zeros(W + 1)
    for i in range(i0, i1):
        for j in range(j0, j1):
            px = xi[i] + xj[j] + xoff
            r0 = px >> _SHIFT
            if r0 < -1 or r0 >= H:
                continue
            fr = np.float64(px & mask) * scale
            t = yi[i] + yj[j] + yoff + k0 * dy
            lo = W + 1
            hi = -1
            line = vol[i, j]
            for k in range(k0, k1):
                wv = wtab[line[np.uint64(k)]]
                c0 = t >> _SHIFT
                t += dy
                if c0 < -1 or c0 >= W or (count == 0 and wv == 0.0):
                    continue
                fc = np.float64((t - dy) & mask) * scale
                # buffer slot c + 1 holds column c (c0 may be -1)
                # buffer indices are >= 0 here (c0 >= -1): unsigned, no wraparound code (see _line_sd)
                u = np.uint64(c0 + 1)
                ls[u] += (1.0 - fc) * wv
                ls[u + np.uint64(1)] += fc * wv
                if count:
                    ld[u] += 1.0 - fc
                    ld[u + np.uint64(1)] += fc
                lo = min(lo, c0 + 1)
                hi = max(hi, c0 + 2)
            for b in range(max(lo, 1), min(hi, W) + 1):
                for dr in range(2):
                    r = r0 + dr
                    a = (1.0 - fr) if dr == 0 else fr
                    if r < 0 or r >= H or a <= 0.0:
                        continue
                    S[np.uint64(r * W + b - 1)] += a * ls[np.uint64(b)]
                    if count:
                        D[np.uint64(r * W + b - 1)] += a * ld[np.uint64(b)]
            for b in range(max(lo, 0), min(hi, W) + 1):
                ls[b] = 0.0
                ld[b] = 0.0


@nb.njit(cache=True, nogil=True)
def _extents(vol, nonzero, i0, i1, ext):
    # first and one-past-last column of non-zero weight per line; (0, 0) when none
    h, w = vol.shape[1], vol.shape[2]
    for i in range(i0, i1):
        for j in range(h):
            line = vol[i, j]
            lo = 0
            while lo < w and not nonzero[line[lo]]:
                lo += 1
            hi = w
            while hi > lo and not nonzero[line[hi - 1]]:
                hi -= 1
            if lo == w:
                lo = 0
                hi = 0
            ext[i, j, 0] = lo
            ext[i, j, 1] = hi


def line_extents(vol: np.ndarray, weights: np.ndarray, threads=None) -> np.ndarray:
    """Per-line extents of the voxels of non-zero weight, int32 ``(n, h, 2)``.

    ``ext[i, j] = (e0, e1)``: ``w(vol[i, j, k]) == 0`` for every ``k < e0`` and
    ``k >= e1``; ``(0, 0)`` for a line without any.
    """
    n, h, _ = vol.shape
    nonzero = np.ascontiguousarray(np.asarray(weights) != 0)
    ext = np.empty((n, h, 2), dtype=np.int32)
    run_parts(lambda p, lo, hi: _extents(vol, nonzero, lo, hi, ext), partition(n, resolve_threads(threads)))
    return ext


def extents_box(ext: np.ndarray) -> tuple:
    """Half-open index box ``((i0, i1), (j0, j1), (k0, k1))`` of the non-empty lines' extents (all (0, 0) if none)."""
    full = ext[..., 1] > ext[..., 0]
    if not full.any():
        return ((0, 0), (0, 0), (0, 0))
    ii = np.flatnonzero(full.any(axis=1))
    jj = np.flatnonzero(full.any(axis=0))
    k0 = int(ext[..., 0][full].min())
    k1 = int(ext[..., 1][full].max())
    return ((int(ii[0]), int(ii[-1]) + 1), (int(jj[0]), int(jj[-1]) + 1), (k0, k1))


def nonzero_box(vol: np.ndarray, weights: np.ndarray) -> tuple:
    """Half-open index box of the voxels whose weight is non-zero; all ``(0, 0)`` when there are none."""
    return extents_box(line_extents(vol, weights))


@nb.njit(cache=True, inline="always")
def _floor_split(pos, den):
    q = (pos + den) // den - 1
    return q, pos - q * den


@nb.njit(cache=True, inline="always")
def _corner(ar, ac, dr, dc):
    ar0 = 65536 - ar
    a11 = (ar * ac) >> 16
    a01 = (ar0 * ac) >> 16
    if dr == 0:
        return a01 if dc == 1 else ar0 - a01
    return a11 if dc == 1 else ar - a11


@nb.njit(cache=True, nogil=True)
def _general(vol, wtab, xi, yi, xj, yj, xk, yk, subx, suby, s, bilinear, fixed, H, W, box, count, sp, dp):
    # one partition (box's slice range) into its private sums sp, dp (float64, or int64 for fixed point)
    i0, i1, j0, j1, k0, k1 = box
    den = np.int64(s) << (FRAC_BITS + 1)
    hx = H if bilinear == 0 else H - 1
    wy = W if bilinear == 0 else W - 1
    xoff = np.int64(s * hx) << FRAC_BITS
    yoff = np.int64(s * wy) << FRAC_BITS
    nsub = subx.shape[0]
    # unsigned indices wherever the index is known to be >= 0: no wraparound code (see _line_sd)
    for i in range(i0, i1):
        for j in range(j0, j1):
            line = vol[i, j]
            bxij = xi[i] + xj[j]
            byij = yi[i] + yj[j]
            for k in range(k0, k1):
                uk = np.uint64(k)
                wv = wtab[line[uk]]
                if count == 0 and wv == 0:
                    continue
                bx = s * (bxij + xk[uk]) + xoff
                by = s * (byij + yk[uk]) + yoff
                for m in range(nsub):
                    px = bx + subx[np.uint64(m)]
                    py = by + suby[np.uint64(m)]
                    if bilinear == 0:
                        if px < 0 or py < 0:
                            continue
                        r = px // den
                        c = py // den
                        if r >= H or c >= W:
                            continue
                        b = np.uint64(r * W + c)
                        if fixed:
                            sp[b] += wv * 65536
                            if count != 0:
                                dp[b] += 65536
                        else:
                            sp[b] += wv
                            if count != 0:
                                dp[b] += 1.0
                    else:
                        if px < -den or py < -den:
                            continue
                        r0, remr = _floor_split(px, den)
                        c0, remc = _floor_split(py, den)
                        if fixed:
                            ar = (remr * 65536) // den
                            ac = (remc * 65536) // den
                        else:
                            fr = np.float64(remr) / np.float64(den)
                            fc = np.float64(remc) / np.float64(den)
                        for dr in range(2):
                            rr = r0 + dr
                            if rr < 0 or rr >= H:
                                continue
                            for dc in range(2):
                                cc = c0 + dc
                                if cc < 0 or cc >= W:
                                    continue
                                b = np.uint64(rr * W + cc)
                                if fixed:
                                    a = _corner(ar, ac, dr, dc)
                                    if a > 0:
                                        sp[b] += wv * a
                                        if count != 0:
                                            dp[b] += a
                                else:
                                    a = (1.0 - fr if dr == 0 else fr) * (1.0 - fc if dc == 0 else fc)
                                    if a > 0.0:
                                        sp[b] += a * wv
                                        if count != 0:
                                            dp[b] += a


#: Sub-voxel visits per partition and round of the general path of :func:`accumulate` (about 0.1 to 0.3 s
#: of work on one core), so that Ctrl-C lands between rounds.
ROUND_VISITS = 4_000_000


def accumulate(
    vol: np.ndarray,
    wtab: np.ndarray,
    q: np.ndarray,
    detector_shape: tuple,
    nchunks: int | None = None,
    *,
    method: str = "direct",
    count: bool = True,
    box=None,
    splat: str = "nearest",
    supersample: int = 1,
    dtype=np.float32,
    ext: np.ndarray | None = None,
    round_visits: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Flat ``S`` and ``D`` of one view; see :func:`synxray.kernels.project_warp.accumulate`.

    Parameters
    ----------
    vol : ndarray (n, h, w) uint8, C order
    wtab : ndarray (256,)
        float32/float64 ``w(g)``, or int64 ``round(w * 2**16)`` for ``fixed``.
    q : ndarray (2, 3) int64
        :func:`synxray.kernels.fixed_point.fixed_matrix`; nearest mode needs ``q[0, 1] == 0``
        (true for every ``M = Rx Ry``).
    detector_shape : (H, W)
    nchunks : int, optional
        Partitions, one thread each (default :func:`synxray.kernels.threads.resolve_threads`).
    method : {"direct", "lines", "splat", "fixed"}
        ``direct``/``lines``: nearest, float32 S and int32 D (the thesis-exact
        default, line-wise); ``splat``: float sums of ``dtype`` (bilinear and/or
        supersampled); ``fixed``: int64, units as in the Warp kernel.
    count : bool
        Accumulate D; when False only S (zero-weight voxels skipped; D comes back zero).
    box : ((i0, i1), (j0, j1), (k0, k1)), optional
        Half-open sub-box to visit.
    ext : ndarray (n, h, 2) int32, optional
        Per-line extents from :func:`line_extents`; a nearest S-only pass reads
        only inside them.
    round_visits : int, optional
        ``splat``/``fixed`` (the general path): sub-voxel visits per partition
        and round (default :data:`ROUND_VISITS`; 0 = one call).  Each round adds
        the next slices of every partition into the same sums in the same
        order, so the result is bit for bit the one-call one; between rounds
        control returns to Python, so Ctrl-C takes effect within a round.

    Float sums are formed in float64 per partition and rounded to ``dtype``
    once, at the end.
    """
    H, W = (int(v) for v in detector_shape)
    n, h, w = vol.shape
    parts = partition(n, resolve_threads(nchunks))
    if box is None:
        box = ((0, n), (0, h), (0, w))
    terms = axis_terms(q, vol.shape)
    if method in ("direct", "lines"):
        if q[0, 1] != 0:
            raise ValueError("line-wise binning needs q[0, 1] == 0 (every M = Rx(tx) @ Ry(ty) has it)")
        return _accumulate_lines(vol, wtab, q, (H, W), parts, box, terms, count, ext)
    if method not in ("splat", "fixed"):
        raise ValueError(f"unknown method {method!r}; choose one of direct, lines, splat, fixed")
    if method == "splat" and splat == "bilinear" and int(supersample) == 1 and q[0, 1] == 0:
        return _accumulate_rows_bilinear(vol, wtab, q, (H, W), parts, box, terms, count, dtype)
    return _accumulate_general(
        vol, wtab, q, (H, W), parts, box, terms, method, count, splat, supersample, dtype, round_visits
    )


def _sub_box(box, lo, hi) -> np.ndarray:
    """``box`` cut to slices ``lo .. hi`` along axis 0, int64 ``[i0, i1, j0, j1, k0, k1]``."""
    (i0, i1), (j0, j1), (k0, k1) = box
    return np.array([max(i0, lo), min(i1, hi), j0, j1, k0, k1], dtype=np.int64)


def _accumulate_lines(vol, wtab, q, hw, parts, box, terms, count, ext):
    """Nearest binning line by line (``direct``/``lines``): float32 ``S`` and int32 ``D``."""
    H, W = hw
    w = vol.shape[2]
    xi, yi, xj, yj, _xk, _yk = terms
    w64 = np.asarray(wtab, dtype=np.float64)
    use_ext = ext is not None and not count
    ext_arr = ext if use_ext else np.zeros((1, 1, 2), np.int32)
    dy = np.int64(2 * int(q[1, 1]))
    y0 = np.int64(-int(q[1, 1]) * (w - 1))

    def one(p, lo, hi):
        S = np.zeros(H * W, dtype=np.float64)
        D = np.zeros(H * W if count else 1, dtype=np.int32)
        _rows(vol, w64, xi, yi, xj, yj, dy, y0, H, W, _sub_box(box, lo, hi), ext_arr, use_ext, int(count), S, D)
        return S, D

    res = run_parts(one, parts)
    S = reduce_in_order([r[0] for r in res], out=np.empty(H * W, np.float32))
    D = reduce_in_order([r[1] for r in res]) if count else np.zeros(H * W, np.int32)
    return S, D


def _accumulate_rows_bilinear(vol, wtab, q, hw, parts, box, terms, count, dtype):
    """The bilinear splat without supersampling, row by row: float sums of ``dtype``."""
    H, W = hw
    w = vol.shape[2]
    xi, yi, xj, yj, _xk, _yk = terms
    w64 = np.asarray(wtab, dtype=np.float64)
    dy = np.int64(2 * int(q[1, 1]))
    y0 = np.int64(-int(q[1, 1]) * (w - 1))

    def one(p, lo, hi):
        sp = np.zeros(H * W)
        dp = np.zeros(H * W if count else 1)
        _rows_bilinear(vol, w64, xi, yi, xj, yj, dy, y0, H, W, _sub_box(box, lo, hi), int(count), sp, dp)
        return sp, dp

    res = run_parts(one, parts)
    S = reduce_in_order([r[0] for r in res], out=np.empty(H * W, dtype))
    D = reduce_in_order([r[1] for r in res], out=np.empty(H * W, dtype)) if count else np.zeros(H * W, dtype)
    return S, D


def _accumulate_general(vol, wtab, q, hw, parts, box, terms, method, count, splat, supersample, dtype, round_visits):
    """Any splat and supersampling (``splat``), or int64 fixed point (``fixed``), in rounds of visits."""
    H, W = hw
    (i0, i1), (j0, j1), (k0, k1) = box
    xi, yi, xj, yj, xk, yk = terms
    fixed = method == "fixed"
    acc = np.int64 if fixed else np.float64
    out_dtype = np.int64 if fixed else dtype
    subx, suby = sub_terms(q, int(supersample))
    sums = [(np.zeros(H * W, dtype=acc), np.zeros(H * W, dtype=acc)) for _ in parts]
    longest = max(hi - lo for lo, hi in parts)
    visits = ROUND_VISITS if round_visits is None else int(round_visits)
    step = longest if visits <= 0 else max(1, visits // max(1, (j1 - j0) * (k1 - k0) * int(supersample) ** 3))
    for r0 in range(0, max(longest, 1), step):

        def one(p, lo, hi, r0=r0):
            a, b = max(i0, lo + r0), min(i1, hi, lo + r0 + step)
            if a < b:
                _general(
                    vol,
                    wtab,
                    xi,
                    yi,
                    xj,
                    yj,
                    xk,
                    yk,
                    subx,
                    suby,
                    np.int64(supersample),
                    int(splat == "bilinear"),
                    fixed,
                    H,
                    W,
                    np.array([a, b, j0, j1, k0, k1], dtype=np.int64),
                    int(count),
                    *sums[p],
                )

        run_parts(one, parts)  # a KeyboardInterrupt pending since the last round is raised on return
    S = reduce_in_order([s[0] for s in sums], out=np.empty(H * W, out_dtype))
    D = reduce_in_order([s[1] for s in sums], out=np.empty(H * W, out_dtype))
    return S, D


@nb.njit(cache=True, nogil=True)
def _intensity(S, D, lam, out):
    flat = out.reshape(-1)
    for t in range(flat.size):
        d = D[t]
        flat[t] = lam * S[t] / np.float32(d) if d > 0 else np.float32(0.0)


@nb.njit(cache=True, nogil=True)
def _intensity_ratio(S, D, scale, out):
    flat = out.reshape(-1)
    for t in range(flat.size):
        d = np.float64(D[t])
        flat[t] = np.float32(scale * np.float64(S[t]) / d) if d > 0.0 else np.float32(0.0)


def intensity(S: np.ndarray, D: np.ndarray, lam: float, out: np.ndarray, scale: float | None = None) -> None:
    """``out[r, c] = lam * S / D`` in float32, 0 where ``D == 0``; see the Warp ``intensity``."""
    if S.dtype == np.float32 and D.dtype == np.int32 and scale is None:
        _intensity(S, D, np.float32(lam), out)
    else:
        _intensity_ratio(S, D, float(lam if scale is None else scale), out)

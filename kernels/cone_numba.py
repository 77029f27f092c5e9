"""Numba implementation of the C-arm projector: the cross-check of :mod:`synxray.kernels.cone_warp`.

Same functions and arguments (NumPy arrays instead of Warp arrays), a
different formulation: the sub-voxel slices are split into one chunk per
thread, each chunk splats into a private accumulator, and the private arrays
are summed at the end (no atomics).  The projective map is the same sum of
per-axis float64 terms, added in the same order, so nearest bins agree
exactly with the Warp kernels; float32 sums agree to rounding of a different
summation order.  Splat modes, footprints and the padding are described in
:mod:`synxray.kernels.cone_warp`.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = [
    "PAD",
    "MAX_FOOTPRINT",
    "accumulate_counts",
    "accumulate_weights",
    "accumulate_attenuation",
    "finish_lut",
    "finish_attenuation",
    "accumulator_size",
    "upload_tables",
]

#: Pixels of padding per side of the private accumulators (bilinear reaches one pixel out).
PAD = 2
#: Largest area footprint (pixels per axis) the area splat spreads a sub-voxel over; wider ones are clipped.
MAX_FOOTPRINT = 4.0


@nb.njit(inline="always", nogil=True)
def _floor(x):
    # floor of a float well inside the int64 range, as a float: Numba calls libm for math.floor (a function
    # call per voxel, most of the splat's time), while int() truncates in one instruction
    t = np.float64(np.int64(x))
    return t - 1.0 if x < t else t


@nb.njit(inline="always", nogil=True)
def _splat(out, r, c, inv, val, H, W, mode, ar, ac):
    # out is padded by PAD pixels on every side, (H + 2 PAD) x (W + 2 PAD)
    Wp = W + 2 * PAD
    if mode == 0:
        # floor(x) >= 0 and < H exactly when x >= 0 and x < H; there int() is the floor
        rr = r + 0.5
        cr = c + 0.5
        if rr >= 0.0 and cr >= 0.0 and rr < H and cr < W:
            out[np.uint64((int(rr) + PAD) * Wp + int(cr) + PAD)] += val
        return
    if mode == 1:
        if r >= -1.0 and c >= -1.0 and r < H and c < W:
            rf = _floor(r)
            cf = _floor(c)
            fr = np.float32(r - rf)
            fc = np.float32(c - cf)
            b = np.uint64((int(rf) + PAD) * Wp + int(cf) + PAD)
            u1 = np.uint64(1)
            uw = np.uint64(Wp)
            one = np.float32(1.0)
            top = val * (one - fr)
            bot = val * fr
            out[b] += top * (one - fc)
            out[b + u1] += top * fc
            out[b + uw] += bot * (one - fc)
            out[b + uw + u1] += bot * fc
        return
    # area: the sub-voxel's footprint, a box of wr x wc pixels (at most MAX_FOOTPRINT), integrated
    # over every pixel it covers (no padding needed: the range is clipped to the detector)
    wr = min(max(ar * inv, 1e-6), MAX_FOOTPRINT)
    wc = min(max(ac * inv, 1e-6), MAX_FOOTPRINT)
    if wr <= 2.0 and wc <= 2.0:
        # common case: the footprint lies in pixels q - 1, q, q + 1 of each axis (q holds the
        # centre); nine unconditional taps, zero weights and the padding absorb the rest
        # floor(x) in [-1, H] exactly when x in [-1, H + 1)
        rr = r + 0.5
        cr = c + 0.5
        if not (rr >= -1.0 and cr >= -1.0 and rr < H + 1.0 and cr < W + 1.0):
            return
        qr = _floor(rr)
        qc = _floor(cr)
        ir = 1.0 / wr
        ic = 1.0 / wc
        lr = r - 0.5 * wr
        lc = c - 0.5 * wc
        r0 = min(max((qr - 0.5 - lr) * ir, 0.0), 1.0)
        r1 = min(max((qr + 0.5 - lr) * ir, 0.0), 1.0)
        c0 = min(max((qc - 0.5 - lc) * ic, 0.0), 1.0)
        c1 = min(max((qc + 0.5 - lc) * ic, 0.0), 1.0)
        # top-left tap of the 3 x 3 block; >= 0 since qr, qc >= -1 and PAD = 2
        b = np.uint64((int(qr) + PAD - 1) * Wp + int(qc) + PAD - 1)
        u1 = np.uint64(1)
        u2 = np.uint64(2)
        uw = np.uint64(Wp)
        v0 = val * r0
        v1 = val * (r1 - r0)
        v2 = val * (1.0 - r1)
        k0, k1, k2 = c0, c1 - c0, 1.0 - c1
        out[b] += np.float32(v0 * k0)
        out[b + u1] += np.float32(v0 * k1)
        out[b + u2] += np.float32(v0 * k2)
        b += uw
        out[b] += np.float32(v1 * k0)
        out[b + u1] += np.float32(v1 * k1)
        out[b + u2] += np.float32(v1 * k2)
        b += uw
        out[b] += np.float32(v2 * k0)
        out[b + u1] += np.float32(v2 * k1)
        out[b + u2] += np.float32(v2 * k2)
        return
    lr, hr = r - 0.5 * wr, r + 0.5 * wr
    lc, hc = c - 0.5 * wc, c + 0.5 * wc
    p0 = max(math.floor(lr + 0.5), 0.0)
    p1 = min(math.floor(hr + 0.5), H - 1.0)
    q0 = max(math.floor(lc + 0.5), 0.0)
    q1 = min(math.floor(hc + 0.5), W - 1.0)
    if p0 > p1 or q0 > q1:
        return
    sr = val / (wr * wc)
    for pr in range(int(p0), int(p1) + 1):
        a = (min(hr, pr + 0.5) - max(lr, pr - 0.5)) * sr
        row = (pr + PAD) * Wp + PAD
        for pc in range(int(q0), int(q1) + 1):
            out[np.uint64(row + pc)] += np.float32(a * (min(hc, pc + 0.5) - max(lc, pc - 0.5)))


@nb.njit(cache=True, nogil=True)
def _crop_sum(priv, H, W):
    # sum the private padded accumulators (in chunk order) and drop the border
    out = np.zeros(H * W, dtype=np.float32)
    Wp = W + 2 * PAD
    for ch in range(priv.shape[0]):
        for r in range(H):
            for c in range(W):
                out[r * W + c] += priv[ch, (r + PAD) * Wp + c + PAD]
    return out


@nb.njit(parallel=True, cache=True, nogil=True)
def _counts(shape, t0, t1, t2, s0, s1, s2, H, W, mode, ar, ac, wscale, nchunks, fast):
    n, h, w = shape
    ns, hs, ws = n * s0, h * s1, w * s2
    dp = np.zeros((nchunks, (H + 2 * PAD) * (W + 2 * PAD)), dtype=np.float32)
    per = (ns + nchunks - 1) // nchunks
    area1 = fast and mode == 2 and s2 == 1
    # the four-tap line of the weights pass with weight 1: a line of gray 1 through the table (0, 1)
    ones = np.ones(ws, dtype=np.uint8)
    unit = np.array([0.0, 1.0], dtype=np.float32)
    t2x, t2y, t2z = t2[:, 0].copy(), t2[:, 1].copy(), t2[:, 2].copy()
    for ch in nb.prange(nchunks):
        D = dp[ch]
        for I in range(ch * per, min(ns, (ch + 1) * per)):
            for J in range(hs):
                b0 = t0[I, 0] + t1[J, 0]
                b1 = t0[I, 1] + t1[J, 1]
                b2 = t0[I, 2] + t1[J, 2]
                if area1:
                    _line_weights_area(ones, unit, D, t2x, t2y, t2z, b0, b1, b2, 0, ws, H, W, ar, ac, wscale)
                    continue
                for K in range(ws):
                    d = b2 + t2[K, 2]
                    if d <= 0.0:
                        continue
                    inv = 1.0 / d
                    fw = np.float32(wscale * inv * inv)
                    _splat(D, (b0 + t2[K, 0]) * inv, (b1 + t2[K, 1]) * inv, inv, fw, H, W, mode, ar, ac)
    return _crop_sum(dp, H, W)


# Nearest without sub-voxels (the thesis mode and the fastest C-arm view) runs each line in a small
# function with unsigned indices: Numba emits negative-index wraparound code for every signed
# index, and in the big loop nest the array pointers were reloaded per voxel (the fix of the
# parallel line kernel, kernels/project_numba.py).  Same voxels, order and float operations, so the
# sums are unchanged bit for bit.  The general splat keeps the inline loops: moved into a line
# function it ran 10-30% slower with sub-voxels (bench/RESULTS.md, C-arm rates).
@nb.njit(inline="always", nogil=True)
def _nearest_bin(b0, b1, b2, x, y, z, Hf, Wf, Wp):
    # mode 0 of _splat for one sub-voxel at line offset (x, y, z): (flat padded index or -1, 1 / depth)
    d = b2 + z
    if d <= 0.0:
        return -1, 0.0
    inv = 1.0 / d
    rf = (b0 + x) * inv + 0.5
    cf = (b1 + y) * inv + 0.5
    if rf >= 0.0 and cf >= 0.0 and rf < Hf and cf < Wf:  # as mode 0 of _splat: int() is the floor here
        return (int(rf) + PAD) * Wp + int(cf) + PAD, inv
    return -1, inv


@nb.njit(cache=True, nogil=True, inline="never")
def _line_weights_nearest(line, wtab, out, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W, wscale):
    # the weights loop of one line for mode 0 without sub-voxels, the bin test and store written out
    # (a third faster than the general splat call, which LLVM did not specialise here)
    Hf, Wf, Wp = np.float64(H), np.float64(W), W + 2 * PAD
    for k in range(np.uint64(ka), np.uint64(kb)):
        g = wtab[line[k]]
        if g == 0.0:
            continue
        idx, inv = _nearest_bin(b0, b1, b2, t2x[k], t2y[k], t2z[k], Hf, Wf, Wp)
        if idx >= 0:
            out[np.uint64(idx)] += g * np.float32(wscale * inv * inv)


@nb.njit(cache=True, nogil=True, inline="never")
def _line_attenuation_nearest(line, out, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W):
    # the attenuation loop of one line, as _line_weights_nearest
    Hf, Wf, Wp = np.float64(H), np.float64(W), W + 2 * PAD
    for k in range(np.uint64(ka), np.uint64(kb)):
        v = line[k]
        if v == 0.0:
            continue
        idx, inv = _nearest_bin(b0, b1, b2, t2x[k], t2y[k], t2z[k], Hf, Wf, Wp)
        if idx >= 0:
            out[np.uint64(idx)] += v * np.float32(inv * inv)


@nb.njit(cache=True, nogil=True, inline="never")
def _line_weights_area(line, wtab, out, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W, ar, ac, wscale):
    # the area splat of one line without sub-voxels, for footprints of at most one pixel per axis: the box then
    # covers pixels q and q + 1 of each axis (q = floor(x - w / 2 + 1 / 2)), four taps, and the taps of
    # consecutive voxels that share q are summed in registers and stored once (a voxel is a third of a pixel at
    # the serve's pitch: most neighbours share their 2 x 2 block).  Positions and overlaps in float64 (an
    # overlap of a thousandth of a pixel at the silhouette lost a tenth of its value in float32), the sums in
    # float32.  A wider footprint (a voxel near the source) takes the general splat.
    Wp = W + 2 * PAD
    Hf, Wf = np.float64(H), np.float64(W)
    iar, iac = 1.0 / ar, 1.0 / ac
    zero = np.float32(0.0)
    cur = np.uint64(0)
    have = False
    a00 = a01 = a10 = a11 = zero
    for k in range(np.uint64(ka), np.uint64(kb)):
        g = wtab[line[k]]
        if g == zero:
            continue
        d = b2 + t2z[k]
        if not d > 0.0:
            continue
        inv = 1.0 / d
        wr = ar * inv
        wc = ac * inv
        r = (b0 + t2x[k]) * inv
        c = (b1 + t2y[k]) * inv
        if wr > 1.0 or wc > 1.0:
            _splat(out, r, c, inv, g * np.float32(wscale * inv * inv), H, W, 2, ar, ac)
            continue
        tr = r - 0.5 * wr + 0.5
        tc = c - 0.5 * wc + 0.5
        # q in [-1, H - 1]: the block (q, q + 1) meets the detector; there int() with the test is the floor
        if not (tr >= -1.0 and tc >= -1.0 and tr < Hf and tc < Wf):
            continue
        qr = _floor(tr)
        qc = _floor(tc)
        fr = np.float32(max(tr - qr + wr - 1.0, 0.0) * d * iar)
        fc = np.float32(max(tc - qc + wc - 1.0, 0.0) * d * iac)
        idx = np.uint64((np.int64(qr) + PAD) * Wp + np.int64(qc) + PAD)
        if idx != cur or not have:
            if have:
                out[cur] += a00
                out[cur + np.uint64(1)] += a01
                out[cur + np.uint64(Wp)] += a10
                out[cur + np.uint64(Wp + 1)] += a11
            cur = idx
            have = True
            a00 = a01 = a10 = a11 = zero
        v = g * np.float32(wscale * inv * inv)
        top = v * (np.float32(1.0) - fr)
        bot = v * fr
        a00 += top * (np.float32(1.0) - fc)
        a01 += top * fc
        a10 += bot * (np.float32(1.0) - fc)
        a11 += bot * fc
    if have:
        out[cur] += a00
        out[cur + np.uint64(1)] += a01
        out[cur + np.uint64(Wp)] += a10
        out[cur + np.uint64(Wp + 1)] += a11


@nb.njit(parallel=True, cache=True, nogil=True)
def _weights(gray, extents, wtab, t0, t1, t2, s0, s1, s2, H, W, mode, ar, ac, wscale, nchunks, fast):
    n, h, w = gray.shape
    ns, hs = n * s0, h * s1
    sp = np.zeros((nchunks, (H + 2 * PAD) * (W + 2 * PAD)), dtype=np.float32)
    t2x, t2y, t2z = t2[:, 0].copy(), t2[:, 1].copy(), t2[:, 2].copy()
    nearest = mode == 0 and s2 == 1
    area1 = fast and mode == 2 and s2 == 1
    per = (ns + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        S = sp[ch]
        for I in range(ch * per, min(ns, (ch + 1) * per)):
            i = I // s0
            for J in range(hs):
                j = J // s1
                line = i * h + j
                ka, kb = extents[line, 0], extents[line, 1]
                if ka >= kb:
                    continue
                b0, b1, b2 = t0[I, 0] + t1[J, 0], t0[I, 1] + t1[J, 1], t0[I, 2] + t1[J, 2]
                if nearest:
                    _line_weights_nearest(gray[i, j], wtab, S, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W, wscale)
                    continue
                if area1:
                    _line_weights_area(gray[i, j], wtab, S, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W, ar, ac, wscale)
                    continue
                for k in range(ka, kb):
                    g = wtab[gray[i, j, k]]
                    if g == 0.0:
                        continue
                    for K in range(k * s2, (k + 1) * s2):
                        d = b2 + t2z[K]
                        if d <= 0.0:
                            continue
                        inv = 1.0 / d
                        fw = np.float32(wscale * inv * inv)
                        _splat(S, (b0 + t2x[K]) * inv, (b1 + t2y[K]) * inv, inv, g * fw, H, W, mode, ar, ac)
    return _crop_sum(sp, H, W)


@nb.njit(parallel=True, cache=True, nogil=True)
def _attenuation(mu, extents, t0, t1, t2, s0, s1, s2, H, W, mode, ar, ac, nchunks):
    n, h, w = mu.shape
    ns, hs = n * s0, h * s1
    ap = np.zeros((nchunks, (H + 2 * PAD) * (W + 2 * PAD)), dtype=np.float32)
    t2x, t2y, t2z = t2[:, 0].copy(), t2[:, 1].copy(), t2[:, 2].copy()
    nearest = mode == 0 and s2 == 1
    per = (ns + nchunks - 1) // nchunks
    for ch in nb.prange(nchunks):
        A = ap[ch]
        for I in range(ch * per, min(ns, (ch + 1) * per)):
            i = I // s0
            for J in range(hs):
                j = J // s1
                line = i * h + j
                ka, kb = extents[line, 0], extents[line, 1]
                if ka >= kb:
                    continue
                b0, b1, b2 = t0[I, 0] + t1[J, 0], t0[I, 1] + t1[J, 1], t0[I, 2] + t1[J, 2]
                if nearest:
                    _line_attenuation_nearest(mu[i, j], A, t2x, t2y, t2z, b0, b1, b2, ka, kb, H, W)
                    continue
                for k in range(ka, kb):
                    v = mu[i, j, k]
                    if v == 0.0:
                        continue
                    for K in range(k * s2, (k + 1) * s2):
                        d = b2 + t2z[K]
                        if d <= 0.0:
                            continue
                        inv = 1.0 / d
                        _splat(
                            A,
                            (b0 + t2x[K]) * inv,
                            (b1 + t2y[K]) * inv,
                            inv,
                            v * np.float32(inv * inv),
                            H,
                            W,
                            mode,
                            ar,
                            ac,
                        )
    return _crop_sum(ap, H, W)


def _chunks(ns: int) -> int:
    return int(max(1, min(nb.get_num_threads() * 2, ns)))


def accumulator_size(detector_shape) -> int:
    """Length of the flat accumulators this backend fills: ``H * W`` (the padding stays private)."""
    return int(detector_shape[0]) * int(detector_shape[1])


def _args(supersample, detector_shape, footprint):
    s0, s1, s2 = (int(s) for s in supersample)
    H, W = (int(v) for v in detector_shape)
    ar, ac = (float(v) for v in footprint)
    return s0, s1, s2, H, W, ar, ac


def accumulate_counts(tables, supersample, shape, detector_shape, mode, footprint, wscale, D, fast=False) -> None:
    """Fill flat float32 ``D`` (H * W,) with the footprint weights of every sub-voxel of a ``shape`` box.

    See :func:`synxray.kernels.cone_warp.accumulate_counts`; ``D`` is overwritten.  ``fast``: the four-tap
    pass of :func:`accumulate_weights` (area splat, no split along axis 2).
    """
    s0, s1, s2, H, W, ar, ac = _args(supersample, detector_shape, footprint)
    n, h, w = (int(v) for v in shape)
    D[:] = _counts((n, h, w), *tables, s0, s1, s2, H, W, int(mode), ar, ac, float(wscale), _chunks(n * s0), bool(fast))


def accumulate_weights(
    gray, extents, wtab, tables, supersample, shape, detector_shape, mode, footprint, wscale, S, fast=False
) -> None:
    """Fill flat float32 ``S`` (H * W,) with one view's ``w(g) f`` (overwritten); see :mod:`.cone_warp`.

    ``gray`` may be flat or (n, h, w) uint8; ``tables`` NumPy float64 (L, 3).  ``fast=True`` (area splat, no
    split along axis 2): footprints up to one pixel with four taps, the taps of neighbours that share a pixel
    block summed in float32 before the store; the same splat to float32 rounding (relative 1e-5 of ``S`` on
    the chest CT), not the same bits.
    """
    s0, s1, s2, H, W, ar, ac = _args(supersample, detector_shape, footprint)
    n, h, w = shape
    S[:] = _weights(
        np.asarray(gray).reshape(n, h, w),
        extents,
        wtab,
        *tables,
        s0,
        s1,
        s2,
        H,
        W,
        int(mode),
        ar,
        ac,
        float(wscale),
        _chunks(n * s0),
        bool(fast),
    )


def accumulate_attenuation(mu, extents, tables, supersample, shape, detector_shape, mode, footprint, A) -> None:
    """Fill flat float32 ``A`` with one view's ``mu / d**2`` (overwritten); see :mod:`.cone_warp`."""
    s0, s1, s2, H, W, ar, ac = _args(supersample, detector_shape, footprint)
    n, h, w = shape
    A[:] = _attenuation(
        np.asarray(mu).reshape(n, h, w), extents, *tables, s0, s1, s2, H, W, int(mode), ar, ac, _chunks(n * s0)
    )


@nb.njit(cache=True, nogil=True)
def _finish_lut(S, D, lam, extra, image):
    for t in range(image.size):
        d = D[t]
        v = lam * S[t] / d if d > 0 else np.float32(0.0)
        e = extra[t]
        if e > 0:
            a = np.float32(1.0) - np.float32(math.exp(-e))
            v = v * (np.float32(1.0) - a) + np.float32(255.0) * a
        image[t] = v


def finish_lut(S, D, lam, detector_shape, extra, image) -> None:
    """``image = lam * S / D`` (0 where ``D == 0``), then the needle composite; all flat float32."""
    _finish_lut(S, D, np.float32(lam), extra, image)


def finish_attenuation(A, scale, detector_shape, extra, image, integral) -> None:
    """``integral = A * scale + extra`` and ``image = exp(-integral)``; all flat float32."""
    np.multiply(A, scale, out=integral)
    integral += extra
    np.exp(-integral, out=image)


def upload_tables(tables, device="cpu") -> tuple:
    """The tables as C-contiguous float64 NumPy arrays (the Numba backend's 'device' is the host)."""
    return tuple(np.ascontiguousarray(t, dtype=np.float64) for t in tables)

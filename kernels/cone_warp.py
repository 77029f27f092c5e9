"""Warp kernels of the C-arm projector: voxel-driven splatting with the perspective divide.

Every (sub-)voxel centre is mapped by the 3x4 projective matrix of
:meth:`synxray.carm.Geometry.matrix`, evaluated as the sum of three per-axis
float64 terms (:func:`synxray.carm.splat.axis_tables`), then divided by its depth
``d``.  One thread walks one line of sub-voxels along the contiguous column
axis.  Passes:

counts (``lut``)
    ``D[bin] += f`` for every sub-voxel of the box, air included, with the
    footprint weight ``f = wscale / d**2`` (``(sid / d)**2`` in the cone beam,
    1 for parallel: the thesis's count, SPEC 4).  It depends on the geometry
    only, so the caller caches it.
weights (``lut``)
    ``S[bin] += w(g) f`` over the non-air extent of each line, skipping
    ``w(g) == 0``.
attenuation
    ``A[bin] += mu / d**2`` over the non-air extent of each line; the
    finishing pass multiplies by the sub-voxel volume and divides by the
    pixel factor of :meth:`synxray.carm.Geometry.pixel_factor`, which gives
    ``sum mu * step`` along the pixel's ray.

Splat modes (``mode``): 0 ``nearest`` (the bin ``floor(row + 0.5)``, the
thesis), 1 ``bilinear`` (weights over the 4 nearest pixels: a one-pixel
tent), 2 ``area`` (the sub-voxel's footprint, a box ``ar / d`` by ``ac / d``
pixels, at most :data:`MAX_FOOTPRINT` per axis, integrated over the pixels it
covers).  The area
footprints of a lattice of sub-voxels tile the detector without gaps or
overlaps at every depth, so, unlike a tent whose width does not match the
projected voxel pitch, it draws no beat pattern (the cross through the
principal point where all depths are in phase).

The accumulators are padded by :data:`PAD` pixels per side, so no tap needs
a bounds test.  A launch covers a range ``[I0, I1)`` of sub-voxel slices; on
the CPU the launchers split the slices into fixed parts
(:mod:`synxray.kernels.threads`), run each part on its own thread into its
own accumulator and add them in part order (Warp's CPU launch is one core;
it releases the GIL), so results do not depend on timing.  On CUDA one launch
with atomic adds.  Coordinates are float64 and the three terms are added in
one fixed order with no multiplications, so nearest bins agree exactly with
:mod:`synxray.kernels.cone_numba`; accumulators are float32.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from synxray.kernels import threads as _threads

__all__ = [
    "PAD",
    "MAX_FOOTPRINT",
    "ConePlan",
    "plan",
    "accumulate_counts",
    "accumulate_weights",
    "accumulate_attenuation",
    "finish_lut",
    "finish_attenuation",
    "accumulator_size",
    "upload_tables",
]

wp.set_module_options({"enable_backward": False})

#: Pixels of padding per side of the accumulators (bilinear reaches one pixel out).
PAD = wp.constant(2)
#: Largest area footprint (pixels per axis) the area splat spreads a sub-voxel over; wider ones are clipped.
MAX_FOOTPRINT = wp.constant(4.0)


@wp.struct
class ConePlan:
    # sub-voxels per voxel along axes 0, 1, 2
    s0: int
    s1: int
    s2: int
    # volume rows and columns (voxels), sub-voxel rows and columns
    h: int
    w: int
    hs: int
    ws: int
    # first sub-voxel slice of the launch
    I0: int
    # detector rows and columns
    rows: int
    cols: int
    # 0 nearest, 1 bilinear, 2 area
    mode: int
    # area footprint in pixels at depth 1 (pixels * mm): rows, columns
    ar: wp.float64
    ac: wp.float64
    # lut model: footprint weight wscale / d**2
    wscale: wp.float64


def plan(shape, supersample, detector_shape, mode, footprint=(1.0, 1.0), wscale=1.0, I0=0, I1=None):
    """Kernel parameters and the thread count (sub-voxel lines ``(I1 - I0) * h s1``)."""
    p = ConePlan()
    p.s0, p.s1, p.s2 = (int(s) for s in supersample)
    p.h, p.w = int(shape[1]), int(shape[2])
    p.hs, p.ws = p.h * p.s1, p.w * p.s2
    p.I0 = int(I0)
    p.rows, p.cols = (int(v) for v in detector_shape)
    p.mode = int(mode)
    p.ar, p.ac = (wp.float64(float(v)) for v in footprint)
    p.wscale = wp.float64(wscale)
    I1 = int(shape[0]) * p.s0 if I1 is None else int(I1)
    return p, (I1 - p.I0) * p.hs


@wp.func
def _cl(x: wp.float64):
    return wp.min(wp.max(x, wp.float64(0.0)), wp.float64(1.0))


@wp.func
def _area3(
    out: wp.array(dtype=wp.float32),
    r: wp.float64,
    c: wp.float64,
    wr: wp.float64,
    wc: wp.float64,
    val: wp.float32,
    p: ConePlan,
):
    # footprint of at most 2 x 2 pixels: it lies in pixels q - 1, q, q + 1 of each axis (q holds
    # the centre); nine taps, zero weights and the padding absorb the rest
    half = wp.float64(0.5)
    one = wp.float64(1.0)
    qr = wp.floor(r + half)
    qc = wp.floor(c + half)
    if qr >= wp.float64(-1.0) and qc >= wp.float64(-1.0) and qr <= wp.float64(p.rows) and qc <= wp.float64(p.cols):
        lr = r - half * wr
        lc = c - half * wc
        r0 = _cl((qr - half - lr) / wr)
        r1 = _cl((qr + half - lr) / wr)
        c0 = _cl((qc - half - lc) / wc)
        c1 = _cl((qc + half - lc) / wc)
        wpad = p.cols + 2 * PAD
        b = (int(qr) + PAD) * wpad + int(qc) + PAD
        v = wp.float64(val)
        v0 = v * r0
        v1 = v * (r1 - r0)
        v2 = v * (one - r1)
        k0 = c0
        k1 = c1 - c0
        k2 = one - c1
        wp.atomic_add(out, b - wpad - 1, wp.float32(v0 * k0))
        wp.atomic_add(out, b - wpad, wp.float32(v0 * k1))
        wp.atomic_add(out, b - wpad + 1, wp.float32(v0 * k2))
        wp.atomic_add(out, b - 1, wp.float32(v1 * k0))
        wp.atomic_add(out, b, wp.float32(v1 * k1))
        wp.atomic_add(out, b + 1, wp.float32(v1 * k2))
        wp.atomic_add(out, b + wpad - 1, wp.float32(v2 * k0))
        wp.atomic_add(out, b + wpad, wp.float32(v2 * k1))
        wp.atomic_add(out, b + wpad + 1, wp.float32(v2 * k2))


@wp.func
def _splat(
    out: wp.array(dtype=wp.float32), r: wp.float64, c: wp.float64, inv: wp.float64, val: wp.float32, p: ConePlan
):
    rows = p.rows
    cols = p.cols
    wpad = cols + 2 * PAD
    if p.mode == 0:
        rf = wp.floor(r + wp.float64(0.5))
        cf = wp.floor(c + wp.float64(0.5))
        if rf >= wp.float64(0.0) and cf >= wp.float64(0.0) and rf < wp.float64(rows) and cf < wp.float64(cols):
            wp.atomic_add(out, (int(rf) + PAD) * wpad + int(cf) + PAD, val)
    elif p.mode == 1:
        rf = wp.floor(r)
        cf = wp.floor(c)
        if rf >= wp.float64(-1.0) and cf >= wp.float64(-1.0) and rf < wp.float64(rows) and cf < wp.float64(cols):
            fr = wp.float32(r - rf)
            fc = wp.float32(c - cf)
            b = (int(rf) + PAD) * wpad + int(cf) + PAD
            one = wp.float32(1.0)
            top = val * (one - fr)
            bot = val * fr
            wp.atomic_add(out, b, top * (one - fc))
            wp.atomic_add(out, b + 1, top * fc)
            wp.atomic_add(out, b + wpad, bot * (one - fc))
            wp.atomic_add(out, b + wpad + 1, bot * fc)
    else:
        # area: the footprint box (at most MAX_FOOTPRINT pixels per axis) integrated over every
        # pixel it covers, the range clipped to the detector
        wr = wp.min(wp.max(p.ar * inv, wp.float64(1e-6)), wp.float64(MAX_FOOTPRINT))
        wc = wp.min(wp.max(p.ac * inv, wp.float64(1e-6)), wp.float64(MAX_FOOTPRINT))
        half = wp.float64(0.5)
        if wr <= wp.float64(2.0) and wc <= wp.float64(2.0):
            _area3(out, r, c, wr, wc, val, p)
            return
        lr = r - half * wr
        hr = r + half * wr
        lc = c - half * wc
        hc = c + half * wc
        p0 = wp.max(int(wp.floor(lr + half)), 0)
        p1 = wp.min(int(wp.floor(hr + half)), rows - 1)
        q0 = wp.max(int(wp.floor(lc + half)), 0)
        q1 = wp.min(int(wp.floor(hc + half)), cols - 1)
        sr = wp.float64(val) / (wr * wc)
        for pr in range(p0, p1 + 1):
            xr = wp.float64(pr)
            a = (wp.min(hr, xr + half) - wp.max(lr, xr - half)) * sr
            row = (pr + PAD) * wpad + PAD
            for pc in range(q0, q1 + 1):
                xc = wp.float64(pc)
                wp.atomic_add(out, row + pc, wp.float32(a * (wp.min(hc, xc + half) - wp.max(lc, xc - half))))


@wp.kernel
def counts_kernel(
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    D: wp.array(dtype=wp.float32),
):
    tid = wp.tid()
    # sub-voxel line (I, J); no volume is read: the counts depend on the geometry only
    I = p.I0 + tid // p.hs
    J = tid - (tid // p.hs) * p.hs
    b = t0[I] + t1[J]
    for K in range(p.ws):
        q = b + t2[K]
        d = q[2]
        if d > wp.float64(0.0):
            inv = wp.float64(1.0) / d
            _splat(D, q[0] * inv, q[1] * inv, inv, wp.float32(p.wscale * inv * inv), p)


@wp.kernel
def weights_kernel(
    gray: wp.array(dtype=wp.uint8),
    extents: wp.array2d(dtype=wp.int32),
    wtab: wp.array(dtype=wp.float32),
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    S: wp.array(dtype=wp.float32),
):
    tid = wp.tid()
    I = p.I0 + tid // p.hs
    J = tid - (tid // p.hs) * p.hs
    line = (I // p.s0) * p.h + J // p.s1
    base = line * p.w
    b = t0[I] + t1[J]
    s2 = p.s2
    for k in range(extents[line, 0], extents[line, 1]):
        g = wtab[int(gray[base + k])]
        if g != wp.float32(0.0):
            for K in range(k * s2, k * s2 + s2):
                q = b + t2[K]
                d = q[2]
                if d > wp.float64(0.0):
                    inv = wp.float64(1.0) / d
                    # footprint weight (sid / d)**2: S / D stays the path-length mean along the ray
                    _splat(S, q[0] * inv, q[1] * inv, inv, g * wp.float32(p.wscale * inv * inv), p)


@wp.func
def _area_line(
    S: wp.array(dtype=wp.float32),
    gray: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float32),
    base: int,
    unit: int,
    b: wp.vec3d,
    t2: wp.array(dtype=wp.vec3d),
    k0: int,
    k1: int,
    p: ConePlan,
):
    # the area splat of voxels k0..k1-1 of one line (no split along axis 2) for footprints up to one pixel per
    # axis: four taps (pixels q, q + 1 of each axis, q = floor(x - w / 2 + 1 / 2)), positions and overlaps in
    # float64, the taps of consecutive voxels that share q summed in float32 registers and added once; a wider
    # footprint takes _splat (cone_numba's rule).  Weight wtab[gray[base + k]], or 1 with unit = 1 (counts)
    half = wp.float64(0.5)
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    iar = one / p.ar
    iac = one / p.ac
    rows = wp.float64(p.rows)
    cols = wp.float64(p.cols)
    wpad = p.cols + 2 * PAD
    cur = int(-1)
    a00 = wp.float32(0.0)
    a01 = wp.float32(0.0)
    a10 = wp.float32(0.0)
    a11 = wp.float32(0.0)
    for k in range(k0, k1):
        g = wp.float32(1.0)
        if unit == 0:
            g = wtab[int(gray[base + k])]
        if g != wp.float32(0.0):
            q = b + t2[k]
            d = q[2]
            if d > zero:
                inv = one / d
                wr = p.ar * inv
                wc = p.ac * inv
                if wr > one or wc > one:
                    _splat(S, q[0] * inv, q[1] * inv, inv, g * wp.float32(p.wscale * inv * inv), p)
                else:
                    tr = q[0] * inv - half * wr + half
                    tc = q[1] * inv - half * wc + half
                    if tr >= -one and tc >= -one and tr < rows and tc < cols:
                        ir = int(tr)
                        ic = int(tc)
                        if tr < wp.float64(ir):
                            ir = ir - 1
                        if tc < wp.float64(ic):
                            ic = ic - 1
                        fr = wp.float32(wp.max(tr - wp.float64(ir) + wr - one, zero) * d * iar)
                        fc = wp.float32(wp.max(tc - wp.float64(ic) + wc - one, zero) * d * iac)
                        idx = (ir + PAD) * wpad + ic + PAD
                        if idx != cur:
                            if cur >= 0:
                                wp.atomic_add(S, cur, a00)
                                wp.atomic_add(S, cur + 1, a01)
                                wp.atomic_add(S, cur + wpad, a10)
                                wp.atomic_add(S, cur + wpad + 1, a11)
                            cur = idx
                            a00 = wp.float32(0.0)
                            a01 = wp.float32(0.0)
                            a10 = wp.float32(0.0)
                            a11 = wp.float32(0.0)
                        v = g * wp.float32(p.wscale * inv * inv)
                        top = v * (wp.float32(1.0) - fr)
                        bot = v * fr
                        a00 += top * (wp.float32(1.0) - fc)
                        a01 += top * fc
                        a10 += bot * (wp.float32(1.0) - fc)
                        a11 += bot * fc
    if cur >= 0:
        wp.atomic_add(S, cur, a00)
        wp.atomic_add(S, cur + 1, a01)
        wp.atomic_add(S, cur + wpad, a10)
        wp.atomic_add(S, cur + wpad + 1, a11)


@wp.kernel
def weights_area_kernel(
    gray: wp.array(dtype=wp.uint8),
    extents: wp.array2d(dtype=wp.int32),
    wtab: wp.array(dtype=wp.float32),
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    S: wp.array(dtype=wp.float32),
):
    # weights_kernel's sums by _area_line (the area splat, no split along axis 2)
    tid = wp.tid()
    I = p.I0 + tid // p.hs
    J = tid - (tid // p.hs) * p.hs
    line = (I // p.s0) * p.h + J // p.s1
    _area_line(S, gray, wtab, line * p.w, 0, t0[I] + t1[J], t2, extents[line, 0], extents[line, 1], p)


@wp.kernel
def counts_area_kernel(
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    gray: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float32),
    p: ConePlan,
    D: wp.array(dtype=wp.float32),
):
    # counts_kernel's sums by _area_line (every voxel of the line, weight 1)
    tid = wp.tid()
    I = p.I0 + tid // p.hs
    J = tid - (tid // p.hs) * p.hs
    _area_line(D, gray, wtab, 0, 1, t0[I] + t1[J], t2, 0, p.ws, p)


@wp.kernel
def attenuation_kernel(
    mu: wp.array(dtype=wp.float32),
    extents: wp.array2d(dtype=wp.int32),
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    A: wp.array(dtype=wp.float32),
):
    tid = wp.tid()
    I = p.I0 + tid // p.hs
    J = tid - (tid // p.hs) * p.hs
    line = (I // p.s0) * p.h + J // p.s1
    base = line * p.w
    b = t0[I] + t1[J]
    # walk only the line's non-air extent
    s2 = p.s2
    for k in range(extents[line, 0], extents[line, 1]):
        v = mu[base + k]
        if v != wp.float32(0.0):
            for K in range(k * s2, k * s2 + s2):
                q = b + t2[K]
                d = q[2]
                if d > wp.float64(0.0):
                    inv = wp.float64(1.0) / d
                    _splat(A, q[0] * inv, q[1] * inv, inv, v * wp.float32(inv * inv), p)


@wp.func
def _padded(t: int, cols: int):
    # flat pixel index -> index in the accumulator padded by PAD pixels per side
    r = t // cols
    return (r + PAD) * (cols + 2 * PAD) + (t - r * cols) + PAD


@wp.kernel
def finish_lut_kernel(
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.float32),
    lam: wp.float32,
    cols: int,
    extra: wp.array(dtype=wp.float32),
    image: wp.array(dtype=wp.float32),
):
    t = wp.tid()
    q = _padded(t, cols)
    d = D[q]
    v = wp.float32(0.0)
    if d > wp.float32(0.0):
        v = lam * S[q] / d
    # needle: alpha = 1 - exp(-mu * chord) toward the bone-bright 255
    e = extra[t]
    if e > wp.float32(0.0):
        a = wp.float32(1.0) - wp.exp(-e)
        v = v * (wp.float32(1.0) - a) + wp.float32(255.0) * a
    image[t] = v


@wp.kernel
def finish_attenuation_kernel(
    A: wp.array(dtype=wp.float32),
    scale: wp.array(dtype=wp.float32),
    cols: int,
    extra: wp.array(dtype=wp.float32),
    image: wp.array(dtype=wp.float32),
    integral: wp.array(dtype=wp.float32),
):
    t = wp.tid()
    li = A[_padded(t, cols)] * scale[t] + extra[t]
    integral[t] = li
    image[t] = wp.exp(-li)


def _check(name, arr, dtype, device):
    if arr.dtype != dtype:
        raise TypeError(f"{name} must be a Warp array of {dtype.__name__}, got {arr.dtype.__name__}")
    if str(arr.device) != str(device):
        raise ValueError(f"{name} is on device {arr.device}, the volume on {device} (they must match)")


def _launch(kernel, inputs_of, shape, supersample, detector_shape, mode, footprint, wscale, out, scratch, dev):
    """Zero ``out`` and fill it: one launch (CUDA, or one part), else one part per scratch array and thread."""
    ns = int(shape[0]) * int(supersample[0])
    parts = _threads.partition(ns, len(scratch) + 1 if (scratch and wp.get_device(dev).is_cpu) else 1)
    if len(parts) <= 1:
        out.zero_()
        if ns:
            p, lines = plan(shape, supersample, detector_shape, mode, footprint, wscale)
            wp.launch(kernel, dim=lines, inputs=[*inputs_of, p, out], device=dev)
        return
    accs = [out] + list(scratch[: len(parts) - 1])
    for a in accs:
        _check("scratch", a, wp.float32, dev)
        if a.shape != out.shape:
            raise ValueError(f"scratch accumulators must match the output ({a.shape} vs {out.shape})")

    def part(i, lo, hi):
        accs[i].zero_()
        p, lines = plan(shape, supersample, detector_shape, mode, footprint, wscale, lo, hi)
        wp.launch(kernel, dim=lines, inputs=[*inputs_of, p, accs[i]], device=dev)
        wp.synchronize_device(dev)

    _threads.run_parts(part, parts)
    host = [a.numpy() for a in accs]  # views on the CPU
    _threads.reduce_in_order(host, out=host[0])


def accumulate_counts(
    tables, supersample, shape, detector_shape, mode, footprint, wscale, D, scratch=(), fast=False
) -> None:
    """Overwrite the flat float32 ``D`` with the footprint weights of every sub-voxel of a ``shape`` box.

    Each sub-voxel adds ``f = wscale / d**2`` (times the splat weight):
    ``wscale = sid**2`` in the cone beam, 1 for parallel (``d = 1``, so
    ``f = 1`` and ``D`` is the thesis's voxel count).

    Parameters
    ----------
    tables : (T0, T1, T2) warp.array of vec3d
        From :func:`synxray.carm.splat.axis_tables`, on the accumulator's device.
    supersample : (int, int, int)
    shape, detector_shape : (n, h, w), (H, W)
    mode : int
        0 nearest, 1 bilinear, 2 area.
    footprint : (float, float)
        Area splat: a sub-voxel's footprint in pixels times its depth (rows, columns).
    wscale : float
    D : warp.array, float32, flat ((H + 2 PAD) * (W + 2 PAD),)
        See :func:`accumulator_size`.
    scratch : sequence of warp.array
        CPU: private accumulators like ``D`` for threads 2, 3, ... (none: one thread).
    fast : bool
        With the area splat and no split along axis 2, the four-tap pass of :func:`accumulate_weights`.
    """
    dev = D.device
    _check("D", D, wp.float32, dev)
    if fast and int(mode) == 2 and int(supersample[2]) == 1:
        dummy = (wp.zeros(1, dtype=wp.uint8, device=dev), wp.zeros(1, dtype=wp.float32, device=dev))
        _launch(
            counts_area_kernel, [*tables, *dummy], shape, supersample, detector_shape, mode, footprint, wscale, D,
            scratch, dev,
        )  # fmt: skip
        return
    _launch(counts_kernel, list(tables), shape, supersample, detector_shape, mode, footprint, wscale, D, scratch, dev)


def accumulate_weights(
    gray, extents, wtab, tables, supersample, shape, detector_shape, mode, footprint, wscale, S, scratch=(), fast=False
) -> None:
    """Overwrite the flat float32 ``S`` with one view's ``sum w(g) f`` over the non-air voxels.

    ``gray`` is the flat uint8 volume (C order) of ``shape``, ``extents`` the
    int32 ``(n * h, 2)`` array of :func:`synxray.carm.splat.line_extents`, ``wtab``
    the float32 (256,) weight table; the rest as :func:`accumulate_counts`.  ``fast=True`` with the area
    splat and no split along axis 2: :func:`weights_area_kernel` (four taps, neighbours summed in float32
    before the store; :func:`synxray.kernels.cone_numba.accumulate_weights` states the rule).
    """
    dev = gray.device
    for name, arr, dt in (("wtab", wtab, wp.float32), ("S", S, wp.float32), ("extents", extents, wp.int32)):
        _check(name, arr, dt, dev)
    area1 = fast and int(mode) == 2 and int(supersample[2]) == 1
    _launch(
        weights_area_kernel if area1 else weights_kernel,
        [gray, extents, wtab, *tables],
        shape,
        supersample,
        detector_shape,
        mode,
        footprint,
        wscale,
        S,
        scratch,
        dev,
    )


def accumulate_attenuation(
    mu, extents, tables, supersample, shape, detector_shape, mode, footprint, A, scratch=()
) -> None:
    """Overwrite the flat float32 ``A`` with one view's ``sum mu / d**2``.

    ``mu`` is the flat float32 volume (1/mm); the rest as :func:`accumulate_weights`.
    """
    dev = mu.device
    _check("A", A, wp.float32, dev)
    _check("extents", extents, wp.int32, dev)
    _launch(
        attenuation_kernel,
        [mu, extents, *tables],
        shape,
        supersample,
        detector_shape,
        mode,
        footprint,
        1.0,
        A,
        scratch,
        dev,
    )


def finish_lut(S, D, lam, detector_shape, extra, image) -> None:
    """``image = lam * S / D`` (0 where ``D == 0``), then the needle composite.

    ``S`` and ``D`` are the padded accumulators, ``extra`` and ``image`` flat (H * W,) float32.
    """
    wp.launch(
        finish_lut_kernel,
        dim=image.shape[0],
        inputs=[S, D, wp.float32(lam), int(detector_shape[1]), extra, image],
        device=image.device,
    )


def finish_attenuation(A, scale, detector_shape, extra, image, integral) -> None:
    """``integral = A * scale + extra`` and ``image = exp(-integral)``; ``A`` padded, the rest flat (H * W,)."""
    wp.launch(
        finish_attenuation_kernel,
        dim=image.shape[0],
        inputs=[A, scale, int(detector_shape[1]), extra, image, integral],
        device=image.device,
    )


def accumulator_size(detector_shape) -> int:
    """Length of a flat accumulator for ``(H, W)``: padded by :data:`PAD` pixels per side."""
    H, W = detector_shape
    return (int(H) + 2 * PAD) * (int(W) + 2 * PAD)


def upload_tables(tables, device) -> tuple:
    """The three float64 (L, 3) NumPy tables as Warp vec3d arrays on ``device``."""
    return tuple(wp.array(np.ascontiguousarray(t), dtype=wp.vec3d, device=device) for t in tables)

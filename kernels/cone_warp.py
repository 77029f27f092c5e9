"""Warp kernels of the C-arm projector: voxel-driven splatting with the perspective divide.

Every (sub-)voxel centre is mapped by the 3x4 projective matrix of
:meth:`synxray.carm.Geometry.matrix`, evaluated as the sum of three per-axis
float64 terms (:func:`synxray.carm.axis_tables`), then divided by its depth
``d``.  One thread walks one line of sub-voxels along the contiguous column
axis.  Two models:

``lut``
    ``S[bin] += w(g) f``, ``D[bin] += f`` with the footprint weight
    ``f = (sid / d)**2`` (``f = 1`` for parallel: the thesis, SPEC 4); nearest
    bin ``floor(row + 0.5)`` or bilinear weights over the 4 nearest pixels.
``attenuation``
    ``A[bin] += mu / d**2`` (times the splat weight); the finishing pass
    multiplies by the sub-voxel volume and divides by the pixel factor of
    :meth:`synxray.carm.Geometry.pixel_factor`, which gives ``sum mu * step``
    along the pixel's ray.  Air (``mu == 0``) is skipped, and so are the runs
    of air outside each line's extent.

Coordinates are float64 and the three terms are added in one fixed order
with no multiplications, so nearest bins agree exactly with
:mod:`kernels.cone_numba`; accumulators are float32 (sums agree to float32
rounding of a different order).  The device is the arrays' device: the same
code runs on the CPU and on CUDA.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["ConePlan", "plan", "accumulate_lut", "accumulate_attenuation", "finish_lut", "finish_attenuation",
           "accumulator_size", "upload_tables"]

wp.set_module_options({"enable_backward": False})


@wp.struct
class ConePlan:
    # sub-voxels per voxel along axes 0, 1, 2
    s0: int
    s1: int
    s2: int
    # volume rows and columns (voxels), and sub-voxel rows
    h: int
    w: int
    hs: int
    # detector rows and columns
    rows: int
    cols: int
    # 1 for bilinear splatting, 0 for the nearest bin
    bilinear: int
    # lut model: voxel weight wscale / d**2 (sid**2 for the cone beam, 1 for parallel where d = 1)
    wscale: wp.float64


def plan(shape, supersample, detector_shape, bilinear: bool, wscale: float = 1.0) -> tuple[ConePlan, int]:
    """Kernel parameters and the thread count (sub-voxel lines ``n s0 * h s1``)."""
    p = ConePlan()
    p.s0, p.s1, p.s2 = (int(s) for s in supersample)
    p.h, p.w = int(shape[1]), int(shape[2])
    p.hs = p.h * p.s1
    p.rows, p.cols = (int(v) for v in detector_shape)
    p.bilinear = 1 if bilinear else 0
    p.wscale = wp.float64(wscale)
    return p, int(shape[0]) * p.s0 * p.hs


@wp.func
def _splat(out: wp.array(dtype=wp.float32), r: wp.float64, c: wp.float64, val: wp.float32, p: ConePlan):
    # out is padded by one pixel on every side, (rows + 2) x (cols + 2), so the 4 bilinear
    # neighbours of an in-range position need no per-corner tests; out-of-range positions
    # are skipped before the int conversion
    rows = p.rows
    cols = p.cols
    wpad = cols + 2
    if p.bilinear == 0:
        rf = wp.floor(r + wp.float64(0.5))
        cf = wp.floor(c + wp.float64(0.5))
        if rf >= wp.float64(0.0) and cf >= wp.float64(0.0) and rf < wp.float64(rows) and cf < wp.float64(cols):
            wp.atomic_add(out, (int(rf) + 1) * wpad + int(cf) + 1, val)
    else:
        rf = wp.floor(r)
        cf = wp.floor(c)
        if rf >= wp.float64(-1.0) and cf >= wp.float64(-1.0) and rf < wp.float64(rows) and cf < wp.float64(cols):
            fr = wp.float32(r - rf)
            fc = wp.float32(c - cf)
            b = (int(rf) + 1) * wpad + int(cf) + 1
            one = wp.float32(1.0)
            top = val * (one - fr)
            bot = val * fr
            wp.atomic_add(out, b, top * (one - fc))
            wp.atomic_add(out, b + 1, top * fc)
            wp.atomic_add(out, b + wpad, bot * (one - fc))
            wp.atomic_add(out, b + wpad + 1, bot * fc)


@wp.kernel
def splat_lut(
    gray: wp.array(dtype=wp.uint8),
    wtab: wp.array(dtype=wp.float32),
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.float32),
):
    tid = wp.tid()
    # sub-voxel line (I, J) and the voxel line it reads
    I = tid // p.hs
    J = tid - I * p.hs
    base = ((I // p.s0) * p.h + J // p.s1) * p.w
    b = t0[I] + t1[J]
    s2 = p.s2
    for k in range(p.w):
        g = wtab[int(gray[base + k])]
        for K in range(k * s2, k * s2 + s2):
            q = b + t2[K]
            d = q[2]
            if d > wp.float64(0.0):
                inv = wp.float64(1.0) / d
                r = q[0] * inv
                c = q[1] * inv
                # footprint weight (sid / d)**2: S / D stays the path-length mean along the ray
                fw = wp.float32(p.wscale * inv * inv)
                _splat(S, r, c, g * fw, p)
                _splat(D, r, c, fw, p)


@wp.kernel
def splat_attenuation(
    mu: wp.array(dtype=wp.float32),
    extents: wp.array2d(dtype=wp.int32),
    t0: wp.array(dtype=wp.vec3d),
    t1: wp.array(dtype=wp.vec3d),
    t2: wp.array(dtype=wp.vec3d),
    p: ConePlan,
    A: wp.array(dtype=wp.float32),
):
    tid = wp.tid()
    I = tid // p.hs
    J = tid - I * p.hs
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
                    _splat(A, q[0] * inv, q[1] * inv, v * wp.float32(inv * inv), p)


@wp.func
def _padded(t: int, cols: int):
    # flat pixel index -> index in the accumulator padded by one pixel per side
    r = t // cols
    return (r + 1) * (cols + 2) + (t - r * cols) + 1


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


def accumulate_lut(gray, wtab, tables, supersample, shape, detector_shape, bilinear, wscale, S, D) -> None:
    """Add one view's voxels into flat float32 ``S`` and ``D`` (zeroed by the caller).

    Each (sub-)voxel adds ``w(g) * f`` to ``S`` and ``f`` to ``D`` with
    ``f = wscale / d**2`` (times the splat weight): ``wscale = sid**2`` in the
    cone beam, 1 for parallel (``d = 1``, so ``f = 1`` exactly and ``D`` is
    the thesis's voxel count).

    Parameters
    ----------
    gray : warp.array, uint8, flat (n * h * w,)
        Gray volume in C order.
    wtab : warp.array, float32 (256,)
        Weight table ``w(g)``.
    tables : (T0, T1, T2) warp.array of vec3d
        From :func:`synxray.carm.axis_tables`, on the volume's device.
    supersample : (int, int, int)
    shape, detector_shape : (n, h, w), (H, W)
    bilinear : bool
    wscale : float
    S, D : warp.array, float32, flat ((H + 2) * (W + 2),)
        Accumulators padded by one pixel per side (:func:`accumulator_size`).
    """
    dev = gray.device
    for name, arr, dt in (("wtab", wtab, wp.float32), ("S", S, wp.float32), ("D", D, wp.float32)):
        _check(name, arr, dt, dev)
    p, lines = plan(shape, supersample, detector_shape, bilinear, wscale)
    wp.launch(splat_lut, dim=lines, inputs=[gray, wtab, *tables, p, S, D], device=dev)


def accumulate_attenuation(mu, extents, tables, supersample, shape, detector_shape, bilinear, A) -> None:
    """Add one view's ``mu / d**2`` into the flat float32 ``A`` (zeroed by the caller).

    ``mu`` is the flat float32 volume (1/mm), ``extents`` the int32
    ``(n * h, 2)`` array of :func:`synxray.carm.line_extents`; the rest as
    :func:`accumulate_lut`.
    """
    dev = mu.device
    _check("A", A, wp.float32, dev)
    _check("extents", extents, wp.int32, dev)
    p, lines = plan(shape, supersample, detector_shape, bilinear)
    wp.launch(splat_attenuation, dim=lines, inputs=[mu, extents, *tables, p, A], device=dev)


def finish_lut(S, D, lam, detector_shape, extra, image) -> None:
    """``image = lam * S / D`` (0 where ``D == 0``), then the needle composite.

    ``S`` and ``D`` are the padded accumulators, ``extra`` and ``image`` flat (H * W,) float32.
    """
    wp.launch(finish_lut_kernel, dim=image.shape[0],
              inputs=[S, D, wp.float32(lam), int(detector_shape[1]), extra, image], device=image.device)


def finish_attenuation(A, scale, detector_shape, extra, image, integral) -> None:
    """``integral = A * scale + extra`` and ``image = exp(-integral)``; ``A`` padded, the rest flat (H * W,)."""
    wp.launch(finish_attenuation_kernel, dim=image.shape[0],
              inputs=[A, scale, int(detector_shape[1]), extra, image, integral], device=image.device)


def accumulator_size(detector_shape) -> int:
    """Length of a flat accumulator for ``(H, W)``: padded by one pixel per side."""
    H, W = detector_shape
    return (int(H) + 2) * (int(W) + 2)


def upload_tables(tables, device) -> tuple:
    """The three float64 (L, 3) NumPy tables as Warp vec3d arrays on ``device``."""
    return tuple(wp.array(np.ascontiguousarray(t), dtype=wp.vec3d, device=device) for t in tables)

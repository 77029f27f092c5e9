"""Warp kernels: voxel binning into (S, D) and the intensity pass (SPEC 2, 4).

One thread walks one line of voxels along the volume axis most aligned with
the rays.  Coordinates are exact int64 fixed point (see
:mod:`synxray.geometry`), stepped incrementally, so no (N, 4) coordinate
array exists anywhere.  The thread keeps the running weight sum and count of
the bin it is in and flushes them with one atomic add when the bin changes;
at (0, 0) a whole line is one flush.  That is the form for GPUs (few atomics,
coalesced loads when the walk is along axis 0 or 1).

On the CPU, where Warp runs the threads one after another on one core, the
fastest form measured (``bench/RESULTS.md``) walks the contiguous column axis
and adds every voxel straight into its bin (``method="direct"``): no run
bookkeeping, and memory is read in order.  Both methods give identical ``D``;
``S`` differs only by float32 summation order.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from synxray.geometry import FRAC_BITS

__all__ = ["LinePlan", "line_plan", "accumulate", "intensity", "METHODS"]

METHODS = ("lines", "direct")

wp.set_module_options({"enable_backward": False})

_SHIFT = wp.constant(wp.int64(FRAC_BITS + 1))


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


def line_plan(q: np.ndarray, shape: tuple, detector_shape: tuple, axis: int) -> tuple[LinePlan, int]:
    """Build the walk parameters for one view.

    Parameters
    ----------
    q : ndarray (2, 3) int64
        Fixed-point matrix rows from :func:`synxray.geometry.fixed_matrix`.
    shape : (n, h, w)
        Volume shape.
    detector_shape : (H, W)
        Detector bins.
    axis : int
        Volume axis to walk (0, 1 or 2).

    Returns
    -------
    plan : LinePlan
    lines : int
        Number of threads to launch (product of the two other axes).
    """
    n, h, w = shape
    strides = (h * w, w, 1)
    # volume axis -> column of q: axis 0 is z (col 2), 1 is x (col 0), 2 is y (col 1)
    qcol = (2, 0, 1)
    b, c = [a for a in range(3) if a != axis]
    p = LinePlan()
    x0 = 0
    y0 = 0
    for a in range(3):
        x0 -= int(q[0, qcol[a]]) * (shape[a] - 1)
        y0 -= int(q[1, qcol[a]]) * (shape[a] - 1)
    p.x0, p.y0 = wp.int64(x0), wp.int64(y0)
    p.dxa, p.dya = wp.int64(2 * int(q[0, qcol[axis]])), wp.int64(2 * int(q[1, qcol[axis]]))
    p.dxb, p.dyb = wp.int64(2 * int(q[0, qcol[b]])), wp.int64(2 * int(q[1, qcol[b]]))
    p.dxc, p.dyc = wp.int64(2 * int(q[0, qcol[c]])), wp.int64(2 * int(q[1, qcol[c]]))
    H, W = detector_shape
    p.xoff, p.yoff = wp.int64(H << FRAC_BITS), wp.int64(W << FRAC_BITS)
    p.rows, p.cols = int(H), int(W)
    p.la, p.lc = int(shape[axis]), int(shape[c])
    p.sa, p.sb, p.sc = strides[axis], strides[b], strides[c]
    return p, shape[b] * shape[c]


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
    tid = wp.tid()
    ib = tid // p.lc
    ic = tid - ib * p.lc
    x = p.x0 + wp.int64(ib) * p.dxb + wp.int64(ic) * p.dxc
    y = p.y0 + wp.int64(ib) * p.dyb + wp.int64(ic) * p.dyc
    idx = ib * p.sb + ic * p.sc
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
    S: wp.array(dtype=wp.float32),
    D: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    ib = tid // p.lc
    ic = tid - ib * p.lc
    # offsets folded in: a voxel is on the detector when both are >= 0 and below the size
    x = p.x0 + wp.int64(ib) * p.dxb + wp.int64(ic) * p.dxc + p.xoff
    y = p.y0 + wp.int64(ib) * p.dyb + wp.int64(ic) * p.dyc + p.yoff
    idx = ib * p.sb + ic * p.sc
    dxa = p.dxa
    dya = p.dya
    sa = p.sa
    rows = p.rows
    cols = p.cols
    for t in range(p.la):
        if x >= wp.int64(0) and y >= wp.int64(0):
            r = int(x >> _SHIFT)
            c = int(y >> _SHIFT)
            if r < rows and c < cols:
                b = r * cols + c
                wp.atomic_add(S, b, wtab[int(vol[idx])])
                wp.atomic_add(D, b, 1)
        x += dxa
        y += dya
        idx += sa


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


def accumulate(vol: wp.array, wtab: wp.array, q: np.ndarray, shape: tuple, detector_shape: tuple,
               axis: int, S: wp.array, D: wp.array, method: str = "lines") -> None:
    """Add one view's voxels into flat arrays ``S`` (float32) and ``D`` (int32), zeroed by the caller.

    Parameters
    ----------
    vol : warp.array, uint8, flat (n * h * w,)
        The volume in C order.
    wtab : warp.array, float32, (256,)
        Weight table ``w(g)``.
    q, shape, detector_shape, axis
        See :func:`line_plan`.
    method : {"lines", "direct"}
        Run accumulator with flushes, or one atomic add per voxel.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    plan, lines = line_plan(q, shape, detector_shape, axis)
    kernel = accumulate_lines if method == "lines" else accumulate_direct
    wp.launch(kernel, dim=lines, inputs=[vol, wtab, plan, S, D], device=vol.device)


def intensity(S: wp.array, D: wp.array, lam: float, out: wp.array) -> None:
    """``out[r, c] = lam * S / D`` (float32), 0 where ``D == 0``; ``out`` is (H, W)."""
    wp.launch(evaluate_intensity, dim=out.shape, inputs=[S, D, wp.float32(lam), out], device=out.device)

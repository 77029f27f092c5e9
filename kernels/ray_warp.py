"""Warp kernels of the ray-driven attenuation projector: one thread per ray, no atomics in the forward pass.

Conventions
-----------
Ray
    Origin ``o`` and unit direction ``d`` in the CT frame (mm along axes 0,
    1, 2 from the centre of voxel ``[0, 0, 0]``, :mod:`synxray.carm`); only
    the part with ``t >= 0`` counts, ``t`` in mm.
Voxel-edge space
    ``u = o / spacing + 0.5``: voxel ``[i, j, k]`` fills the unit cube
    ``[i, i+1) x [j, j+1) x [k, k+1)`` and the volume box is ``[0, n] x [0, h]
    x [0, w]``.  ``mu`` is 0 outside the box.
``siddon``
    The exact integral of the piecewise-constant volume: ``sum mu_v * chord_v``
    over the voxels the ray crosses (Amanatides and Woo's traversal of Siddon's
    parametric planes).
``trilinear``
    ``mu`` interpolated trilinearly between voxel centres (the edge value held
    in the outer half voxel), integrated by the midpoint rule: the ray's chord
    ``[t0, t1]`` through the volume box is cut into ``N = ceil((t1 - t0) /
    step)`` equal steps ``dt`` and ``sum mu(t0 + (k + 1/2) dt) * dt``.

Both kernels may be given a smaller "march box" (voxel-edge space) outside of
which the volume is known to be zero (the non-air box): they skip the rest of
the ray, which leaves the result unchanged (trilinear samples keep the
positions of the full box).  Geometry is float64, ``mu`` float32 or float64,
sums float64.

In-kernel rays and batched views (``pose_forward``, :func:`integrate_poses`)
    The rendering path takes no ray arrays: one thread per pixel of ``V``
    views builds its ray (and its ``s x s`` sub-rays) from a per-view pose
    table ``(o0, ob, oc, d0, db, dc)`` (origin ``o0 + r ob + c oc``,
    direction ``d0 + r db + c dc`` normalised, at continuous pixel ``(r,
    c)``), clips it to the volume box and marches; the pixel mean is written
    as float32 ``(V, H, W)``.  One launch covers every view.
Empty-space skipping
    A coarse max-mu grid (:func:`skip_grid`: blocks of ``b^3`` voxels plus a
    one-voxel apron, the trilinear stencil's reach) is walked block by block
    along the ray (the block planes' parameters recomputed from the block
    index each step, so nothing drifts); the midpoint samples are dealt to
    the blocks by ``t`` (each sample to exactly one block) and only those in
    blocks with max > 0 are taken.  A skipped sample would read eight zero
    voxels, so the sum is the same, bit for bit (float32 ``s + 0 = s``).

The backward kernels give the gradient of each ray's integral with respect to
its origin and direction (the chain rule through the plane crossings and the
sample positions, by hand; for Siddon, each plane crossed at ``t_c = (c - uo_a) / ud_a`` moves
the integral by ``(mu before - mu after) dt_c``, with ``dt_c/duo_a = -1/ud_a`` and ``dt_c/dud_a =
-t_c/ud_a``) and, optionally, scatter it into the volume
(``atomic_add``; then the march box must be the full box).  The same code runs
on the CPU and on CUDA; on the CPU, :func:`integrate` splits the rays over
threads, each launching on its own slice (a ray reads only its own inputs, so
the result does not depend on the thread count).  The threads are the shared pool of
:mod:`synxray.kernels.threads`; a pose launch deals many small parts to them as they come free,
since rays through the body cost far more than rays through air.
"""

import threading

import numpy as np
import warp as wp

from synxray.kernels.threads import resolve_threads, run_parts

__all__ = [
    "METHODS",
    "integrate",
    "integrate_backward",
    "integrate_poses",
    "support_box",
    "skip_grid",
    "default_threads",
    "SKIP_BLOCK",
]

wp.set_module_options({"enable_backward": False})

#: Accepted integration methods (index = the kernels' method code).
METHODS = ("siddon", "trilinear")

_BIG = 1.0e300


@wp.func
def ray_box(uo: wp.vec3d, ud: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d):
    # entry/exit parameters of the ray (t >= 0) and the axes of the planes it
    # enters and leaves through (-1: the ray starts inside, or no plane)
    t0 = wp.float64(0.0)
    t1 = wp.float64(_BIG)
    a0 = int(-1)
    a1 = int(-1)
    for a in range(3):
        if ud[a] == wp.float64(0.0):
            if uo[a] < lo[a] or uo[a] > hi[a]:
                t1 = wp.float64(-1.0)
        else:
            ta = (lo[a] - uo[a]) / ud[a]
            tb = (hi[a] - uo[a]) / ud[a]
            tmin = wp.min(ta, tb)
            tmax = wp.max(ta, tb)
            if tmin > t0:
                t0 = tmin
                a0 = a
            if tmax < t1:
                t1 = tmax
                a1 = a
    return t0, t1, a0, a1


@wp.func
def lerp_index(q: wp.float64, n: int):
    # lower corner and weight of the clamped trilinear stencil along one axis, and
    # whether q is inside the interpolated range (else the value is held: no slope)
    if n == 1:
        return int(0), wp.float64(0.0), wp.float64(0.0)
    hi = wp.float64(n - 1)
    inside = wp.float64(1.0)
    qc = q
    if qc <= wp.float64(0.0):
        qc = wp.float64(0.0)
        inside = wp.float64(0.0)
    if qc >= hi:
        qc = hi
        inside = wp.float64(0.0)
    i0 = int(wp.floor(qc))
    if i0 > n - 2:
        i0 = n - 2
    return i0, qc - wp.float64(i0), inside


@wp.func
def lerp_index32(q: float, n: int):
    # as lerp_index in float32, for n >= 2 (no slope needed: forward only)
    qc = wp.clamp(q, 0.0, float(n - 1))
    i0 = wp.min(int(qc), n - 2)
    return i0, qc - float(i0)


@wp.func
def sample32(mu: wp.array3d(dtype=wp.float32), q: wp.vec3):
    # trilinear value at voxel-centre index coordinates q (float32)
    i, fi = lerp_index32(q[0], mu.shape[0])
    j, fj = lerp_index32(q[1], mu.shape[1])
    k, fk = lerp_index32(q[2], mu.shape[2])
    c00 = wp.lerp(mu[i, j, k], mu[i, j, k + 1], fk)
    c01 = wp.lerp(mu[i, j + 1, k], mu[i, j + 1, k + 1], fk)
    c10 = wp.lerp(mu[i + 1, j, k], mu[i + 1, j, k + 1], fk)
    c11 = wp.lerp(mu[i + 1, j + 1, k], mu[i + 1, j + 1, k + 1], fk)
    return wp.lerp(wp.lerp(c00, c01, fj), wp.lerp(c10, c11, fj), fi)


@wp.func
def edge_ray(o: wp.vec3d, d: wp.vec3d, inv_s: wp.vec3d):
    # CT-frame mm -> voxel-edge space: voxel i spans [i, i + 1) along each axis
    uo = wp.cw_mul(o, inv_s) + wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
    return uo, wp.cw_mul(d, inv_s)


@wp.func
def steps_of(t0: wp.float64, t1: wp.float64, step: wp.float64):
    n = int(wp.ceil((t1 - t0) / step))
    if n < 1:
        n = 1
    return n, (t1 - t0) / wp.float64(n)


@wp.func
def sample_range(uo: wp.vec3d, ud: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d, t0: wp.float64, dt: wp.float64, n: int):
    # samples k0..k1-1 whose positions can lie inside the march box
    m0, m1, _b0, _b1 = ray_box(uo, ud, lo, hi)
    k0 = int(0)
    k1 = int(0)
    if m1 > m0:
        k0 = wp.max(0, int(wp.floor((m0 - t0) / dt - wp.float64(0.5))))
        k1 = wp.min(n, int(wp.ceil((m1 - t0) / dt - wp.float64(0.5))) + 1)
    return k0, k1


@wp.func
def kcut(t: wp.float64, t0: wp.float64, dt: wp.float64, n: int):
    # the first sample k whose position t0 + (k + 1/2) dt is >= t, clamped to 0..n
    return wp.clamp(int(wp.ceil((t - t0) / dt - wp.float64(0.5))), 0, n)


@wp.func
def block_plane(uo: wp.float64, ud: wp.float64, i: int, gb: wp.float64):
    # parameter where the ray leaves block i along one axis (from the block index: no accumulated rounding)
    if ud > wp.float64(0.0):
        return (wp.float64(i + 1) * gb - uo) / ud
    if ud < wp.float64(0.0):
        return (wp.float64(i) * gb - uo) / ud
    return wp.float64(_BIG)


@wp.func
def block_init(uo: wp.vec3d, ud: wp.vec3d, t: wp.float64, gb: wp.float64, g: wp.vec3i):
    # block of the coarse grid holding the ray point at t, the parameters of its exit planes, the index steps
    i = wp.clamp(int(wp.floor((uo[0] + t * ud[0]) / gb)), 0, g[0] - 1)
    j = wp.clamp(int(wp.floor((uo[1] + t * ud[1]) / gb)), 0, g[1] - 1)
    k = wp.clamp(int(wp.floor((uo[2] + t * ud[2]) / gb)), 0, g[2] - 1)
    tn = wp.vec3d(block_plane(uo[0], ud[0], i, gb), block_plane(uo[1], ud[1], j, gb), block_plane(uo[2], ud[2], k, gb))
    st = wp.vec3i(int(wp.sign(ud[0])), int(wp.sign(ud[1])), int(wp.sign(ud[2])))
    return wp.vec3i(i, j, k), tn, st


@wp.func
def block_step(uo: wp.vec3d, ud: wp.vec3d, gb: wp.float64, g: wp.vec3i, idx: wp.vec3i, tn: wp.vec3d, st: wp.vec3i):
    # the nearest block plane: its parameter, the next block, its exit planes, whether it leaves the grid
    a = wp.int32(0)
    if tn[1] < tn[a]:
        a = 1
    if tn[2] < tn[a]:
        a = 2
    t = tn[a]
    nidx = wp.vec3i(idx[0], idx[1], idx[2])
    ntn = wp.vec3d(tn[0], tn[1], tn[2])
    nidx[a] = idx[a] + st[a]
    ntn[a] = block_plane(uo[a], ud[a], nidx[a], gb)
    leave = nidx[a] < 0 or nidx[a] >= g[a]
    return t, nidx, ntn, leave


@wp.func
def march_fast(
    mu: wp.array3d(dtype=wp.float32),
    grid: wp.array3d(dtype=wp.float32),
    gb: int,
    uo: wp.vec3d,
    ud: wp.vec3d,
    lo: wp.vec3d,
    hi: wp.vec3d,
    step: wp.float64,
):
    # trilinear_forward_fast's integral of one edge-space ray; gb > 0: walk the max-mu grid of gb^3 blocks
    # and take only the samples inside blocks whose max (apron included) is > 0 (the others read exact zeros)
    full = wp.vec3d(wp.float64(mu.shape[0]), wp.float64(mu.shape[1]), wp.float64(mu.shape[2]))
    t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
    res = wp.float64(0.0)
    if t1 > t0:
        n, dt = steps_of(t0, t1, step)
        half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
        q0d = uo + (t0 + wp.float64(0.5) * dt) * ud - half
        q0 = wp.vec3(float(q0d[0]), float(q0d[1]), float(q0d[2]))
        dq = wp.vec3(float(dt * ud[0]), float(dt * ud[1]), float(dt * ud[2]))
        s = wp.float32(0.0)
        if gb == 0:
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            for k in range(k0, k1):
                s += sample32(mu, q0 + float(k) * dq)
        else:
            gbf = wp.float64(gb)
            g = wp.vec3i(grid.shape[0], grid.shape[1], grid.shape[2])
            idx, tn, st = block_init(uo, ud, t0, gbf, g)
            ka = wp.int32(0)
            m0, m1, _b0, _b1 = ray_box(uo, ud, lo, hi)
            if not m1 > m0:
                ka = n  # misses the non-zero box: every sample reads zeros (as sample_range's empty range)
            for _it in range(g[0] + g[1] + g[2] + 3):
                if ka >= n:
                    break
                t, nidx, ntn, leave = block_step(uo, ud, gbf, g, idx, tn, st)
                last = leave or t >= t1
                kb = n
                if not last:
                    kb = kcut(t, t0, dt, n)
                if kb > ka:
                    if grid[idx[0], idx[1], idx[2]] > wp.float32(0.0):
                        for k in range(ka, kb):
                            s += sample32(mu, q0 + float(k) * dq)
                    ka = kb
                if last:
                    break
                idx = nidx
                tn = ntn
        res = wp.float64(s) * dt
    return res


@wp.func
def pose_ray(poses: wp.array2d(dtype=wp.vec3d), v: int, rr: wp.float64, cc: wp.float64):
    # the ray through continuous pixel (rr, cc) of view v: origin o0 + rr ob + cc oc, direction normalised
    # d0 + rr db + cc dc (cone: ob = oc = 0, the source; parallel: db = dc = 0)
    o = poses[v, 0] + rr * poses[v, 1] + cc * poses[v, 2]
    d = poses[v, 3] + rr * poses[v, 4] + cc * poses[v, 5]
    return o, d / wp.length(d)


@wp.func
def first_cell(u: wp.float64, ud: wp.float64, lo: int, hi: int, entering: int):
    # voxel index along one axis at the entry point
    i = int(0)
    if entering != 0:
        if ud > wp.float64(0.0):
            i = lo
        else:
            i = hi - 1
    else:
        f = wp.floor(u)
        i = int(f)
        if ud < wp.float64(0.0) and f == u:
            i = i - 1
    return wp.clamp(i, lo, hi - 1)


@wp.func
def next_plane(uo: wp.float64, ud: wp.float64, i: int):
    # parameter of the first plane crossed after voxel i's entry, step in t per voxel, index step
    if ud > wp.float64(0.0):
        return (wp.float64(i + 1) - uo) / ud, wp.float64(1.0) / ud, int(1)
    if ud < wp.float64(0.0):
        return (wp.float64(i) - uo) / ud, -wp.float64(1.0) / ud, int(-1)
    return wp.float64(_BIG), wp.float64(_BIG), int(0)


def _samplers(dtype):
    """``sample(mu, u)`` and ``sample_grad(mu, u, gmu, scatter, w)``: the clamped trilinear stencil at edge-space ``u``."""

    @wp.func
    def sample(mu: wp.array3d(dtype=dtype), u: wp.vec3d):
        i, fi, _gi = lerp_index(u[0] - wp.float64(0.5), mu.shape[0])
        j, fj, _gj = lerp_index(u[1] - wp.float64(0.5), mu.shape[1])
        k, fk, _gk = lerp_index(u[2] - wp.float64(0.5), mu.shape[2])
        i1 = wp.min(i + 1, mu.shape[0] - 1)
        j1 = wp.min(j + 1, mu.shape[1] - 1)
        k1 = wp.min(k + 1, mu.shape[2] - 1)
        one = wp.float64(1.0)
        c00 = wp.float64(mu[i, j, k]) * (one - fk) + wp.float64(mu[i, j, k1]) * fk
        c01 = wp.float64(mu[i, j1, k]) * (one - fk) + wp.float64(mu[i, j1, k1]) * fk
        c10 = wp.float64(mu[i1, j, k]) * (one - fk) + wp.float64(mu[i1, j, k1]) * fk
        c11 = wp.float64(mu[i1, j1, k]) * (one - fk) + wp.float64(mu[i1, j1, k1]) * fk
        c0 = c00 * (one - fj) + c01 * fj
        c1 = c10 * (one - fj) + c11 * fj
        return c0 * (one - fi) + c1 * fi

    @wp.func
    def sample_grad(
        mu: wp.array3d(dtype=dtype), u: wp.vec3d, gmu: wp.array3d(dtype=dtype), scatter: int, w: wp.float64
    ):
        # value and gradient (per unit of u) at u; with scatter, adds w * weight to gmu at the 8 corners
        i, fi, gi = lerp_index(u[0] - wp.float64(0.5), mu.shape[0])
        j, fj, gj = lerp_index(u[1] - wp.float64(0.5), mu.shape[1])
        k, fk, gk = lerp_index(u[2] - wp.float64(0.5), mu.shape[2])
        i1 = wp.min(i + 1, mu.shape[0] - 1)
        j1 = wp.min(j + 1, mu.shape[1] - 1)
        k1 = wp.min(k + 1, mu.shape[2] - 1)
        one = wp.float64(1.0)
        v000 = wp.float64(mu[i, j, k])
        v001 = wp.float64(mu[i, j, k1])
        v010 = wp.float64(mu[i, j1, k])
        v011 = wp.float64(mu[i, j1, k1])
        v100 = wp.float64(mu[i1, j, k])
        v101 = wp.float64(mu[i1, j, k1])
        v110 = wp.float64(mu[i1, j1, k])
        v111 = wp.float64(mu[i1, j1, k1])
        c00 = v000 * (one - fk) + v001 * fk
        c01 = v010 * (one - fk) + v011 * fk
        c10 = v100 * (one - fk) + v101 * fk
        c11 = v110 * (one - fk) + v111 * fk
        c0 = c00 * (one - fj) + c01 * fj
        c1 = c10 * (one - fj) + c11 * fj
        val = c0 * (one - fi) + c1 * fi
        di = (c1 - c0) * gi
        dj = ((c01 - c00) * (one - fi) + (c11 - c10) * fi) * gj
        e0 = (v001 - v000) * (one - fj) + (v011 - v010) * fj
        e1 = (v101 - v100) * (one - fj) + (v111 - v110) * fj
        dk = (e0 * (one - fi) + e1 * fi) * gk
        if scatter != 0:
            wi0 = w * (one - fi)
            wi1 = w * fi
            wp.atomic_add(gmu, i, j, k, dtype(wi0 * (one - fj) * (one - fk)))
            wp.atomic_add(gmu, i, j, k1, dtype(wi0 * (one - fj) * fk))
            wp.atomic_add(gmu, i, j1, k, dtype(wi0 * fj * (one - fk)))
            wp.atomic_add(gmu, i, j1, k1, dtype(wi0 * fj * fk))
            wp.atomic_add(gmu, i1, j, k, dtype(wi1 * (one - fj) * (one - fk)))
            wp.atomic_add(gmu, i1, j, k1, dtype(wi1 * (one - fj) * fk))
            wp.atomic_add(gmu, i1, j1, k, dtype(wi1 * fj * (one - fk)))
            wp.atomic_add(gmu, i1, j1, k1, dtype(wi1 * fj * fk))
        return val, wp.vec3d(di, dj, dk)

    return sample, sample_grad


def _trilinear_ray(dtype, sample):
    """``trilinear_ray``: one edge-space ray's midpoint-rule integral, with the skip grid's block walk."""

    @wp.func
    def trilinear_ray(
        mu: wp.array3d(dtype=dtype),
        grid: wp.array3d(dtype=wp.float32),
        gb: int,
        uo: wp.vec3d,
        ud: wp.vec3d,
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
    ):
        # trilinear_forward's integral of one edge-space ray (float64 positions), with march_fast's skipping
        full = wp.vec3d(wp.float64(mu.shape[0]), wp.float64(mu.shape[1]), wp.float64(mu.shape[2]))
        t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
        acc = wp.float64(0.0)
        dt = wp.float64(0.0)
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            if gb == 0:
                k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
                for k in range(k0, k1):
                    acc += sample(mu, uo + (t0 + (wp.float64(k) + wp.float64(0.5)) * dt) * ud)
            else:
                gbf = wp.float64(gb)
                g = wp.vec3i(grid.shape[0], grid.shape[1], grid.shape[2])
                idx, tn, st = block_init(uo, ud, t0, gbf, g)
                ka = wp.int32(0)
                m0, m1, _b0, _b1 = ray_box(uo, ud, lo, hi)
                if not m1 > m0:
                    ka = n  # misses the non-zero box: every sample reads zeros
                for _it in range(g[0] + g[1] + g[2] + 3):
                    if ka >= n:
                        break
                    t, nidx, ntn, leave = block_step(uo, ud, gbf, g, idx, tn, st)
                    last = leave or t >= t1
                    kb = n
                    if not last:
                        kb = kcut(t, t0, dt, n)
                    if kb > ka:
                        if grid[idx[0], idx[1], idx[2]] > wp.float32(0.0):
                            for k in range(ka, kb):
                                acc += sample(mu, uo + (t0 + (wp.float64(k) + wp.float64(0.5)) * dt) * ud)
                        ka = kb
                    if last:
                        break
                    idx = nidx
                    tn = ntn
        return acc * dt

    return trilinear_ray


def _trilinear_kernels(dtype, sample, sample_grad):
    """``(trilinear_forward, trilinear_backward)`` over ray arrays."""

    @wp.kernel(module="unique")
    def trilinear_forward(
        mu: wp.array3d(dtype=dtype),
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        out: wp.array(dtype=wp.float64),
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        full = wp.vec3d(wp.float64(mu.shape[0]), wp.float64(mu.shape[1]), wp.float64(mu.shape[2]))
        t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
        acc = wp.float64(0.0)
        dt = wp.float64(0.0)
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            for k in range(k0, k1):
                acc += sample(mu, uo + (t0 + (wp.float64(k) + wp.float64(0.5)) * dt) * ud)
        out[r] = acc * dt

    return trilinear_forward, _trilinear_backward(dtype, sample_grad)


def _trilinear_backward(dtype, sample_grad):
    """``trilinear_backward``: gradients through the samples and through the entry and exit planes."""

    @wp.kernel(module="unique")
    def trilinear_backward(
        mu: wp.array3d(dtype=dtype),
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        gout: wp.array(dtype=wp.float64),
        go: wp.array(dtype=wp.vec3d),
        gd: wp.array(dtype=wp.vec3d),
        gmu: wp.array3d(dtype=dtype),
        scatter: int,
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        full = wp.vec3d(wp.float64(mu.shape[0]), wp.float64(mu.shape[1]), wp.float64(mu.shape[2]))
        t0, t1, a0, a1 = ray_box(uo, ud, wp.vec3d(), full)
        g = gout[r]
        guo = wp.vec3d()
        gud = wp.vec3d()
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            fn = wp.float64(n)
            s = wp.float64(0.0)
            b0 = wp.float64(0.0)
            b1 = wp.float64(0.0)
            for k in range(k0, k1):
                a = (wp.float64(k) + wp.float64(0.5)) / fn
                t = t0 + (wp.float64(k) + wp.float64(0.5)) * dt
                val, gq = sample_grad(mu, uo + t * ud, gmu, scatter, g * dt)
                s += val
                guo += gq
                gud += t * gq
                st = wp.dot(gq, ud)
                b0 += st * (wp.float64(1.0) - a)
                b1 += st * a
            # the sample positions and dt move with the entry and exit planes
            g0 = -s / fn + dt * b0
            g1 = s / fn + dt * b1
            guo = dt * guo
            gud = dt * gud
            if a0 >= 0:
                guo[a0] = guo[a0] - g0 / ud[a0]
                gud[a0] = gud[a0] - g0 * t0 / ud[a0]
            if a1 >= 0:
                guo[a1] = guo[a1] - g1 / ud[a1]
                gud[a1] = gud[a1] - g1 * t1 / ud[a1]
        go[r] = g * wp.cw_mul(guo, inv_s)
        gd[r] = g * wp.cw_mul(gud, inv_s)

    return trilinear_backward


def _siddon_ray(dtype):
    """``siddon_ray``: one edge-space ray's exact integral inside the march box."""

    @wp.func
    def siddon_ray(mu: wp.array3d(dtype=dtype), uo: wp.vec3d, ud: wp.vec3d, lo: wp.vec3d, hi: wp.vec3d):
        # exact integral of the piecewise-constant volume inside the march box (voxel-edge space ray)
        t0, t1, a0, _a1 = ray_box(uo, ud, lo, hi)
        acc = wp.float64(0.0)
        if t1 > t0:
            lo0 = int(lo[0])
            lo1 = int(lo[1])
            lo2 = int(lo[2])
            hi0 = int(hi[0])
            hi1 = int(hi[1])
            hi2 = int(hi[2])
            i = first_cell(uo[0] + t0 * ud[0], ud[0], lo0, hi0, int(a0 == 0))
            j = first_cell(uo[1] + t0 * ud[1], ud[1], lo1, hi1, int(a0 == 1))
            k = first_cell(uo[2] + t0 * ud[2], ud[2], lo2, hi2, int(a0 == 2))
            ti, dti, si = next_plane(uo[0], ud[0], i)
            tj, dtj, sj = next_plane(uo[1], ud[1], j)
            tk, dtk, sk = next_plane(uo[2], ud[2], k)
            t = t0
            for _it in range((hi0 - lo0) + (hi1 - lo1) + (hi2 - lo2) + 3):
                tm = wp.min(ti, wp.min(tj, tk))
                te = wp.min(tm, t1)
                acc += wp.float64(mu[i, j, k]) * (te - t)
                if tm >= t1:
                    break
                t = tm
                if ti == tm:
                    i += si
                    ti += dti
                elif tj == tm:
                    j += sj
                    tj += dtj
                else:
                    k += sk
                    tk += dtk
                if i < lo0 or i >= hi0 or j < lo1 or j >= hi1 or k < lo2 or k >= hi2:
                    break
        return acc

    return siddon_ray


def _siddon_kernels(dtype, siddon_ray):
    """``(siddon_forward, siddon_backward)`` over ray arrays."""

    @wp.kernel(module="unique")
    def siddon_forward(
        mu: wp.array3d(dtype=dtype),
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        out: wp.array(dtype=wp.float64),
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        out[r] = siddon_ray(mu, uo, ud, lo, hi)

    return siddon_forward, _siddon_backward(dtype)


def _siddon_backward(dtype):
    """``siddon_backward``: the gradient through the plane crossings (module docstring)."""

    @wp.kernel(module="unique")
    def siddon_backward(
        mu: wp.array3d(dtype=dtype),
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        gout: wp.array(dtype=wp.float64),
        go: wp.array(dtype=wp.vec3d),
        gd: wp.array(dtype=wp.vec3d),
        gmu: wp.array3d(dtype=dtype),
        scatter: int,
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        t0, t1, a0, a1 = ray_box(uo, ud, lo, hi)
        g = gout[r]
        guo = wp.vec3d()
        gud = wp.vec3d()
        if t1 > t0:
            lo0 = int(lo[0])
            lo1 = int(lo[1])
            lo2 = int(lo[2])
            hi0 = int(hi[0])
            hi1 = int(hi[1])
            hi2 = int(hi[2])
            i = first_cell(uo[0] + t0 * ud[0], ud[0], lo0, hi0, int(a0 == 0))
            j = first_cell(uo[1] + t0 * ud[1], ud[1], lo1, hi1, int(a0 == 1))
            k = first_cell(uo[2] + t0 * ud[2], ud[2], lo2, hi2, int(a0 == 2))
            ti, dti, si = next_plane(uo[0], ud[0], i)
            tj, dtj, sj = next_plane(uo[1], ud[1], j)
            tk, dtk, sk = next_plane(uo[2], ud[2], k)
            prev = wp.float64(mu[i, j, k])
            if a0 >= 0:
                guo[a0] = guo[a0] + prev / ud[a0]
                gud[a0] = gud[a0] + prev * t0 / ud[a0]
            t = t0
            for _it in range((hi0 - lo0) + (hi1 - lo1) + (hi2 - lo2) + 3):
                tm = wp.min(ti, wp.min(tj, tk))
                te = wp.min(tm, t1)
                if scatter != 0:
                    wp.atomic_add(gmu, i, j, k, dtype(g * (te - t)))
                if tm >= t1:
                    break
                t = tm
                ax = int(2)
                if ti == tm:
                    i += si
                    ti += dti
                    ax = 0
                elif tj == tm:
                    j += sj
                    tj += dtj
                    ax = 1
                else:
                    k += sk
                    tk += dtk
                nxt = wp.float64(0.0)
                out_of_box = i < lo0 or i >= hi0 or j < lo1 or j >= hi1 or k < lo2 or k >= hi2
                if not out_of_box:
                    nxt = wp.float64(mu[i, j, k])
                jump = prev - nxt
                guo[ax] = guo[ax] - jump / ud[ax]
                gud[ax] = gud[ax] - jump * tm / ud[ax]
                prev = nxt
                if out_of_box:
                    break
            if prev != wp.float64(0.0) and a1 >= 0:
                # left through the exit plane inside a non-zero voxel
                guo[a1] = guo[a1] - prev / ud[a1]
                gud[a1] = gud[a1] - prev * t1 / ud[a1]
        go[r] = g * wp.cw_mul(guo, inv_s)
        gd[r] = g * wp.cw_mul(gud, inv_s)

    return siddon_backward


def _trilinear_fast_kernel():
    """``trilinear_forward_fast``: the trilinear forward kernel with float32 positions, for a float32 volume."""

    @wp.kernel(module="unique")
    def trilinear_forward_fast(
        mu: wp.array3d(dtype=wp.float32),
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        out: wp.array(dtype=wp.float64),
    ):
        # trilinear_forward with float32 sample positions and interpolation (about 1.6x faster on
        # the CPU, 3e-7 relative on the chest CT); the entry, exit and step stay float64
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        full = wp.vec3d(wp.float64(mu.shape[0]), wp.float64(mu.shape[1]), wp.float64(mu.shape[2]))
        t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
        acc = wp.float64(0.0)
        dt = wp.float64(0.0)
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
            q0d = uo + (t0 + wp.float64(0.5) * dt) * ud - half
            q0 = wp.vec3(float(q0d[0]), float(q0d[1]), float(q0d[2]))
            dq = wp.vec3(float(dt * ud[0]), float(dt * ud[1]), float(dt * ud[2]))
            s = float(0.0)
            for k in range(k0, k1):
                s += sample32(mu, q0 + float(k) * dq)
            acc = wp.float64(s)
        out[r] = acc * dt

    return trilinear_forward_fast


def _pose_kernel(dtype, siddon_ray, trilinear_ray, fast_ray):
    """``pose_forward``: in-kernel rays from a pose table, batched views, optional skipping."""

    @wp.kernel(module="unique")
    def pose_forward(
        mu: wp.array3d(dtype=dtype),
        inv_s: wp.vec3d,
        poses: wp.array2d(dtype=wp.vec3d),
        H: int,
        W: int,
        s: int,
        method: int,
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        grid: wp.array3d(dtype=wp.float32),
        gb: int,
        first: int,
        out: wp.array(dtype=wp.float32),
    ):
        # one thread per pixel p = (view, row, column) of V views, rays made here from the pose table;
        # the pixel is the mean of its s x s sub-rays (method 0 siddon, 1 trilinear, 2 trilinear float32)
        p = first + wp.tid()
        hw = H * W
        v = p / hw
        r = (p - v * hw) / W
        c = p - v * hw - r * W
        fs = wp.float64(s)
        acc = wp.float64(0.0)
        for a in range(s):
            rr = wp.float64(r) + (wp.float64(a) + wp.float64(0.5)) / fs - wp.float64(0.5)
            for b in range(s):
                cc = wp.float64(c) + (wp.float64(b) + wp.float64(0.5)) / fs - wp.float64(0.5)
                o, d = pose_ray(poses, v, rr, cc)
                uo, ud = edge_ray(o, d, inv_s)
                if method == 0:
                    acc += siddon_ray(mu, uo, ud, lo, hi)
                elif method == 1:
                    acc += trilinear_ray(mu, grid, gb, uo, ud, lo, hi, step)
                else:
                    acc += fast_ray(mu, grid, gb, uo, ud, lo, hi, step)
        out[p] = wp.float32(acc / (fs * fs))

    return pose_forward


def _make(dtype):
    """The kernels for one volume dtype (float32 or float64): ``{method: (forward, backward)}``, ``"pose"``, ``"sample"``."""
    sample, sample_grad = _samplers(dtype)
    siddon_ray = _siddon_ray(dtype)
    trilinear_ray = _trilinear_ray(dtype, sample)
    kernels = {
        "siddon": _siddon_kernels(dtype, siddon_ray),
        "trilinear": _trilinear_kernels(dtype, sample, sample_grad),
    }
    fast_ray = trilinear_ray
    if dtype == wp.float32:
        kernels["trilinear-fast"] = (_trilinear_fast_kernel(), None)
        fast_ray = march_fast  # float32 positions need a float32 volume
    kernels["pose"] = (_pose_kernel(dtype, siddon_ray, trilinear_ray, fast_ray), None)
    kernels["sample"] = sample  # the trilinear sampler itself (edge-space position), for other ray kernels
    return kernels


_KERNELS = {}
_LOADED = set()
_LOAD_LOCK = threading.Lock()


def _kernels(dtype, method):
    key = np.dtype(dtype).name
    with _LOAD_LOCK:
        if key not in _KERNELS:
            _KERNELS[key] = _make(wp.float32 if key == "float32" else wp.float64)
    return _KERNELS[key][method]


def default_threads() -> int:
    """CPU threads for a launch: ``$SYNXRAY_THREADS`` if set, else the cores this process may use."""
    return resolve_threads(None)


def _split(count, threads):
    threads = max(1, min(int(threads), count // 256 or 1))
    edges = np.linspace(0, count, threads + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def support_box(mu: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-edge box outside of which ``method`` sees only ``mu == 0``, float64 (lo, hi).

    Siddon: the bounding box of the non-zero voxels.  Trilinear: that box grown
    by half a voxel on every side (the interpolation's support), within the
    volume box.  An all-zero volume gives an empty box.
    """
    shape = np.asarray(mu.shape, dtype=np.float64)
    nz = [np.flatnonzero(np.asarray(mu).any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    if any(len(x) == 0 for x in nz):
        return np.zeros(3), np.zeros(3)
    lo = np.array([x[0] for x in nz], dtype=np.float64)
    hi = np.array([x[-1] + 1 for x in nz], dtype=np.float64)
    if method == "trilinear":
        lo, hi = np.maximum(lo - 0.5, 0.0), np.minimum(hi + 0.5, shape)
    return lo, hi


#: Default edge of the blocks of the empty-space grid (voxels); 0 turns skipping off.
SKIP_BLOCK = 8


def skip_grid(mu: np.ndarray, block: int = SKIP_BLOCK) -> np.ndarray:
    """Coarse max-mu grid for empty-space skipping, float32 ``(ceil(n/b), ceil(h/b), ceil(w/b))``.

    Cell ``[I, J, K]`` holds the max of ``mu`` over voxels ``I b - 1 .. (I + 1) b``
    (and likewise along axes 1, 2, clipped to the volume): the block's own
    ``b^3`` voxels and a one-voxel apron.  A trilinear sample at voxel-centre
    index ``q`` reads voxels ``floor(q)`` and ``floor(q) + 1`` (clamped), so any
    sample within half a voxel of block ``[I, J, K]``'s edge-space cube ``[I b,
    (I + 1) b)^3`` reads only voxels in that range: where the cell is 0 the
    sample is exactly 0, and the marchers skip it (also safe for Siddon, whose
    voxels lie inside the block).  Memory: 4 bytes per block, 1/512 of a
    float32 volume at ``b = 8`` (about 1 MB for 512^3).
    """
    a = np.asarray(mu, dtype=np.float32)
    b = int(block)
    for axis in range(3):
        n = a.shape[axis]
        starts = np.arange(0, n, b)
        full = (n // b) * b
        # the whole blocks by a reshape (one pass; reduceat along an outer axis is 10x slower), the partial last one
        # apart
        cut = [slice(None)] * 3
        cut[axis] = slice(0, full)
        shape = list(a.shape)
        shape[axis : axis + 1] = [n // b, b]
        m = a[tuple(cut)].reshape(shape).max(axis=axis + 1) if full else None
        if full < n:
            cut[axis] = slice(full, n)
            tail = a[tuple(cut)].max(axis=axis, keepdims=True)
            m = tail if m is None else np.concatenate([m, tail], axis=axis)
        # the apron: the voxel before and the voxel after the block (clipped indices fall inside the block)
        np.maximum(m, np.take(a, np.clip(starts - 1, 0, n - 1), axis=axis), out=m)
        np.maximum(m, np.take(a, np.clip(starts + b, 0, n - 1), axis=axis), out=m)
        a = m
    return np.ascontiguousarray(a, dtype=np.float32)


#: CPU parts per thread of a pose launch (dynamically balanced over the threads).
POSE_PARTS_PER_THREAD = 16

#: Method codes of the pose kernels.
POSE_METHODS = {"siddon": 0, "trilinear": 1, "trilinear-fast": 2}


def integrate_poses(
    mu,
    spacing,
    poses,
    detector_shape,
    pixel_samples,
    method,
    step,
    box,
    out,
    grid=None,
    block=0,
    threads=None,
    fast=False,
):
    """Line-integral images of ``V`` views in one launch, rays made in the kernel from a pose table.

    Parameters
    ----------
    mu : warp.array3d, float32 or float64, (n, h, w)
        Attenuation per voxel (1/mm), axes (slice, row, column).
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    poses : warp.array2d of vec3d, (V, 6)
        Per view ``(o0, ob, oc, d0, db, dc)``, CT frame mm: the ray through the
        continuous pixel ``(r, c)`` (pixel centres at integers) starts at ``o0 + r
        ob + c oc`` with direction ``d0 + r db + c dc`` (normalised in the
        kernel); see :func:`synxray.carm.rays.pose_table`.
    detector_shape : (int, int)
        ``(H, W)`` pixels.
    pixel_samples : int
        ``s``: each pixel is the mean over the rays through the centres of its
        ``s x s`` sub-squares, ``r + (a + 1/2) / s - 1/2``.
    method : {"siddon", "trilinear"}
    step : float
        Trilinear step (mm).
    box : (lo, hi)
        March box in voxel-edge space (:func:`support_box`); used where the
        skip grid is not (Siddon, or ``block=0``).
    out : warp.array of float32, (V * H * W,)
        Ordered (view, row, column).
    grid : warp.array3d of float32, optional
        :func:`skip_grid` of ``mu`` with edge ``block``; required when ``block > 0``.
    block : int
        Block edge of ``grid``; 0: no skipping (trilinear then clips to ``box``).
        The result is the same either way (skipped samples are exact zeros).
    threads : int, optional
        CPU threads (default :func:`default_threads`); ignored on CUDA.
    fast : bool
        Trilinear with float32 sample positions (float32 volume, >= 2 voxels per axis).
    """
    if fast and method == "trilinear" and mu.dtype == wp.float32 and min(mu.shape) >= 2:
        method = "trilinear-fast"
    code = POSE_METHODS[method]
    fwd, _ = _kernels(_np_dtype(mu), "pose")
    _ensure_loaded(fwd, mu.device)
    inv_s = wp.vec3d(*(1.0 / float(s) for s in spacing))
    lo, hi = (wp.vec3d(*(float(v) for v in b)) for b in box)
    H, W = (int(x) for x in detector_shape)
    gb = int(block) if (grid is not None and code != 0) else 0
    if grid is None:
        grid = wp.zeros((1, 1, 1), dtype=wp.float32, device=mu.device)

    def run(a, b):
        wp.launch(
            fwd,
            dim=b - a,
            device=mu.device,
            inputs=[mu, inv_s, poses, H, W, int(pixel_samples), code, lo, hi, wp.float64(step), grid, gb, int(a), out],
        )

    if not len(out):
        return
    if wp.get_device(mu.device).is_cpu:
        # pixels through the body cost far more than pixels through air: many small parts taken by
        # `threads` workers as they come free (dynamic balance, as Numba's chunks) instead of one part each;
        # a CPU launch has a fixed cost, so one part per 16384 pixels at most, at least one per thread
        n = threads or default_threads()
        parts = (
            _split(len(out), min(n * POSE_PARTS_PER_THREAD, max(n, len(out) // 16384))) if n > 1 else [(0, len(out))]
        )
        _run_balanced(parts, run, n)
    else:
        run(0, len(out))


def integrate(mu, spacing, origins, directions, method, step, box, out, threads=None, fast=False):
    """Line integral of ``mu`` along each ray into ``out`` (float64, one per ray).

    Parameters
    ----------
    mu : warp.array3d, float32 or float64, (n, h, w)
        Attenuation per voxel (1/mm), axes (slice, row, column).
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    origins, directions : warp.array of vec3d, (R,)
        Ray origins (mm, CT frame) and unit directions.
    method : {"siddon", "trilinear"}
    step : float
        Trilinear step (mm); unused by Siddon.
    box : (lo, hi)
        March box in voxel-edge space (see :func:`support_box`); the full box
        ``((0, 0, 0), mu.shape)`` if unknown.
    out : warp.array of float64, (R,)
    threads : int, optional
        CPU threads (default :func:`default_threads`); ignored on CUDA.
    fast : bool
        Trilinear with a float32 volume of at least 2 voxels per axis: float32
        sample positions and interpolation (not what the backward pass
        differentiates; about 3e-7 relative difference).
    """
    if fast and method == "trilinear" and mu.dtype == wp.float32 and min(mu.shape) >= 2:
        method = "trilinear-fast"
    fwd, _ = _kernels(_np_dtype(mu), method)
    _ensure_loaded(fwd, mu.device)
    inv_s = wp.vec3d(*(1.0 / float(s) for s in spacing))
    lo, hi = (wp.vec3d(*(float(v) for v in b)) for b in box)

    def run(a, b):
        wp.launch(
            fwd,
            dim=b - a,
            device=mu.device,
            inputs=[mu, inv_s, origins[a:b], directions[a:b], lo, hi, wp.float64(step), out[a:b]],
        )

    if len(out):
        _run_parts(_parts(len(out), mu.device, threads), run)


def _np_dtype(mu):
    return np.float32 if mu.dtype == wp.float32 else np.float64


def _parts(count, device, threads):
    return _split(count, threads or default_threads()) if wp.get_device(device).is_cpu else [(0, count)]


def _ensure_loaded(kernel, device):
    """Compile/load a kernel's module once, before any thread launches it (a module must not load concurrently)."""
    key = (id(kernel), str(device))
    if key in _LOADED:
        return
    with _LOAD_LOCK:
        if key not in _LOADED:
            wp.load_module(kernel.module, device=device)
            _LOADED.add(key)


def _run_parts(parts, run):
    """``run(a, b)`` for every part ``(a, b)``, one thread each (:func:`synxray.kernels.threads.run_parts`)."""
    run_parts(lambda _p, a, b: run(a, b), parts)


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


def integrate_backward(
    mu,
    spacing,
    origins,
    directions,
    method,
    step,
    box,
    grad_out,
    grad_origins,
    grad_directions,
    grad_mu=None,
    threads=None,
):
    """Gradients of :func:`integrate`: ``grad_out`` (float64, per ray) times d(integral)/d(origin, direction).

    Writes ``grad_origins`` and ``grad_directions`` (vec3d per ray).  With
    ``grad_mu`` (a zeroed array like ``mu``) also adds the volume gradient into
    it; ``box`` must then be the full volume box (voxels outside a smaller box
    get no gradient).  On the CPU each thread scatters into its own copy, so
    no two threads write one voxel.
    """
    _, bwd = _kernels(_np_dtype(mu), method)
    _ensure_loaded(bwd, mu.device)
    inv_s = wp.vec3d(*(1.0 / float(s) for s in spacing))
    lo, hi = (wp.vec3d(*(float(v) for v in b)) for b in box)
    parts = _parts(len(grad_out), mu.device, threads)
    scatter = grad_mu is not None
    dummy = wp.zeros((1, 1, 1), dtype=mu.dtype, device=mu.device)
    if scatter and len(parts) > 1:
        bufs = [grad_mu] + [wp.zeros_like(grad_mu) for _ in parts[1:]]
    else:
        bufs = [grad_mu if scatter else dummy] * len(parts)

    def run(a, b, buf):
        wp.launch(
            bwd,
            dim=b - a,
            device=mu.device,
            inputs=[
                mu,
                inv_s,
                origins[a:b],
                directions[a:b],
                lo,
                hi,
                wp.float64(step),
                grad_out[a:b],
                grad_origins[a:b],
                grad_directions[a:b],
                buf,
                int(scatter),
            ],
        )

    if len(grad_out) == 0:
        return
    run_parts(lambda p, a, b: run(a, b, bufs[p]), parts)
    if scatter and len(parts) > 1:
        total = grad_mu.numpy()
        for buf in bufs[1:]:
            total += buf.numpy()
        wp.copy(grad_mu, wp.array(total, dtype=grad_mu.dtype, device=grad_mu.device))

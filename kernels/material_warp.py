"""Warp kernel of the physics projector: per-material density-weighted path lengths, all materials in one pass.

What a ray computes
-------------------
The rays, the chord through the volume box and the midpoint samples are
those of the trilinear attenuation kernel (:mod:`synxray.kernels.ray_warp`):
the chord ``[t0, t1]`` (``t >= 0``, voxel-edge space, the full box) is cut
into ``N = ceil((t1 - t0) / step)`` equal steps ``dt`` and sampled at
``t0 + (k + 1/2) dt``.  At each sample:

1. ``HU`` trilinear between voxel centres (the edge value held in the outer
   half voxel), exactly as ``mu`` is in the attenuation kernel;
2. the partial densities of all ``M`` materials at that ``HU`` from a density
   table ``rho[m, i]`` at ``HU = hu_min + i * hu_step`` (the HU clamped into
   the table, linear between entries): one vector load per sample (the fast
   kernel stores each entry's values with the slopes to the next);
3. ``L_m += rho_m * dt``.

The result per ray is ``L_m = 0.1 * sum_k rho_m(HU_k) * dt`` in g/cm^2
(density g/cm^3 times mm, and 1 cm = 10 mm).

Label maps
----------
With a ``labels`` volume (uint8, same shape as HU) a sample takes the label of
the nearest voxel centre (ties to the upper voxel: ``floor(q + 1/2)``,
clamped into the volume) and adds ``rho[label](HU) * dt`` to that channel
only; the density comes from the trilinear HU through the row of the label
(a label model's table gives each label its HU -> density calibration).

Precision
---------
``fast=True``: sample positions, interpolation and the per-ray sums in
float32 (entry, exit and step in float64), as the attenuation kernel's
rendering path; ``fast=False``: float64 throughout (the table is still given
in float32 and widened).  The march box (voxel-edge space) skips the part of
each ray outside which every sample is known to give zero density
(:func:`support_box`); the samples keep the positions of the full box, so the
result does not change.

Threads: on the CPU the rays are split into fixed contiguous ranges, one Warp
launch per range on its own thread (:mod:`synxray.kernels.threads`); every
ray writes only its own output, so there are no atomics and the result does
not depend on the thread count.  On CUDA one launch covers all rays.
"""

import threading

import numpy as np
import warp as wp

from synxray.kernels import threads as _threads
from synxray.kernels.ray_warp import (
    _ensure_loaded,
    edge_ray,
    lerp_index,
    lerp_index32,
    ray_box,
    sample32,
    sample_range,
    steps_of,
)
from synxray.kernels.ray_warp import _kernels as _ray_kernels

__all__ = ["MaterialVolume", "path_lengths", "support_box", "MAX_MATERIALS"]

wp.set_module_options({"enable_backward": False})

#: Largest number of channels (materials, or labels) one kernel accumulates.
MAX_MATERIALS = 64
# Warp wraps negative array indices (a compare and add per access); an index known to be >= 0 ANDed
# with this mask lets the compiler drop that code (1.45x -> 1.13x of the attenuation kernel's time on
# the chest CT, bench/RESULTS.md).  Only for indices already clamped to >= 0.
_NONNEG = wp.constant(0x7FFFFFFF)


@wp.func
def _nearest(q: float, n: int):
    return wp.clamp(int(wp.floor(q + 0.5)), 0, n - 1)


@wp.func
def _nearest64(q: wp.float64, n: int):
    return wp.clamp(int(wp.floor(q + wp.float64(0.5))), 0, n - 1)


def _make(m: int, fast: bool, labelled: bool):
    """The kernel for ``m`` channels, float32 (``fast``) or float64 sampling, HU or label-map materials."""
    return _fast_kernel(m, labelled) if fast else _exact_kernel(m, labelled)


def _fast_kernel(m: int, labelled: bool):
    """``material_fast``: float32 positions, HU and table (one load of values and slopes per sample)."""
    vec = wp.types.vector(length=m, dtype=wp.float32)
    vec2 = wp.types.vector(length=2 * m, dtype=wp.float32)

    @wp.kernel(module="unique")
    def material_fast(
        hu: wp.array3d(dtype=wp.float32),
        labels: wp.array3d(dtype=wp.uint8),
        table: wp.array(dtype=vec2),
        table_rows: wp.array2d(dtype=wp.float32),
        hu_min: float,
        inv_hstep: float,
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        out: wp.array(dtype=vec),
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        full = wp.vec3d(wp.float64(hu.shape[0]), wp.float64(hu.shape[1]), wp.float64(hu.shape[2]))
        t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
        acc = vec()
        dt = wp.float64(0.0)
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
            q0d = uo + (t0 + wp.float64(0.5) * dt) * ud - half
            q0 = wp.vec3(float(q0d[0]), float(q0d[1]), float(q0d[2]))
            dq = wp.vec3(float(dt * ud[0]), float(dt * ud[1]), float(dt * ud[2]))
            nt = table.shape[0]
            for k in range(k0, k1):
                q = q0 + float(k) * dq
                h = (sample32(hu, q) - hu_min) * inv_hstep
                i, f = lerp_index32(h, nt)
                i = i & _NONNEG  # >= 0 after the clamp
                if wp.static(labelled):
                    lab = (
                        int(
                            labels[
                                _nearest(q[0], hu.shape[0]) & _NONNEG,
                                _nearest(q[1], hu.shape[1]) & _NONNEG,
                                _nearest(q[2], hu.shape[2]) & _NONNEG,
                            ]
                        )
                        & _NONNEG
                    )
                    acc[lab] = acc[lab] + wp.lerp(table_rows[lab, i], table_rows[lab, i + 1], f)
                else:
                    # one load: the M values at entry i and the M slopes to entry i + 1
                    pk = table[i]
                    for c in range(wp.static(m)):
                        acc[c] = acc[c] + pk[c] + f * pk[c + wp.static(m)]
        out[r] = acc * float(wp.float64(0.1) * dt)

    return material_fast


def _exact_kernel(m: int, labelled: bool):
    """``material_exact``: float64 positions and interpolation of the float32 HU volume and table."""
    vecd = wp.types.vector(length=m, dtype=wp.float64)
    vec = wp.types.vector(length=m, dtype=wp.float32)
    sample64 = _ray_kernels("float32", "sample")  # float64 trilinear of a float32 volume, edge-space position

    @wp.kernel(module="unique")
    def material_exact(
        hu: wp.array3d(dtype=wp.float32),
        labels: wp.array3d(dtype=wp.uint8),
        table: wp.array(dtype=vec),
        table_rows: wp.array2d(dtype=wp.float32),
        hu_min: wp.float64,
        inv_hstep: wp.float64,
        inv_s: wp.vec3d,
        orig: wp.array(dtype=wp.vec3d),
        dirs: wp.array(dtype=wp.vec3d),
        lo: wp.vec3d,
        hi: wp.vec3d,
        step: wp.float64,
        out: wp.array(dtype=vecd),
    ):
        r = wp.tid()
        uo, ud = edge_ray(orig[r], dirs[r], inv_s)
        full = wp.vec3d(wp.float64(hu.shape[0]), wp.float64(hu.shape[1]), wp.float64(hu.shape[2]))
        t0, t1, _a0, _a1 = ray_box(uo, ud, wp.vec3d(), full)
        acc = vecd()
        dt = wp.float64(0.0)
        if t1 > t0:
            n, dt = steps_of(t0, t1, step)
            k0, k1 = sample_range(uo, ud, lo, hi, t0, dt, n)
            half = wp.vec3d(wp.float64(0.5), wp.float64(0.5), wp.float64(0.5))
            nt = table.shape[0]
            one = wp.float64(1.0)
            for k in range(k0, k1):
                u = uo + (t0 + (wp.float64(k) + wp.float64(0.5)) * dt) * ud
                q = u - half
                h = (sample64(hu, u) - hu_min) * inv_hstep
                i, f, _g = lerp_index(h, nt)
                if wp.static(labelled):
                    lab = int(
                        labels[
                            _nearest64(q[0], hu.shape[0]), _nearest64(q[1], hu.shape[1]), _nearest64(q[2], hu.shape[2])
                        ]
                    )
                    acc[lab] = (
                        acc[lab] + wp.float64(table_rows[lab, i]) * (one - f) + wp.float64(table_rows[lab, i + 1]) * f
                    )
                else:
                    a = table[i]
                    b = table[i + 1]
                    for c in range(wp.static(m)):
                        acc[c] = acc[c] + wp.float64(a[c]) * (one - f) + wp.float64(b[c]) * f
        out[r] = acc * (wp.float64(0.1) * dt)

    return material_exact


_KERNELS: dict = {}
_LOCK = threading.Lock()


def _kernel(m, fast, labelled):
    key = (int(m), bool(fast), bool(labelled))
    with _LOCK:
        if key not in _KERNELS:
            _KERNELS[key] = _make(*key)
    return _KERNELS[key]


def _check_table(table, hu_step):
    t = np.asarray(table)
    if t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 2:
        raise ValueError(f"density table must be (M, N) with M >= 1 materials and N >= 2 HU entries, got {t.shape}")
    if t.shape[0] > MAX_MATERIALS:
        raise ValueError(f"at most {MAX_MATERIALS} materials per pass, got {t.shape[0]}; merge materials")
    if not np.isfinite(t).all() or (t < 0).any():
        raise ValueError("density table must be finite and >= 0 (g/cm^3)")
    if not np.isfinite(hu_step) or hu_step <= 0:
        raise ValueError(f"density table step must be a positive HU increment, got {hu_step!r}")
    return np.ascontiguousarray(t, dtype=np.float32)


def support_box(hu: np.ndarray, table: np.ndarray, hu_min: float, hu_step: float, labelled: bool = False):
    """Voxel-edge march box outside of which every sample has zero density in every channel, float64 (lo, hi).

    The table is zero for every HU at or below ``h_z`` (the largest such
    entry; ``-inf`` if the first entry is not zero).  A voxel is empty if its
    HU is at most ``h_z``; trilinear HU between empty voxels is at most ``h_z``
    too, so only samples within half a voxel of a non-empty voxel can add
    anything: the box of the non-empty voxels grown by half a voxel (as the
    trilinear attenuation kernel's box).  Label maps: the full box (the
    label, not the HU, picks the row).  An all-empty volume gives an empty
    box.
    """
    shape = np.asarray(hu.shape, dtype=np.float64)
    full = (np.zeros(3), shape)
    t = np.asarray(table)
    if labelled:
        return full
    nonzero = (t != 0).any(axis=0)
    first = int(np.argmax(nonzero)) if nonzero.any() else t.shape[1]
    if first == 0:
        return full
    h_z = hu_min + (first - 1) * hu_step
    mask = np.asarray(hu) > np.float32(h_z)
    nz = [np.flatnonzero(mask.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    if any(len(x) == 0 for x in nz):
        return np.zeros(3), np.zeros(3)
    lo = np.array([x[0] for x in nz], dtype=np.float64)
    hi = np.array([x[-1] + 1 for x in nz], dtype=np.float64)
    return np.maximum(lo - 0.5, 0.0), np.minimum(hi + 0.5, shape)


class MaterialVolume:
    """HU, labels and the density table resident on one Warp device (what :func:`path_lengths` launches on).

    Parameters
    ----------
    hu : array_like (n, h, w)
        HU per voxel (converted to float32), axes (slice, row, column).
    table : array_like (M, N)
        Partial density of each material at ``HU = hu_min + i * hu_step``, g/cm^3
        (:meth:`synxray.physics.MaterialModel.density_table`).
    hu_min, hu_step : float
        HU of the first entry and HU between entries.
    labels : array_like (n, h, w) of int, optional
        Label map (values ``0..M-1``, stored as uint8): a sample adds only to
        the channel of its nearest voxel's label, from that row of the table.
    device : str
        Warp device.
    """

    @classmethod
    def from_model(cls, hu, model, labels=None, device="cpu"):
        """From a :class:`synxray.physics.MaterialModel` (its default :meth:`density_table`)."""
        tab = model.density_table()
        if model.is_label_model and labels is None:
            raise ValueError("a label model needs labels= (an integer map of the HU volume's shape)")
        if labels is not None and not model.is_label_model:
            raise ValueError("labels are for a label model (MaterialModel.from_labels)")
        return cls(hu, tab.table, tab.hu_min, tab.step, labels=labels, device=device)

    def __init__(self, hu, table, hu_min, hu_step, labels=None, device="cpu"):
        hu = np.ascontiguousarray(hu, dtype=np.float32)
        if hu.ndim != 3 or hu.size == 0:
            raise ValueError(f"HU volume must be a non-empty 3-D array [n, h, w], got shape {hu.shape}")
        self.table_host = _check_table(table, float(hu_step))
        self.m = int(self.table_host.shape[0])
        self.hu_min = float(hu_min)
        self.hu_step = float(hu_step)
        self.labelled = labels is not None
        if self.labelled:
            lab = np.asarray(labels)
            if lab.shape != hu.shape:
                raise ValueError(f"labels shape {lab.shape} differs from the HU volume's {hu.shape}")
            if not np.issubdtype(lab.dtype, np.integer) or lab.min() < 0 or lab.max() >= self.m:
                raise ValueError(f"labels must be integers in 0..{self.m - 1} (one per material of the table)")
            lab = np.ascontiguousarray(lab, dtype=np.uint8)
        else:
            lab = np.zeros((1, 1, 1), np.uint8)
        self.device = device
        self.shape = hu.shape
        vec = wp.types.vector(length=self.m, dtype=wp.float32)
        self.hu = wp.array(hu, dtype=wp.float32, device=device)
        self.labels = wp.array(lab, dtype=wp.uint8, device=device)
        self.table = wp.array(np.ascontiguousarray(self.table_host.T), dtype=vec, device=device)
        # the fast kernel's table: entry i holds the M values and the M slopes to entry i + 1 (about
        # 10 % faster on the chest CT than two entries and a lerp; the last slope is 0)
        tt = self.table_host.T
        slope = np.diff(tt, axis=0, append=tt[-1:])
        vec2 = wp.types.vector(length=2 * self.m, dtype=wp.float32)
        self.packed = wp.array(np.ascontiguousarray(np.concatenate([tt, slope], axis=1)), dtype=vec2, device=device)
        self.rows = wp.array(self.table_host, dtype=wp.float32, device=device)
        self.box = support_box(hu, self.table_host, self.hu_min, self.hu_step, self.labelled)


def path_lengths(
    res: MaterialVolume, spacing, origins, directions, step, *, box=None, threads=None, fast=True, on_device=False
):
    """Per-material path lengths ``L_m`` (g/cm^2) along each ray, one pass over the samples.

    Parameters
    ----------
    res : MaterialVolume
        HU volume (n, h, w) float32, density table (M, N) g/cm^3 at
        ``HU = hu_min + i * hu_step``, optional uint8 label map, on a device.
    spacing : (float, float, float)
        mm per voxel along axes 0, 1, 2.
    origins, directions : numpy.ndarray, float64 (R, 3)
        Ray origins (CT frame, mm) and unit directions.
    step : float
        Sampling step (mm), as the trilinear attenuation kernel.
    box : (lo, hi), optional
        March box in voxel-edge space; default ``res.box``.
    threads : int, optional
        CPU threads (default ``$SYNXRAY_THREADS`` or all CPUs); ignored on CUDA.
    fast : bool
        float32 sampling and sums (default) or float64 throughout.
    on_device : bool
        Return the Warp array (R,) of M-vectors on ``res``'s device instead of
        a NumPy copy (``wp.to_torch`` views it as (R, M) without a copy; on
        CUDA the copy would be a device-to-host transfer of every path length).

    Returns
    -------
    numpy.ndarray, float32 (fast) or float64, (R, M)
        g/cm^2 per ray and channel (a Warp array with ``on_device=True``).
    """
    o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} must have the same shape (R, 3)")
    fast = bool(fast) and min(res.shape) >= 2  # the float32 stencil needs two voxels per axis
    kern = _kernel(res.m, fast, res.labelled)
    dev = res.device
    _ensure_loaded(kern, dev)
    R = len(o)
    ftype = wp.float32 if fast else wp.float64
    vec = wp.types.vector(length=res.m, dtype=ftype)
    out = wp.zeros(R, dtype=vec, device=dev)
    if R == 0:
        return out if on_device else out.numpy().reshape(0, res.m)
    wo = wp.array(o, dtype=wp.vec3d, device=dev)
    wd = wp.array(d, dtype=wp.vec3d, device=dev)
    lo, hi = (wp.vec3d(*(float(v) for v in b)) for b in (res.box if box is None else box))
    inv_s = wp.vec3d(*(1.0 / float(s) for s in spacing))
    if fast:
        hmin, ihs = float(res.hu_min), float(1.0 / res.hu_step)
    else:
        hmin, ihs = wp.float64(res.hu_min), wp.float64(1.0 / res.hu_step)

    def run(_p, a, b):
        wp.launch(
            kern,
            dim=b - a,
            device=dev,
            inputs=[
                res.hu,
                res.labels,
                res.packed if fast else res.table,
                res.rows,
                hmin,
                ihs,
                inv_s,
                wo[a:b],
                wd[a:b],
                lo,
                hi,
                wp.float64(step),
                out[a:b],
            ],
        )

    if wp.get_device(dev).is_cpu:
        n = _threads.resolve_threads(threads)
        parts = _threads.partition(R, max(1, min(n, R // 256)))
    else:
        parts = [(0, R)]
    _threads.run_parts(run, parts)
    return out if on_device else out.numpy().reshape(R, res.m)

"""Public rendering API: one view, many views of a resident volume, raw (S, D).

Conventions (SPEC 1, 2, 4): volume ``uint8 [n, h, w]`` = (slice, row, column);
angles ``(tx, ty)`` in degrees, ``M = Rx(tx) @ Ry(ty)``; at (0, 0) rays run
along axis 0; detector ``(H, W)`` bins one voxel pitch apart, centred on the
volume centre, default ``(h, w)``.  A bin's value is ``I = lam * S / D`` with
``S = sum w(g)`` and ``D`` the count of voxels in the bin (air included);
empty bins are 0.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np
import torch

from synxray._shared import devices
from synxray._shared.checks import check_number
from synxray._shared.memory import check_memory
from synxray.ct.volume import as_gray
from synxray.kernels.fixed_point import fixed_matrix
from synxray.kernels.threads import resolve_threads
from synxray.parallel.lut import DEFAULT_LAM, as_lut
from synxray.parallel.rotation import MAX_AXIS, rotation_matrix, walk_axis

__all__ = ["Projector", "render", "project", "COUNT_CACHE", "SPLATS", "ACCUMULATE"]


def _check_angles(angles) -> tuple[float, float]:
    try:
        tx, ty = angles
    except (TypeError, ValueError):
        raise TypeError(f"angles must be a pair (tx, ty) of degrees, got {angles!r}") from None
    for a in (tx, ty):
        if isinstance(a, bool) or not isinstance(a, (Real, np.floating, np.integer)):
            raise TypeError(f"angles must be real numbers of degrees, got {angles!r}")
        if not math.isfinite(float(a)):
            raise ValueError(f"angles must be finite, got {angles!r}")
    return float(tx), float(ty)


def _check_detector(detector_shape, shape) -> tuple[int, int]:
    if detector_shape is None:
        return int(shape[1]), int(shape[2])
    try:
        H, W = detector_shape
    except (TypeError, ValueError):
        raise TypeError(f"detector_shape must be a pair (H, W) of positive ints, got {detector_shape!r}") from None
    for v in (H, W):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"detector_shape must be a pair (H, W) of positive ints, got {detector_shape!r}")
        if v <= 0 or v > MAX_AXIS:
            raise ValueError(f"detector_shape entries must be in 1..{MAX_AXIS}, got {detector_shape!r}")
    if H * W > 2**31 - 1:
        raise ValueError(f"detector_shape {detector_shape!r} has more bins than the kernels index")
    return int(H), int(W)


#: Largest brightness ``lam`` (the thesis uses 2.5 to 4.5; beyond this every bin saturates at 255).
MAX_LAM = 1000.0


def _check_lam(lam) -> float:
    """The one rule for ``lam`` (parallel and C-arm projectors, CLI, server): a number in 0..MAX_LAM."""
    return check_number(lam, f"lam must be a number in 0..{MAX_LAM:g} (the thesis uses 2.5 to 4.5)", lo=0, hi=MAX_LAM)


SPLATS = ("nearest", "bilinear")
ACCUMULATE = ("float32", "float64", "fixed")
#: Largest supersampling factor (keeps fixed-point sums inside int64).
MAX_SUPERSAMPLE = 4


def _check_mode(splat, supersample, accumulate, air_threshold, shape):
    if splat not in SPLATS:
        raise ValueError(f"unknown splat {splat!r}; choose one of {', '.join(SPLATS)}")
    if accumulate not in ACCUMULATE:
        raise ValueError(f"unknown accumulate {accumulate!r}; choose one of {', '.join(ACCUMULATE)}")
    if (
        isinstance(supersample, bool)
        or not isinstance(supersample, (int, np.integer))
        or not 1 <= supersample <= MAX_SUPERSAMPLE
    ):
        raise ValueError(f"supersample must be an integer in 1..{MAX_SUPERSAMPLE}, got {supersample!r}")
    if air_threshold is not None and (
        isinstance(air_threshold, bool)
        or not isinstance(air_threshold, (int, np.integer))
        or not 0 <= air_threshold <= 256
    ):
        raise ValueError(f"air_threshold must be None or a gray level in 0..256, got {air_threshold!r}")
    if accumulate == "fixed":
        # per-bin sums: at most ~4 s^3 sqrt(3) L contributions of at most 2**40.3 each
        worst = 4 * int(supersample) ** 3 * 1.7321 * max(shape)
        if worst >= 2**22:
            raise ValueError(
                f"accumulate='fixed' with supersample={supersample} supports rays up to "
                f"{int(2**22 / (4 * supersample**3 * 1.7321))} voxels; use float64 for this volume"
            )
    return splat, int(supersample), accumulate, air_threshold


from synxray._shared.cache import COUNT_CACHE  # noqa: E402  (one cache of counts, shared with the C-arm)
from synxray._shared.memory import COUNT_CACHE_ENV  # noqa: E402,F401  (its size in MiB, default 256)


class Projector:
    """A gray volume resident on one device, rendering any number of views.

    The volume and the weight table are uploaded once; kernels compile once
    per process (Warp caches them on disk too), so a loop over views costs
    only the kernel passes per view.  On the CPU the Warp array views the
    caller's array (no copy): do not modify it while the projector lives.

    Parameters
    ----------
    volume : array_like, shape (n, h, w)
        Gray volume, see :func:`synxray.ct.volume.as_gray`.
    lam : float
        Brightness lambda of the penetration rate ``p = lam / d``.
    lut : synxray.LUT or (segments, thresholds), optional
        Lookup table; the thesis's Table 3 by default.
    device : str, optional
        Warp device (``"cpu"``, ``"cuda:0"``, ...); default the preferred one.
    backend : {"auto", "warp", "numba"}
        ``"auto"`` (default): Warp on a CUDA device when one is present or
        asked for, else the faster CPU backend here (``devices.CPU_BACKEND``,
        from ``bench/RESULTS.md``).  Both CPU backends run on ``threads`` cores.
    detector_shape : (int, int), optional
        Detector bins ``(H, W)``; default ``(h, w)``.
    splat : {"nearest", "bilinear"}
        ``nearest`` is the thesis (one bin per voxel, ``floor(c + 0.5)``);
        ``bilinear`` spreads each voxel's weight and count over the 4 nearest
        bin centres (anti-aliased, D becomes fractional).
    supersample : int
        ``s``: each voxel is split into ``s**3`` sub-voxels at offsets
        ``(2m + 1) / (2s) - 1/2`` per axis, each carrying the voxel's value.
    accumulate : {"float32", "float64", "fixed"}
        Sum type.  ``fixed`` is int64 (S in units of 2**-32 of w, D in 2**-16
        of a count): exact, independent of summation order, identical on
        every device and thread count.
    air_threshold : int, optional
        Gray values below it get zero weight (an approximation that changes
        the result; D still counts those voxels).
    cache_counts : bool
        Reuse D across renders with the same geometry (see ``COUNT_CACHE``);
        a render with cached counts runs only the S pass, and from the
        projector's second pass on it reads only the voxels of non-zero weight
        (per-line extents, found once and kept with the projector).  Results
        are bit-identical to an uncached render wherever summation order is
        fixed (all CPU paths, and ``fixed`` everywhere).
    threads : int, optional
        CPU threads (partitions of the slice axis, each with private sums,
        added in a fixed order): default ``$SYNXRAY_THREADS``, else every CPU
        available.  Results do not depend on timing; ``fixed`` sums do not
        depend on the thread count either.  Ignored on CUDA.

    Notes
    -----
    The extents and the volume are the projector's: modifying the array it
    was built from while the projector lives gives wrong images.  Detector
    and sweep allocations are checked against :func:`memory_limit` before
    anything is allocated.
    """

    def __init__(
        self,
        volume,
        *,
        lam=DEFAULT_LAM,
        lut=None,
        device=None,
        backend="auto",
        detector_shape=None,
        splat="nearest",
        supersample=1,
        accumulate="float32",
        air_threshold=None,
        cache_counts=True,
        threads=None,
    ):
        self.backend, self.device = devices.resolve(backend, device)
        gray = as_gray(volume)
        if max(gray.shape) > MAX_AXIS:
            raise ValueError(f"volume axis of {max(gray.shape)} voxels exceeds the supported {MAX_AXIS}")
        self.shape = gray.shape
        self.detector_shape = _check_detector(detector_shape, gray.shape)
        self.lam = _check_lam(lam)
        self.lut = as_lut(lut)
        self.splat, self.supersample, self.accumulate, self.air_threshold = _check_mode(
            splat, supersample, accumulate, air_threshold, gray.shape
        )
        self.cache_counts = bool(cache_counts)
        self.threads = resolve_threads(threads)
        weights = self.lut.weights()
        if air_threshold:
            weights = weights.copy()
            weights[: int(air_threshold)] = 0.0
        self._weights = weights
        self._ext = None  # per-line extents of non-zero weight, found on the second pass
        self._box = None
        self._passes = 0
        self._scratch = None
        H, W = self.detector_shape
        self._check_bins(1)
        if self.backend == "warp":
            wp = devices._wp()
            self._wp = wp
            self._cpu = devices.is_cpu(self.device)
        else:
            self._cpu = True
        if self.accumulate == "fixed":
            self._method, wtab = "fixed", np.round(weights * 65536.0).astype(np.int64)
        elif self.splat == "nearest" and self.supersample == 1 and self.accumulate == "float32":
            # float32 weights (as every backend uses), summed in float64 on the CPU
            self._method = "direct"
            wtab = weights.astype(np.float32).astype(np.float64) if self._cpu else weights.astype(np.float32)
        else:
            self._method, wtab = "splat", weights.astype(np.float64)
        if self.backend == "warp":
            # on the CPU the Warp array views the host volume (no second copy); on a GPU it is uploaded once
            self._host = gray
            self._vol = wp.array(gray.reshape(-1), dtype=wp.uint8, device=self.device, copy=not self._cpu)
            self._wtab = wp.array(wtab, device=self.device)
            sdt, ddt = {"direct": (wp.float32, wp.int32), "fixed": (wp.int64, wp.int64)}.get(
                self._method, (wp.float64, wp.float64) if self.accumulate == "float64" else (wp.float32, wp.float32)
            )
            self._S = wp.zeros(H * W, dtype=sdt, device=self.device)
            self._D = wp.zeros(H * W, dtype=ddt, device=self.device)
        else:
            self._vol = gray
            self._wtab = wtab

    def _check_bins(self, views):
        """Refuse, before allocating, a detector (times views) whose arrays exceed :func:`memory_limit`."""
        H, W = self.detector_shape
        # S and D (<= 16 B), private float64/int64 sums per thread (<= 16 B each), the output and
        # a cached D copy (<= 12 B) per bin; a sweep adds 4 B per bin and view
        per_bin = 16 + 16 * self.threads + 12
        need = H * W * per_bin + 4 * H * W * max(0, views - 1)
        what = f"a detector of {H} rows x {W} columns" + (f" over {views} views" if views > 1 else "")
        check_memory(need, what)

    # -- internals ------------------------------------------------------------
    def _extents(self):
        """Per-line extents of non-zero weight, each backend by its own kernel (found once)."""
        if self._ext is None:
            if self.backend == "warp":
                from synxray.kernels import project_warp

                self._ext = project_warp.line_extents(self._vol, self._weights, self.shape)
            else:
                from synxray.kernels import project_numba

                self._ext = project_numba.line_extents(self._vol, self._weights, self.threads)
        return self._ext

    def _nonzero_box(self):
        """Half-open index box of the voxels of non-zero weight (all ``(0, 0)`` if there are none)."""
        if self._box is None:
            ext = self._extents()
            ext = (ext.numpy() if self.backend == "warp" else ext).reshape(self.shape[0], self.shape[1], 2)
            full = ext[..., 1] > ext[..., 0]
            if not full.any():
                self._box = ((0, 0), (0, 0), (0, 0))
            else:
                ii = np.flatnonzero(full.any(axis=1))
                jj = np.flatnonzero(full.any(axis=0))
                self._box = (
                    (int(ii[0]), int(ii[-1]) + 1),
                    (int(jj[0]), int(jj[-1]) + 1),
                    (int(ext[..., 0][full].min()), int(ext[..., 1][full].max())),
                )
        return self._box

    def _count_key(self, angles):
        return (
            self.shape,
            self.detector_shape,
            angles,
            self.splat,
            self.supersample,
            self.accumulate,
            self.backend,
            self.device,
        )

    def _accumulate(self, angles):
        """(S, D) of one view, flat, in the accumulation dtypes."""
        angles = _check_angles(angles)
        m = rotation_matrix(*angles)
        q = fixed_matrix(m)
        key = self._count_key(angles)
        cached = COUNT_CACHE.get(key) if self.cache_counts else None
        count = cached is None
        # a projector's first pass reads every voxel (one-call renders pay nothing for the crop);
        # later S-only passes visit only the voxels of non-zero weight, in the same order
        crop = not count and self._passes > 0
        self._passes += 1
        mode = dict(splat=self.splat, supersample=self.supersample)
        if self.backend == "numba":
            S, D = self._accumulate_numba(q, count, crop, mode)
            if count:
                if self.cache_counts:
                    COUNT_CACHE.put(key, D, D.nbytes)
            else:
                D = cached
            return S, D
        if self._cpu:
            self._accumulate_warp_cpu(q, count, crop, mode)
        else:
            self._accumulate_warp_cuda(m, q, count, cached, crop, mode)
        if count:
            if self.cache_counts:
                COUNT_CACHE.put(key, self._wp.clone(self._D), self._D.capacity)
            return self._S, self._D
        return self._S, cached

    def _accumulate_numba(self, q, count, crop, mode):
        """``(S, D)`` NumPy arrays of one view from the Numba kernels (``D`` zero when not ``count``)."""
        from synxray.kernels import project_numba

        dtype = np.float64 if self.accumulate == "float64" else np.float32
        ext = self._extents() if crop and self._method == "direct" else None
        box = self._nonzero_box() if crop and self._method != "direct" else None
        S, D = project_numba.accumulate(
            self._vol,
            self._wtab,
            q,
            self.detector_shape,
            self.threads,
            method=self._method,
            count=count,
            box=box,
            ext=ext,
            dtype=dtype,
            **mode,
        )
        return S, D

    def _accumulate_warp_cpu(self, q, count, crop, mode):
        """Fill ``self._S`` (and ``self._D`` when ``count``) with the Warp CPU kernels, on ``self.threads`` threads."""
        from synxray.kernels import project_warp

        method = "rows" if self._method == "direct" else self._method
        ext = self._extents() if crop and method == "rows" else None
        box = self._nonzero_box() if crop and method != "rows" else None
        project_warp.accumulate_cpu(
            self._vol,
            self._wtab,
            q,
            self.shape,
            self.detector_shape,
            self._S.numpy(),
            self._D.numpy() if count else None,
            method,
            threads=self.threads,
            count=count,
            box=box,
            ext=ext,
            **mode,
        )

    def _accumulate_warp_cuda(self, m, q, count, cached, crop, mode):
        """Fill ``self._S`` (and ``self._D`` when ``count``, else read the ``cached`` counts) on a CUDA device."""
        from synxray.kernels import project_warp

        method = self._method
        box = self._nonzero_box() if crop else None
        if method == "direct" and count:
            axis, method = walk_axis(m), "lines"  # run-accumulating walks along the rays
        else:
            axis = 0  # neighbouring threads read neighbouring columns (coalesced)
        self._S.zero_()
        if count:
            self._D.zero_()
        if self._scratch is None:
            self._scratch = (self._wp.empty_like(self._S), self._wp.empty_like(self._D))
        project_warp.accumulate_blocked(
            self._vol,
            self._wtab,
            q,
            self.shape,
            self.detector_shape,
            axis,
            self._S,
            self._D if count else cached,
            method,
            ray_axis=walk_axis(m),
            count=count,
            box=box,
            scratch=self._scratch,
            **mode,
        )

    def _scale(self):
        # fixed point: S / D carries 2**-32 / 2**-16; sub-voxel counts cancel in the ratio
        return self.lam / 65536.0 if self.accumulate == "fixed" else None

    def _intensity_into(self, S, D, out) -> None:
        if self.backend == "numba":
            from synxray.kernels import project_numba

            project_numba.intensity(S, D, self.lam, out, self._scale())
        else:
            from synxray.kernels import project_warp

            project_warp.intensity(S, D, self.lam, out, self._scale())

    def _new_output(self, shape):
        if self.backend == "numba":
            arr = np.empty(shape, dtype=np.float32)
            return arr, torch.from_numpy(arr)
        arr = self._wp.empty(shape, dtype=self._wp.float32, device=self.device)
        return arr, self._wp.to_torch(arr)

    # -- public ---------------------------------------------------------------
    def project(self, angles) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw accumulation arrays of one view.

        Returns
        -------
        S : torch.Tensor, shape (H, W)
            Sum of ``w(g)`` per bin, in voxel units.
        D : torch.Tensor, shape (H, W)
            Voxel count per bin (fractional for bilinear / supersampled).

        float32 S and int32 D in the default mode; otherwise both float64
        (float32 for float32 sums), divided by ``supersample**3`` and by the
        fixed-point units, so that ``I = lam * S / D`` holds in every mode.
        """
        S, D = self._accumulate(angles)
        H, W = self.detector_shape
        if self.backend == "warp":
            S, D = self._wp.to_torch(self._wp.clone(S)), self._wp.to_torch(self._wp.clone(D))
        else:
            S, D = torch.from_numpy(S.copy()), torch.from_numpy(D.copy())
        S, D = S.view(H, W), D.view(H, W)
        if self._method == "direct":
            return S, D
        sub = float(self.supersample**3)
        if self.accumulate == "fixed":
            return S.double() / (2.0**32 * sub), D.double() / (65536.0 * sub)
        return S / sub, D / sub

    def render(self, angles=(0.0, 0.0)) -> torch.Tensor:
        """One view: ``I = lam * S / D``, a float32 tensor (H, W) on the projector's device.

        The tensor shares memory with the Warp output array (``wp.to_torch``).
        """
        out, tensor = self._new_output(self.detector_shape)
        S, D = self._accumulate(angles)
        self._intensity_into(S, D, out)
        return tensor

    def sweep(self, angles) -> torch.Tensor:
        """Many views: a float32 tensor (V, H, W) for a sequence of V angle pairs."""
        pairs = [_check_angles(a) for a in angles]
        if not pairs:
            raise ValueError("sweep needs at least one (tx, ty) angle pair")
        self._check_bins(len(pairs))
        out, tensor = self._new_output((len(pairs),) + self.detector_shape)
        for v, a in enumerate(pairs):
            S, D = self._accumulate(a)
            self._intensity_into(S, D, out[v])
        return tensor


def render(
    volume, angles=(0.0, 0.0), *, lam=DEFAULT_LAM, lut=None, device=None, backend="auto", detector_shape=None, **mode
) -> torch.Tensor:
    """Render one synthetic X-ray: the thesis's bin values ``I = lam * S / D``.

    Parameters
    ----------
    volume : array_like, shape (n, h, w)
        Gray volume, ``uint8`` (slice, row, column).
    angles : (float, float)
        ``(tx, ty)`` in degrees: tx about the row axis (C-arm orbit), ty about
        the column axis (tilt); any finite value, reduced modulo 360.
    lam, lut, device, backend, detector_shape
        See :class:`Projector`.
    **mode
        ``splat``, ``supersample``, ``accumulate``, ``air_threshold``,
        ``cache_counts``, ``threads``: see :class:`Projector`.

    Notes
    -----
    Each call builds a :class:`Projector` (on the CPU a view of the array, no
    copy) and reads every voxel once; the count cache saves the counts but
    costs no extra pass.  For many views of one volume keep a ``Projector``:
    from its second view on it reads only the non-air voxels.  A projector is
    not reused across calls, since the caller may change the array between them.

    Returns
    -------
    torch.Tensor, shape (H, W), float32
        On the chosen device; ``clip(I, 0, 255)`` is the 8-bit display image.

    Examples
    --------
    >>> import numpy as np, synxray
    >>> vol = np.full((4, 8, 8), 200, np.uint8)
    >>> img = synxray.render(vol, angles=(0.0, 0.0), device="cpu")
    >>> tuple(img.shape), img.dtype
    ((8, 8), torch.float32)
    """
    return Projector(
        volume, lam=lam, lut=lut, device=device, backend=backend, detector_shape=detector_shape, **mode
    ).render(angles)


def project(volume, angles=(0.0, 0.0), *, lut=None, device=None, backend="auto", detector_shape=None, **mode):
    """Raw ``(S, D)`` of one view, each a tensor (H, W); see :meth:`Projector.project`."""
    return Projector(volume, lut=lut, device=device, backend=backend, detector_shape=detector_shape, **mode).project(
        angles
    )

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

from synxray import devices
from synxray.geometry import MAX_AXIS, fixed_matrix, rotation_matrix, walk_axis
from synxray.lut import DEFAULT_LAM, as_lut
from synxray.volume import as_gray

__all__ = ["Projector", "render", "project"]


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


def _check_lam(lam) -> float:
    if isinstance(lam, bool) or not isinstance(lam, (Real, np.floating, np.integer)) or not math.isfinite(float(lam)) or lam < 0:
        raise ValueError(f"lam must be a finite non-negative number (the thesis uses 2.5 to 4.5), got {lam!r}")
    return float(lam)


class Projector:
    """A gray volume resident on one device, rendering any number of views.

    The volume and the weight table are uploaded once; kernels compile once
    per process (Warp caches them on disk too), so a loop over views costs
    only the two kernel passes per view.

    Parameters
    ----------
    volume : array_like, shape (n, h, w)
        Gray volume, see :func:`synxray.volume.as_gray`.
    lam : float
        Brightness lambda of the penetration rate ``p = lam / d``.
    lut : synxray.LUT or (segments, thresholds), optional
        Lookup table; the thesis's Table 3 by default.
    device : str, optional
        Warp device (``"cpu"``, ``"cuda:0"``, ...); default the preferred one.
    backend : {"warp", "numba"}
        ``"numba"`` runs on the CPU with both cores.
    detector_shape : (int, int), optional
        Detector bins ``(H, W)``; default ``(h, w)``.
    """

    def __init__(self, volume, *, lam=DEFAULT_LAM, lut=None, device=None, backend="warp", detector_shape=None):
        self.backend, self.device = devices.resolve(backend, device)
        gray = as_gray(volume)
        if max(gray.shape) > MAX_AXIS:
            raise ValueError(f"volume axis of {max(gray.shape)} voxels exceeds the supported {MAX_AXIS}")
        self.shape = gray.shape
        self.detector_shape = _check_detector(detector_shape, gray.shape)
        self.lam = _check_lam(lam)
        self.lut = as_lut(lut)
        weights = self.lut.weights().astype(np.float32)
        H, W = self.detector_shape
        if self.backend == "warp":
            wp = devices._wp()
            self._wp = wp
            self._cpu = wp.get_device(self.device).is_cpu
            # on the CPU the Warp array views the host volume (no second copy); on a GPU it is uploaded once
            self._host = gray
            self._vol = wp.array(gray.reshape(-1), dtype=wp.uint8, device=self.device, copy=not self._cpu)
            self._wtab = wp.array(weights, dtype=wp.float32, device=self.device)
            self._S = wp.zeros(H * W, dtype=wp.float32, device=self.device)
            self._D = wp.zeros(H * W, dtype=wp.int32, device=self.device)
        else:
            self._vol = gray
            self._wtab = weights

    # -- internals ------------------------------------------------------------
    def _accumulate(self, angles):
        """Fill the scratch (S, D) of one view; returns them flat."""
        m = rotation_matrix(*_check_angles(angles))
        q = fixed_matrix(m)
        if self.backend == "numba":
            from kernels import project_numba

            return project_numba.accumulate(self._vol, self._wtab, q, self.detector_shape)
        from kernels import project_warp

        # CPU: per-voxel adds along the contiguous column axis; GPU: run-accumulating walks along the rays
        axis, method = (2, "direct") if self._cpu else (walk_axis(m), "lines")
        self._S.zero_()
        self._D.zero_()
        project_warp.accumulate(self._vol, self._wtab, q, self.shape, self.detector_shape, axis,
                                self._S, self._D, method)
        return self._S, self._D

    def _intensity_into(self, S, D, out) -> None:
        if self.backend == "numba":
            from kernels import project_numba

            project_numba.intensity(S, D, self.lam, out)
        else:
            from kernels import project_warp

            project_warp.intensity(S, D, self.lam, out)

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
        S : torch.Tensor, shape (H, W), float32
            Sum of ``w(g)`` per bin.
        D : torch.Tensor, shape (H, W), int32
            Voxel count per bin.
        """
        S, D = self._accumulate(angles)
        H, W = self.detector_shape
        if self.backend == "numba":
            return torch.from_numpy(S.reshape(H, W)), torch.from_numpy(D.reshape(H, W))
        wp = self._wp
        return wp.to_torch(wp.clone(S)).view(H, W), wp.to_torch(wp.clone(D)).view(H, W)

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
        out, tensor = self._new_output((len(pairs),) + self.detector_shape)
        for v, a in enumerate(pairs):
            S, D = self._accumulate(a)
            self._intensity_into(S, D, out[v])
        return tensor


def render(volume, angles=(0.0, 0.0), *, lam=DEFAULT_LAM, lut=None, device=None, backend="warp",
           detector_shape=None) -> torch.Tensor:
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
    return Projector(volume, lam=lam, lut=lut, device=device, backend=backend,
                     detector_shape=detector_shape).render(angles)


def project(volume, angles=(0.0, 0.0), *, lut=None, device=None, backend="warp", detector_shape=None):
    """Raw ``(S, D)`` of one view, each a tensor (H, W); see :meth:`Projector.project`."""
    return Projector(volume, lut=lut, device=device, backend=backend, detector_shape=detector_shape).project(angles)

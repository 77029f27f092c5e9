"""The ray-driven renderers: ``attenuation`` by :class:`synxray.carm.rays.RayProjector`, ``physics`` by
:class:`synxray.carm.physics.PhysicsProjector`, each at any level of detail.

A level ``L >= 1`` is the level's volume (the 2 x 2 x 2 mean, :mod:`synxray.carm.levels`) through the same
view, its isocentre written in the level's frame; level 0 is the same code with the native volume.  The
per-level projectors are kept on the :class:`synxray.carm.volume.Field`, so every projector of one prepared
volume on one device shares them (the volume uploaded once).
"""

from __future__ import annotations

import numpy as np
import torch

from synxray._shared import cache as _cache
from synxray.carm import levels as _lv
from synxray.carm.counts import box_chords
from synxray.carm.geometry import pixel_rays
from synxray.carm.image import Stack
from synxray.carm.needle import Needle, needle_chord

__all__ = ["RayRenderer", "LutRayRenderer", "PhysicsRenderer"]


def _transmission(integ: torch.Tensor) -> torch.Tensor:
    """``exp(-integ)``.  On the CPU, up to a 1024^2 view, on one torch thread: waking torch's pool after the
    kernels' threads costs milliseconds, more than the exponentials (the values are the same either way)."""
    if integ.device.type != "cpu" or integ.numel() > 2**20:
        return torch.exp(-integ)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return torch.exp(-integ)
    finally:
        torch.set_num_threads(n)


class RayRenderer:
    """``attenuation`` by one ray per pixel (trilinear mu, step half the smallest spacing), with a needle's chord.

    Parameters
    ----------
    field : synxray.carm.volume.Field
        The ``attenuation`` field (mu, 1/mm).
    backend : {"warp", "numba"}
        The ray kernels: :mod:`synxray.kernels.ray_warp` or its Numba cross-check.
    device, threads
        Warp device; CPU threads (None: the kernels' default).
    """

    def __init__(self, field, backend, device, threads, method="trilinear"):
        self.field, self.backend, self.device, self.threads = field, backend, device, threads
        self.method = method
        self.shape, self.spacing = field.shape, field.spacing

    def projector(self, L: int = 0):
        """The :class:`synxray.carm.rays.RayProjector` of level ``L`` (made once per field, device and backend)."""
        from synxray.carm.rays import RayProjector

        def make():
            # a padded level's box runs past the native box (odd axes): the rays see the native box only, which
            # is [0, n / 2**L] per axis in the level's voxel-edge space (levels module, "Odd sizes")
            clip = None if L == 0 else (np.zeros(3), np.asarray(self.shape, dtype=np.float64) / 2.0**L)
            return RayProjector(
                mu=self.volume(L),
                spacing=_lv.level_spacing(self.spacing, L),
                device=self.device,
                threads=self.threads,
                backend=self.backend,
                clip=clip,
                method=self.method,
            )

        return self.field.on_device(("rays", L, self.backend, str(self.device), self.threads, self.method), make)

    def volume(self, L: int):
        """What the rays integrate at level ``L``: mu (1/mm)."""
        return self.field.full_level(L)

    def prepare(self, L: int) -> None:
        """Build level ``L``'s projector (once), so that a timed render does not pay for it."""
        self.projector(L)

    def sweep(self, geoms, L: int, needle=None, seed=None) -> Stack:
        """``(exp(-integral), integral)`` stacked (V, H, W) on the device (zero copy)."""
        lg = [_lv.level_geometry(g, self.shape, self.spacing, L) for g in geoms]
        integ = self.projector(L).sweep(lg, on_device=True)
        if needle is not None:
            if not isinstance(needle, Needle):
                raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
            for v, g in enumerate(geoms):
                o, d = pixel_rays(g, self.shape, self.spacing)
                # the chord is computed on the host: one upload of H * W float32 per view with a needle
                chord = torch.from_numpy((needle.mu * needle_chord(needle, o, d)).astype(np.float32))
                integ[v] += chord.to(integ.device)
        return Stack(_transmission(integ), integ)


class LutRayRenderer(RayRenderer):
    """``lut`` by rays: ``I = lam * S / D`` with ``S`` the integral of the LUT weight ``w(g)`` along each pixel's
    ray (trilinear in the voxels' weights) and ``D`` the ray's chord through the volume box (mm).

    ``S / D`` is the path-length mean of ``w`` along the ray, the value the splat's ``S / D`` takes (SPEC 5's
    ``I*``, :mod:`synxray.carm.projector`); ``D`` depends on the geometry only and is kept in the count cache.
    A needle blends the pixel toward 255 by its transmission, as the splat does.
    """

    def __init__(self, field, backend, device, threads, lam, method="trilinear"):
        super().__init__(field, backend, device, threads, method)
        self.lam = float(lam)

    def volume(self, L: int):
        """The LUT weights ``w(g)`` per voxel, float32, at level ``L`` (the mean per cell)."""
        return self.field.weights_level(L)

    def chords(self, geoms, device):
        """``D``: each pixel's chord (mm) through the volume box, (V, H, W) float32 on ``device``."""

        def make(g):
            return torch.from_numpy(box_chords(g, self.shape, self.spacing).astype(np.float32)).to(device)

        key = ("carm", "chord", str(device), self.shape, self.spacing)
        return torch.stack([_cache.COUNT_CACHE.get_or_make(key + (g,), lambda g=g: make(g)) for g in geoms])

    def sweep(self, geoms, L: int, needle=None, seed=None) -> Stack:
        lg = [_lv.level_geometry(g, self.shape, self.spacing, L) for g in geoms]
        S = self.projector(L).sweep(lg, on_device=True)
        D = self.chords(geoms, S.device)
        img = torch.where(D > 0, S * (self.lam / torch.clamp(D, min=1e-30)), torch.zeros_like(S))
        if needle is not None:
            if not isinstance(needle, Needle):
                raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
            for v, g in enumerate(geoms):
                o, d = pixel_rays(g, self.shape, self.spacing)
                T = torch.from_numpy(np.exp(-needle.mu * needle_chord(needle, o, d)).astype(np.float32))
                T = T.to(img.device)
                img[v] = T * img[v] + (1.0 - T) * 255.0
        return Stack(img, None)


class PhysicsRenderer:
    """``physics``: material path lengths along the rays, a spectrum, a detector (:mod:`synxray.carm.physics`).

    The level-0 projector is made at once, so the physics options are checked when the renderer is made.
    """

    def __init__(self, field, device, threads, options: dict):
        from synxray.carm.physics import PhysicsProjector

        self.field, self.device, self.threads, self.options = field, device, threads, dict(options)
        self.shape, self.spacing = field.shape, field.spacing
        self._levels = {0: PhysicsProjector(field.data, self.spacing, device=device, threads=threads, **options)}

    def projector(self, L: int = 0):
        """The :class:`synxray.carm.physics.PhysicsProjector` of level ``L`` (the step scales with the voxel)."""
        if L not in self._levels:
            from synxray.carm.physics import PhysicsProjector

            kw = dict(self.options)
            if kw.get("step") is not None:
                kw["step"] = float(kw["step"]) * 2.0**L
            sp = _lv.level_spacing(self.spacing, L)
            self._levels[L] = PhysicsProjector(
                self.field.full_level(L), sp, device=self.device, threads=self.threads, **kw
            )
        return self._levels[L]

    prepare = RayRenderer.prepare

    def sweep(self, geoms, L: int, needle=None, seed=None) -> Stack:
        """``(image, integral, path_lengths, names)`` stacked on the device."""
        lg = [_lv.level_geometry(g, self.shape, self.spacing, L) for g in geoms]
        img, integ, paths, names = self.projector(L).sweep(
            lg, needle=_lv.level_needle(needle, self.spacing, L), seed=seed
        )
        return Stack(img, integ, paths, names)

"""C-arm rendering: a CT volume through a :class:`synxray.carm.Geometry`, with an optional needle.

Three models:

``model="lut"`` (the thesis, default)
    Each voxel's weight ``w(g)`` and its count go to the pixels its centre
    projects to (perspective divide in the cone beam); ``I = lam * S / D``
    as the parallel projector (SPEC 2, 4).  In the cone beam both are scaled
    by the footprint weight ``(sid / d)**2`` of the derivation below, so that
    ``S / D`` is the path-length mean of ``w`` along the ray (SPEC 5's
    ``I*``) rather than a count-weighted mean that favours tissue near the
    detector (where more voxels share a pixel).  With the parallel
    projection the weight is exactly 1: ``D`` is the thesis's voxel count.
    ``D`` depends on the geometry only and is cached per geometry.
``model="attenuation"`` (physical)
    ``mu = mu_water * (1 + HU / 1000)`` (clipped at 0), and per pixel the
    line integral ``p = int mu ds`` along the ray from the source through the
    pixel centre; ``image = exp(-p)``, ``p`` returned too.
``model="physics"`` (materials, spectrum, detector; :mod:`synxray.carm_physics`)
    The same rays accumulate one density-weighted path length per material
    (g/cm^2) in one pass; a tube spectrum through them gives the polychromatic
    detector signal, with optional scatter, quantum and electronic noise and
    detector blur; ``integral = -log(I / I0)``, ``image`` in the chosen
    ``look``, ``path_lengths`` and ``materials`` returned too.

Splats (``splat``, both models)
    ``"area"`` (default): each (sub-)voxel's footprint, a box of its
    projected size, integrated over the pixels it covers; footprints of the
    voxel lattice tile the detector at every depth, so the image has no grid
    artefacts.  ``"nearest"``: the pixel ``floor(row + 0.5)``, thesis-exact
    with ``supersample=1`` (its default); where a projected voxel is smaller
    or larger than a pixel the voxel grid beats against the pixel grid and
    draws a bright/dark cross through the principal point (all depths in
    phase there) and banding.  ``"bilinear"``: a one-pixel tent, which beats
    the same way, weaker, wherever the projected voxel is not one pixel.

Derivation of the voxel-driven line integral (attenuation model)
----------------------------------------------------------------
The rays from the source through one pixel fill a thin pyramid of solid
angle ``Omega = a cos(theta) / L**2`` (pixel area ``a = pr * pc``, ``L`` the
source-to-pixel distance, ``theta`` the ray's angle to the central ray).  Its
cross-section at distance ``s`` from the source is ``Omega s**2``, so the
volume integral of ``mu`` over the pyramid is ``int mu(s) Omega s**2 ds``
and the line integral is that volume integral divided by ``Omega s**2``.
A voxel of volume ``V`` at depth ``d`` (distance along the central ray) and
``s = d / cos(theta)`` contributes ``mu V / (Omega s**2)``; with
``L = sdd / cos(theta)`` this is ``mu V sdd**2 / (a cos(theta) d**2)``.  The
kernels therefore add ``mu / d**2`` per voxel (split over pixels by the
splat weights), and the finishing pass multiplies by
``V / pixel_factor = V sdd**2 / (a cos(theta))`` of the pixel.  For the
parallel projection ``d = 1`` and the factor is ``V / a``: the sum of
``mu`` times the path step.  A voxel's footprint on the detector thus
grows with its magnification ``sdd / d`` while its weight falls with it, so
the integral is not biased by where along the ray the tissue lies.  When a
projected voxel is larger than a pixel (strong magnification or thick
slices) splatting leaves gaps; ``supersample=(s0, s1, s2)`` splits each
voxel into sub-voxels (``supersample="auto"``, :func:`auto_supersample`,
picks the smallest split that keeps every sub-voxel's footprint under the
splat's limit at the depth nearest the source, i.e. at every depth).
"""

from __future__ import annotations

import math
from numbers import Real
from typing import NamedTuple

import numpy as np
import torch

from synxray import devices
from synxray.carm import Geometry, Needle, axis_tables, line_extents, needle_chord, pixel_rays, sweep_geometries
from synxray.lut import DEFAULT_LAM, as_lut
from synxray.volume import MAX_VOXELS, as_gray, hu_to_gray

__all__ = ["CarmProjector", "CarmImage", "render_carm", "auto_supersample", "body_mask", "MODELS", "SPLATS",
           "MU_WATER", "AUTO_AIR_HU"]

#: Accepted values of ``model``.
MODELS = ("lut", "attenuation", "physics")
#: Accepted values of ``splat`` (kernel mode numbers 0, 1, 2).
SPLATS = ("nearest", "bilinear", "area")
#: Largest projected sub-voxel (pixels) each splat takes without gaps or beating: ``auto_supersample``'s bound.
_FOOTPRINT_LIMIT = {"nearest": 1.0, "bilinear": 1.0, "area": 4.0}
#: Geometries whose counts ``D`` a projector keeps (lut model).
_COUNT_CACHE = 64
#: Linear attenuation of water at about 70 keV (1/mm), SPEC 5.
MU_WATER = 0.02


class CarmImage(NamedTuple):
    """One rendered view (or a stack of them).

    Attributes
    ----------
    image : torch.Tensor, float32, (H, W) or (V, H, W)
        ``lut``: the thesis bin values ``I`` (display ``clip(I, 0, 255)``).
        ``attenuation``: the transmission ``exp(-integral)`` in 0..1.
        ``physics``: the chosen ``look`` (default the transmission ``I / I0``).
    integral : torch.Tensor or None
        ``attenuation``: the line integral ``int mu ds`` (dimensionless);
        ``physics``: the polychromatic ``-log(I / I0)``; None for ``lut``.
    path_lengths : torch.Tensor or None
        ``physics``: float32 (M, H, W) or (V, M, H, W), g/cm^2 of each
        material along each pixel's ray (a needle's metal as a channel);
        None for the other models.
    materials : tuple of str or None
        ``physics``: the names of the ``path_lengths`` channels.
    """

    image: torch.Tensor
    integral: torch.Tensor | None
    path_lengths: torch.Tensor | None = None
    materials: tuple | None = None


def _spacing(spacing, volume) -> tuple[float, float, float]:
    """mm per voxel along axes 0, 1, 2: the argument, else the Volume's, else 1 mm."""
    from synxray.io import _check_spacing

    if spacing is None:
        spacing = getattr(volume, "spacing", None)
    return (1.0, 1.0, 1.0) if spacing is None else _check_spacing(spacing)


def _hu_of(volume) -> np.ndarray:
    """HU float32 [n, h, w] from a Volume (its ``hu``, else its gray), a float HU array, or a gray uint8 array."""
    if hasattr(volume, "gray"):
        hu = getattr(volume, "hu", None)
        if hu is None:
            volume = volume.gray
        else:
            volume = hu
    if type(volume).__module__.startswith("torch"):
        volume = volume.detach().cpu().numpy()
    arr = np.asarray(volume)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"volume dtype {arr.dtype} is not supported; pass HU as float or gray as uint8")
    if arr.ndim != 3:
        raise ValueError(f"volume must be 3-D [n, h, w] (slice, row, column), got {arr.ndim}-D shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"volume is empty (shape {arr.shape}); every axis needs at least one voxel")
    if arr.size > MAX_VOXELS:
        raise ValueError(f"volume has {arr.size} voxels, more than the {MAX_VOXELS} the kernels index")
    if arr.dtype == np.uint8:
        # gray to HU by the inverse of the thesis window (SPEC 1)
        return (arr.astype(np.float32) * np.float32(2000.0 / 255.0) - np.float32(1000.0))
    if not np.isfinite(arr).all():
        raise ValueError("HU volume holds NaN/inf values; replace them before rendering")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _gray_of(volume) -> np.ndarray:
    if hasattr(volume, "gray"):
        return as_gray(volume.gray)
    arr = volume.detach().cpu().numpy() if type(volume).__module__.startswith("torch") else np.asarray(volume)
    if np.issubdtype(arr.dtype, np.floating) and arr.ndim == 3 and arr.size and np.isfinite(arr).all() \
            and (arr.min() < 0 or arr.max() > 255):
        return hu_to_gray(arr)  # a float array outside 0..255 is HU
    return as_gray(arr)


def _check_choice(name, v, options):
    if not isinstance(v, str) or v not in options:
        raise ValueError(f"unknown {name} {v!r}; choose one of {', '.join(options)}")
    return v


def max_magnification(geometry: Geometry, shape, spacing) -> float:
    """Largest magnification ``sdd / d`` over the volume box (its corner nearest the source); 1 for parallel.

    A box reaching behind the source (``d <= 0`` at a corner) gives ``inf``.
    """
    if geometry.projection != "cone":
        return 1.0
    P = geometry.matrix(shape, spacing)
    corners = np.array([[a, b, c, 1.0] for a in (-0.5, shape[0] - 0.5) for b in (-0.5, shape[1] - 0.5)
                        for c in (-0.5, shape[2] - 0.5)])
    d = float((corners @ P[2]).min())
    return geometry.sdd / d if d > 0 else math.inf


def auto_supersample(geometry: Geometry, spacing, shape=None, splat="area") -> tuple[int, int, int]:
    """Smallest per-axis split keeping every sub-voxel's projection under the splat's limit at every depth.

    The bound is the sub-voxel's extent times the largest magnification over
    the volume (:func:`max_magnification`; the isocentre's ``sdd / sid`` when
    ``shape`` is None) over the smaller pixel pitch, for any orientation (each
    axis on its own, a conservative rule).  The limit is 4 pixels for
    ``area`` (the widest footprint box its kernels spread, so a voxel up to
    4 pixels wide needs no split) and 1 pixel for ``nearest`` and
    ``bilinear``.  Capped at 8 per axis.
    """
    m = geometry.magnification if shape is None else max_magnification(geometry, shape, spacing)
    limit = min(geometry.pixel_pitch) * _FOOTPRINT_LIMIT[splat]
    return tuple(int(min(8, max(1, math.ceil(s * m / limit - 1e-9)))) if math.isfinite(m) else 8 for s in spacing)


def _check_supersample(s, geometry, spacing, shape=None, splat="area") -> tuple[int, int, int]:
    if isinstance(s, str):
        if s != "auto":
            raise ValueError(f"supersample must be an int >= 1, three ints or 'auto', got {s!r}")
        return auto_supersample(geometry, spacing, shape, splat)
    if isinstance(s, (int, np.integer)) and not isinstance(s, bool):
        s = (s, s, s)
    try:
        t = tuple(s)
    except TypeError:
        raise TypeError(f"supersample must be an int >= 1, three ints or 'auto', got {s!r}") from None
    if len(t) != 3 or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 16 for v in t):
        raise ValueError(f"supersample must be an int in 1..16 or three of them, got {s!r}")
    return tuple(int(v) for v in t)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    labels, count = ndimage.label(mask)
    if count <= 1:
        return mask
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def body_mask(hu: np.ndarray, air_hu: float) -> np.ndarray:
    """The body: the largest 6-connected component of ``hu >= air_hu``, bool of ``hu``'s shape.

    An approximation: it removes the couch, the padding outside the scan
    circle and air noise wherever they do not touch the body, and also any
    tissue not connected to the largest part (an arm apart from the trunk);
    air inside the body (lungs, bowel) stays, as it is enclosed.
    """
    return _largest_component(np.asarray(hu) >= np.float32(air_hu))


def _crop_box(nonzero: np.ndarray):
    """``(offset, slices)`` of the smallest box holding every True voxel (a 1-voxel box at 0 if none)."""
    idx = []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        anyv = nonzero.any(axis=other)
        nz = np.flatnonzero(anyv)
        idx.append((int(nz[0]), int(nz[-1]) + 1) if nz.size else (0, 1))
    return tuple(lo for lo, _ in idx), tuple(slice(lo, hi) for lo, hi in idx)


#: ``air_hu="auto"``: the lut model's threshold from the error table in bench/RESULTS.md (<= 0.06 % relative L2
#: on the chest CT, a quarter less work); the attenuation model keeps every voxel (-950 HU already costs 0.75 %).
AUTO_AIR_HU = {"lut": -900.0, "attenuation": None, "physics": None}


def _check_air(air_hu, body, model="lut", splat="area"):
    if isinstance(air_hu, str):
        if air_hu != "auto":
            raise ValueError(f"air_hu must be None, 'auto' or a finite HU value, got {air_hu!r}")
        # the thesis's nearest mode stays exact
        air_hu = None if splat == "nearest" else AUTO_AIR_HU[model]
        if body and air_hu is None:
            raise ValueError(f"body=True needs an explicit air_hu for model {model!r} with splat {splat!r}")
    if air_hu is not None and (isinstance(air_hu, bool) or not isinstance(air_hu, (Real, np.floating, np.integer))
                               or not math.isfinite(float(air_hu))):
        raise ValueError(f"air_hu must be None, 'auto' or a finite HU value, got {air_hu!r}")
    if not isinstance(body, bool):
        raise TypeError(f"body must be True or False, got {body!r}")
    if body and air_hu is None:
        raise ValueError("body=True needs air_hu (the HU threshold the body mask is taken at)")
    return None if air_hu is None else float(air_hu)


#: Accepted values of ``method``.
METHODS = ("ray", "splat")


def _check_method(method, model, backend, splat, supersample):
    if model == "physics":
        if splat is not None or supersample is not None or method not in (None, "ray"):
            raise ValueError("model='physics' casts rays (method='ray'); splat and supersample do not apply")
        if backend == "numba":
            raise ValueError("model='physics' runs on Warp; pass backend='warp' or 'auto'")
        return "ray"
    if method is None:
        # attenuation: the ray-driven kernel is the documented pixel, 8-14x more accurate and faster than the
        # area splat on the chest CT (bench/RESULTS.md, issue 11); asking for a splat mode selects the splat
        ray = model == "attenuation" and splat is None and supersample is None and backend != "numba"
        return "ray" if ray else "splat"
    _check_choice("method", method, METHODS)
    if method == "ray" and model != "attenuation":
        raise ValueError("method='ray' renders model='attenuation' only; use method='splat' for the lut model")
    return method


class CarmProjector:
    """A CT volume resident on one device, rendered through any number of C-arm geometries.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        A :class:`synxray.io.Volume` (its ``gray`` feeds ``lut``, its ``hu``
        feeds ``attenuation``), a float HU array, or a ``uint8`` gray array
        (converted to HU by the inverse of the thesis window for
        ``attenuation``).  Axes (slice, row, column).
    model : {"lut", "attenuation", "physics"}
    spacing : (float, float, float), optional
        mm per voxel along axes 0, 1, 2; default the Volume's, else 1 mm.
    lam, lut
        Brightness and lookup table of the ``lut`` model.
    mu_water : float
        1/mm; ``mu = mu_water * (1 + HU / 1000)``, clipped at 0.
    splat : {"area", "nearest", "bilinear"}, optional
        Default ``area`` (free of grid artefacts, module docstring);
        ``nearest`` with ``supersample=1`` is the thesis.
    supersample : int, (int, int, int), "auto" or None
        Sub-voxels per voxel along axes 0, 1, 2 (``"auto"``: see
        :func:`auto_supersample`, decided per geometry).  None (default):
        1 for ``nearest`` (thesis-exact counts), ``"auto"`` otherwise.
    air_hu : float, "auto" or None
        Voxels below this HU are air: no weight (``lut``) or ``mu = 0``
        (``attenuation``), so the kernels skip them.  An approximation (its
        effect on the image is tabulated in ``bench/RESULTS.md``); None keeps
        every voxel.  ``"auto"`` (default): :data:`AUTO_AIR_HU` of the model
        (-900 HU for ``lut``, None for ``attenuation``), None for
        ``splat="nearest"``.  ``lut`` counts ``D`` over the whole box either
        way.
    body : bool
        Keep only the largest connected component above ``air_hu``
        (:func:`body_mask`): drops the couch and the padding; an approximation.
    device, backend
        As :class:`synxray.Projector`.
    method : {"ray", "splat"}, optional
        Default: ``"ray"`` for ``attenuation`` unless ``splat`` or
        ``supersample`` is given (or ``backend="numba"``), else ``"splat"``.
        ``"splat"`` (the only one for ``lut``): the voxel-driven
        splat described above.  ``"ray"`` (``attenuation``; Warp on the
        projector's device, or with ``backend="numba"`` the Numba ray kernel,
        :mod:`synxray.kernels.ray_numba`, its cross-check): one ray per pixel (:mod:`synxray.raycast`: the
        documented pixel, trilinear ``mu``, step half the smallest spacing;
        ``splat`` and ``supersample`` do not apply).  ``bench/RESULTS.md`` (issue 11)
        has both methods' error and speed on the chest CT.
    threads : int, optional
        Warp on the CPU: threads per view, each filling a private accumulator
        over a fixed range of slices (:mod:`synxray.kernels.threads`; default
        ``$SYNXRAY_THREADS`` or every CPU).  Numba uses its own thread count.
    materials, labels, spectrum, kvp, mas, detector, noise, seed, look, window, blur, scatter, needle_material, step
        ``model="physics"`` only (:class:`synxray.carm_physics.PhysicsProjector`):
        a :class:`synxray.physics.MaterialModel` (default air, lung, soft
        tissue, bone from HU) and its label map; the tube spectrum (default
        SpekPy, 120 kVp, 2.5 mm Al: ``pip install 'synxray[physics]'``, or pass
        ``spectrum=Spectrum.monochromatic(E)``) or ``kvp`` for the default one;
        mAs (default 1); ``"energy_integrating"`` or ``"photon_counting"``;
        noise (True: Poisson; ``{"electronic": s}`` adds Gaussian noise of s
        flat-field photons), its seed; the image ``look`` (``"transmission"``,
        ``"log"``, ``"radiograph"``, ``"fluoroscopy"``) and its window;
        detector blur (Gaussian sigma in pixels or
        :func:`synxray.physics.detector_blur` keywords); scatter (a
        scatter-to-primary ratio or ``{"spr", "kernel_sigma_mm"}``, an
        approximation); the needle's metal (default ``"stainless_steel"``;
        ``Needle.mu`` is not used); the sampling step in mm (default half the
        smallest spacing).  ``lam``, ``lut``, ``mu_water``, ``air_hu`` and
        ``body`` do not apply.

    Notes
    -----
    The volume is cropped to the box of its non-air voxels (after ``air_hu``
    and ``body``); the ``lut`` counts still cover the whole volume box.
    """

    def __init__(self, volume, *, model="lut", spacing=None, lam=DEFAULT_LAM, lut=None, mu_water=MU_WATER,
                 splat=None, supersample=None, device=None, backend="warp", air_hu="auto", body=False, threads=None,
                 method=None, **physics):
        from synxray.kernels import threads as _threads

        self.model = _check_choice("model", model, MODELS)
        self.method = _check_method(method, self.model, backend, splat, supersample)
        self._physics = None
        if self.model == "physics":
            self._init_physics(volume, spacing, device, backend, air_hu, body, threads, physics)
            return
        if physics:
            raise TypeError(f"{', '.join(sorted(physics))}: only model='physics' takes these arguments")
        self.splat = _check_choice("splat", "area" if splat is None else splat, SPLATS)
        self.backend, self.device = devices.resolve(backend, device)
        self.spacing = _spacing(spacing, volume)
        if isinstance(lam, bool) or not isinstance(lam, (Real, np.floating, np.integer)) \
                or not math.isfinite(float(lam)) or lam < 0:
            raise ValueError(f"lam must be a finite non-negative number, got {lam!r}")
        self.lam = float(lam)
        if isinstance(mu_water, bool) or not isinstance(mu_water, (Real, np.floating, np.integer)) \
                or not math.isfinite(float(mu_water)) or mu_water <= 0:
            raise ValueError(f"mu_water must be a finite positive number (1/mm), got {mu_water!r}")
        self.mu_water = float(mu_water)
        self.air_hu = _check_air(air_hu, body, self.model, self.splat)
        self.body = body
        self.threads = _threads.resolve_threads(threads)
        if supersample is None:
            supersample = 1 if self.splat == "nearest" else "auto"
        self._supersample = supersample
        _check_supersample(supersample, Geometry(), self.spacing)  # validate early
        self.lut = as_lut(lut)
        keep = None
        if self.model == "lut":
            host = _gray_of(volume)
            if self.air_hu is not None:
                hu = _hu_of(volume) if self.body else None
                keep = body_mask(hu, self.air_hu) if self.body else host >= hu_to_gray(np.float32(self.air_hu))
                host = np.where(keep, host, np.uint8(0))  # w(0) = 0: no weight, still counted in D
        else:
            hu = _hu_of(volume)
            if self.air_hu is not None:
                keep = body_mask(hu, self.air_hu) if self.body else hu >= np.float32(self.air_hu)
            host = np.maximum(np.float32(self.mu_water) * (np.float32(1.0) + hu / np.float32(1000.0)), np.float32(0.0))
            if keep is not None:
                host = np.where(keep, host, np.float32(0.0))
            host = np.ascontiguousarray(host, dtype=np.float32)
        self.shape = tuple(int(v) for v in host.shape)
        self._ray = None
        if self.method == "ray":
            from synxray.raycast import RayProjector

            # backend="numba" asks for the Numba ray kernel, the cross-check of the Warp one
            self._ray = RayProjector(mu=host, spacing=self.spacing, device=self.device, threads=threads,
                                     backend="numba" if self.backend == "numba" else "warp")
        # the box of the voxels that add anything
        nonzero = (self.lut.weights() != 0)[host] if self.model == "lut" else host != 0
        #: voxels that add to the image (after ``air_hu`` and ``body``)
        self.voxels_kept = int(np.count_nonzero(nonzero))
        self._offset, box = _crop_box(nonzero)
        host = np.ascontiguousarray(host[box])
        self.crop_shape = tuple(int(v) for v in host.shape)
        if self.backend == "warp":
            from synxray.kernels import cone_warp as k

            wp = devices._wp()
            self._wp = wp
            self._cpu = wp.get_device(self.device).is_cpu
            self._host = host
            dt = wp.uint8 if self.model == "lut" else wp.float32
            self._vol = wp.array(host.reshape(-1), dtype=dt, device=self.device, copy=not self._cpu)
        else:
            from synxray.kernels import cone_numba as k

            self._cpu = True
            self._vol = host
        self._k = k
        self._extents = self._arr(line_extents(nonzero[box]))
        if self.model == "lut":
            self._wtab = self._arr(self.lut.weights().astype(np.float32))
        self._cache = None
        self._counts = {}

    def _init_physics(self, volume, spacing, device, backend, air_hu, body, threads, physics):
        from synxray.carm_physics import PhysicsProjector

        if (air_hu not in ("auto", None)) or body:
            raise ValueError("air_hu and body do not apply to model='physics' (air is a material there)")
        self.backend, self.device = devices.resolve("warp" if backend == "auto" else backend, device)
        self.spacing = _spacing(spacing, volume)
        from synxray.kernels import threads as _threads

        self.threads = _threads.resolve_threads(threads)
        self.splat = None
        hu = _hu_of(volume)
        self.shape = tuple(int(v) for v in hu.shape)
        self._physics = PhysicsProjector(hu, self.spacing, device=self.device, threads=threads, **physics)
        self._cpu = self._wp_is_cpu(self.device)
        self._counts = {}

    @staticmethod
    def _wp_is_cpu(device):
        return devices._wp().get_device(device).is_cpu

    # -- internals -------------------------------------------------------
    def _arr(self, a):
        if self.backend == "numba":
            return np.ascontiguousarray(a)
        return self._wp.array(np.ascontiguousarray(a), device=self.device)

    def _zeros(self, n):
        if self.backend == "numba":
            return np.zeros(n, dtype=np.float32)
        return self._wp.zeros(n, dtype=self._wp.float32, device=self.device)

    def _torch(self, a, shape):
        t = torch.from_numpy(a) if self.backend == "numba" else self._wp.to_torch(a)
        return t.view(*shape)

    def supersample_for(self, geometry: Geometry) -> tuple[int, int, int]:
        """The split ``(s0, s1, s2)`` a view through ``geometry`` uses."""
        if self._physics is not None:
            raise ValueError("model='physics' casts rays; it has no supersample")
        return _check_supersample(self._supersample, geometry, self.spacing, self.shape, self.splat)

    def _setup(self, geometry: Geometry):
        """Scratch arrays and per-geometry pixel tables, reused while the detector is unchanged."""
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        sub = self.supersample_for(geometry)
        key = (geometry.detector_shape, geometry.pixel_pitch, geometry.sdd if geometry.projection == "cone" else 0,
               geometry.principal_point, geometry.projection, sub)
        if self._cache is None or self._cache[0] != key:
            HW = geometry.detector_shape[0] * geometry.detector_shape[1]
            acc = self._k.accumulator_size(geometry.detector_shape)
            spare = self.threads - 1 if (self.backend == "warp" and self._cpu) else 0
            scratch = [self._zeros(acc) for _ in range(1 + spare)]  # S or A, then private parts
            scale = None
            if self.model == "attenuation":
                vsub = float(np.prod(self.spacing)) / float(np.prod(sub))
                scale = self._arr((vsub / geometry.pixel_factor()).astype(np.float32).reshape(-1))
            self._cache = (key, sub, scratch, scale, self._zeros(HW))
        return self._cache[1:]

    def _footprint(self, geometry: Geometry, sub) -> tuple[float, float]:
        """Area splat: a sub-voxel's projected extent in pixels times its depth, along detector rows and columns.

        The extent along a detector axis is the root sum of squares of the
        sub-voxel edges projected on it (the width of the box of equal second
        moment); for a view along a volume axis it is exactly the edge.
        """
        cam = geometry.camera_matrix(self.shape, self.spacing)[:3, :3]
        edge = np.asarray(self.spacing, dtype=np.float64) / np.asarray(sub, dtype=np.float64)
        ext = np.sqrt(((cam[:2] * edge[None, :]) ** 2).sum(axis=1))
        f = geometry.sdd if geometry.projection == "cone" else 1.0
        return float(ext[0] * f / geometry.pixel_pitch[0]), float(ext[1] * f / geometry.pixel_pitch[1])

    def _counts_for(self, geometry, sub, tables_full, mode, footprint, wscale, scratch):
        """The lut counts ``D`` of ``geometry`` (geometry only), computed once and kept (LRU)."""
        key = (geometry, sub, mode)
        D = self._counts.pop(key, None)
        if D is None:
            D = self._zeros(self._k.accumulator_size(geometry.detector_shape))
            self._k.accumulate_counts(tables_full, sub, self.shape, geometry.detector_shape, mode, footprint, wscale, D,
                                      *self._parts(scratch))
            while len(self._counts) >= _COUNT_CACHE:
                self._counts.pop(next(iter(self._counts)))
        self._counts[key] = D
        return D

    def _parts(self, scratch):
        return (scratch[1:],) if self.backend == "warp" else ()

    def _tables(self, P, shape, sub):
        return self._k.upload_tables(axis_tables(P, shape, sub), self.device)

    def _needle_extra(self, geometry, needle, HW):
        if needle is None:
            return None
        if not isinstance(needle, Needle):
            raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
        o, d = pixel_rays(geometry, self.shape, self.spacing)
        chord = needle_chord(needle, o, d)
        return self._arr((needle.mu * chord).astype(np.float32).reshape(-1))

    def _view(self, geometry, needle, image, integral):
        sub, scratch, scale, zero = self._setup(geometry)
        extra = self._needle_extra(geometry, needle, image.shape[0]) if needle is not None else zero
        P = geometry.matrix(self.shape, self.spacing)
        # the cropped box: voxel (i, j, k) of the crop is (i, j, k) + offset of the volume
        Pc = P.copy()
        Pc[:, 3] += P[:, :3] @ np.asarray(self._offset, dtype=np.float64)
        tables = self._tables(Pc, self.crop_shape, sub)
        mode = SPLATS.index(self.splat)
        fp = self._footprint(geometry, sub)
        det = geometry.detector_shape
        if self.model == "lut":
            wscale = geometry.sid**2 if geometry.projection == "cone" else 1.0
            D = self._counts_for(geometry, sub, self._tables(P, self.shape, sub), mode, fp, wscale, scratch)
            S = scratch[0]
            self._k.accumulate_weights(self._vol, self._extents, self._wtab, tables, sub, self.crop_shape, det, mode,
                                       fp, wscale, S, *self._parts(scratch))
            self._k.finish_lut(S, D, self.lam, det, extra, image)
        else:
            A = scratch[0]
            self._k.accumulate_attenuation(self._vol, self._extents, tables, sub, self.crop_shape, det, mode, fp, A,
                                           *self._parts(scratch))
            self._k.finish_attenuation(A, scale, det, extra, image, integral)

    # -- public ------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget the cached lut counts (the next view of each geometry computes them: 'cold')."""
        self._counts.clear()

    def render(self, geometry: Geometry, needle: Needle | None = None, seed=None) -> CarmImage:
        """One view through ``geometry``, with ``needle`` composited into it.

        ``seed`` (``physics`` with noise) overrides the projector's seed for
        this view.

        Returns
        -------
        CarmImage
            ``image`` (H, W) float32 on the projector's device; ``integral``
            (H, W) for ``attenuation``.  ``lut`` with a needle: the needle's
            transmission ``T = exp(-mu * chord)`` blends the pixel toward 255
            (bone-bright), ``I' = T * I + (1 - T) * 255``; ``attenuation``
            adds ``mu * chord`` to the line integral; ``physics`` adds the
            needle's metal as a path-length channel (:mod:`synxray.carm_physics`).
        """
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        return self.sweep([geometry], needle=needle, seed=seed)._replace_first()

    def sweep(self, geometries, needle: Needle | None = None, seed=None) -> "_Stack":
        """Many views: ``image`` (and ``integral``) stacked (V, H, W) for a sequence of geometries.

        All geometries must share the detector shape.  ``seed``: ``physics``
        only (view ``v`` draws its noise from ``SeedSequence([seed, v])``).
        """
        if seed is not None and self._physics is None:
            raise ValueError("seed applies to model='physics' (the noise); the other models are deterministic")
        geoms = sweep_geometries(geometries)
        det = geoms[0].detector_shape
        V, HW = len(geoms), det[0] * det[1]
        # before any allocation: outputs (image, integral), accumulators (S/A, D, one private part per
        # thread) and the ray path's per-view buffers, 4 to 8 bytes a pixel each
        from synxray.projector import _check_memory

        if self._physics is not None:
            # rays (three float64 copies, 144 B), path lengths (three float32 copies per channel), signal and
            # outputs per pixel; one view's detector temporaries
            m = len(self._physics.names) + 1
            _check_memory(V * HW * (144 + 12 * m + 24) + 16 * HW * (m + 8),
                          f"a C-arm physics sweep of {V} view(s) at {det[0]} rows x {det[1]} columns")
            return self._sweep_physics(geoms, needle, seed)
        _check_memory(8 * (3 * V * HW + (self.threads + 4) * (det[0] + 8) * (det[1] + 8)),
                      f"a C-arm sweep of {V} view(s) at {det[0]} rows x {det[1]} columns")
        if self._ray is not None:
            return self._sweep_ray(geoms, needle)
        img = self._zeros(V * HW)
        integ = self._zeros(V * HW) if self.model == "attenuation" else None
        for v, g in enumerate(geoms):
            sl = slice(v * HW, (v + 1) * HW)
            self._view(g, needle, img[sl], integ[sl] if integ is not None else None)
        return _Stack(self._torch(img, (V,) + det), None if integ is None else self._torch(integ, (V,) + det))

    def _sweep_ray(self, geoms, needle):
        """Attenuation by the ray-driven kernel (:mod:`synxray.raycast`), the needle's ``mu * chord`` added."""
        integ = self._ray.sweep(geoms)
        if needle is not None:
            if not isinstance(needle, Needle):
                raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
            for v, g in enumerate(geoms):
                o, d = pixel_rays(g, self.shape, self.spacing)
                integ[v] += torch.from_numpy((needle.mu * needle_chord(needle, o, d)).astype(np.float32))
        dev = "cpu" if self._cpu else self.device
        integ = integ.to(dev)
        return _Stack(torch.exp(-integ), integ)


    def _sweep_physics(self, geoms, needle, seed):
        img, integ, L, names = self._physics.sweep(geoms, needle=needle, seed=seed)
        dev = "cpu" if self._cpu else self.device
        return _Stack(img.to(dev), integ.to(dev), L.to(dev), names)


class _Stack(CarmImage):
    def _replace_first(self) -> CarmImage:
        return CarmImage(self.image[0], None if self.integral is None else self.integral[0],
                         None if self.path_lengths is None else self.path_lengths[0], self.materials)


def render_carm(volume, geometry: Geometry, *, model="lut", needle: Needle | None = None, spacing=None,
                lam=DEFAULT_LAM, lut=None, mu_water=MU_WATER, splat=None, supersample=None, device=None,
                backend="warp", air_hu="auto", body=False, threads=None, method=None, **physics) -> CarmImage:
    """Render one C-arm view of a CT volume, with an optional needle, in one call.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        See :class:`CarmProjector`.
    geometry : synxray.carm.Geometry
        Cone-beam or parallel geometry (mm, degrees).
    model : {"lut", "attenuation", "physics"}
        Thesis LUT model, physical line integral, or materials through a tube
        spectrum and a detector (:mod:`synxray.carm_physics`).
    needle : synxray.carm.Needle, optional
        Composited into the same image.
    spacing, lam, lut, mu_water, splat, supersample, device, backend, air_hu, body, threads, method
        See :class:`CarmProjector`.
    **physics
        ``model="physics"``: ``materials``, ``labels``, ``spectrum``, ``kvp``,
        ``mas``, ``detector``, ``noise``, ``seed``, ``look``, ``window``,
        ``blur``, ``scatter``, ``needle_material``, ``step``; see
        :class:`CarmProjector`.

    Returns
    -------
    CarmImage
        ``(image, integral, path_lengths, materials)``; ``integral`` is None
        for ``lut``, the last two are None except for ``physics``.

    Examples
    --------
    >>> import numpy as np, synxray
    >>> from synxray.carm import Geometry
    >>> hu = np.zeros((8, 8, 8), np.float32)          # water
    >>> g = Geometry(detector_shape=(8, 8), pixel_pitch=(1.0, 1.0), projection="parallel")
    >>> out = synxray.render_carm(hu, g, model="attenuation", device="cpu")
    >>> round(float(out.integral[4, 4]), 4)            # 8 mm of water
    0.16
    """
    proj = CarmProjector(volume, model=model, spacing=spacing, lam=lam, lut=lut, mu_water=mu_water, splat=splat,
                         supersample=supersample, device=device, backend=backend, air_hu=air_hu, body=body,
                         threads=threads, method=method, **physics)
    return proj.render(geometry, needle=needle)

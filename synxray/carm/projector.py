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
``model="physics"`` (materials, spectrum, detector; :mod:`synxray.carm.physics`)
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

from synxray._shared import devices
from synxray.carm import levels as _lv
from synxray.carm._volume import MU_WATER, _crop_box, _gray_of, _hu_of, _mu_of_hu, _spacing, body_mask
from synxray.carm.counts import band_plan, box_chords, box_counts
from synxray.carm.geometry import Geometry, pixel_rays, sweep_geometries
from synxray.carm.needle import Needle, needle_chord
from synxray.carm.splat import SPLATS, _check_supersample, axis_tables, line_extents, max_magnification
from synxray.ct.volume import hu_to_gray
from synxray.parallel.lut import DEFAULT_LAM, as_lut

__all__ = [
    "CarmProjector",
    "CarmImage",
    "Preview",
    "render_carm",
    "MODELS",
    "AUTO_AIR_HU",
    "PREVIEW_BUDGET_S",
    "PREVIEW_MIN_SIZE",
]

#: Accepted values of ``model``.
MODELS = ("lut", "attenuation", "physics")
#: Default frame budget of :meth:`CarmProjector.preview`, seconds (a live view at about 25 frames/s).
PREVIEW_BUDGET_S = 0.035
#: :meth:`CarmProjector.preview` halves the detector only while its smaller side keeps this many pixels.
PREVIEW_MIN_SIZE = 128
#: Geometries whose counts ``D`` a projector keeps (lut model).
_COUNT_CACHE = 64
from synxray._shared.memory import trim_cache  # noqa: E402  (the count-cache byte rule, shared with parallel)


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


def _check_choice(name, v, options):
    if not isinstance(v, str) or v not in options:
        raise ValueError(f"unknown {name} {v!r}; choose one of {', '.join(options)}")
    return v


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
    if air_hu is not None and (
        isinstance(air_hu, bool)
        or not isinstance(air_hu, (Real, np.floating, np.integer))
        or not math.isfinite(float(air_hu))
    ):
        raise ValueError(f"air_hu must be None, 'auto' or a finite HU value, got {air_hu!r}")
    if not isinstance(body, bool):
        raise TypeError(f"body must be True or False, got {body!r}")
    if body and air_hu is None:
        raise ValueError("body=True needs air_hu (the HU threshold the body mask is taken at)")
    return None if air_hu is None else float(air_hu)


#: ``counts="box"`` takes the closed form only where a (sub-)voxel's footprint at the isocentre is at most this
#: many pixels: larger footprints of the area splat do not tile the detector in an oblique view, the exact sums
#: beat with the lattice as the weights do (and cancel in ``S / D``), the closed form does not (chest CT, level 2
#: at 1.5 px: 7.7 gray levels off the exact counts; levels 0-1 under 1.25 px: at most 3; bench/RESULTS.md).
BOX_MAX_FOOTPRINT = 1.25
#: Accepted values of ``counts`` (the ``lut`` model's ``D``).
COUNTS = ("auto", "exact", "box")


def _check_counts(counts, splat):
    _check_choice("counts", counts, COUNTS)
    if counts == "auto":
        # the closed form is the area splat's continuum value; nearest and bilinear keep the thesis's exact sums
        return "box" if splat == "area" else "exact"
    if counts == "box" and splat != "area":
        raise ValueError(f"counts='box' is the area splat's closed form; use counts='exact' with splat={splat!r}")
    return counts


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
        # area splat on the chest CT (bench/RESULTS.md, issue 11), on Warp and Numba alike; asking for a splat
        # mode selects the splat
        ray = model == "attenuation" and splat is None and supersample is None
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
        A :class:`synxray.ct.volume.Volume` (its ``gray`` feeds ``lut``, its ``hu``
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
        ``supersample`` is given (either backend), else ``"splat"``.
        ``"splat"`` (the only one for ``lut``): the voxel-driven
        splat described above.  ``"ray"`` (``attenuation``; Warp on the
        projector's device, or with ``backend="numba"`` the Numba ray kernel,
        :mod:`synxray.kernels.ray_numba`, its cross-check): one ray per pixel (:mod:`synxray.carm.rays`: the
        documented pixel, trilinear ``mu``, step half the smallest spacing;
        ``splat`` and ``supersample`` do not apply).  ``bench/RESULTS.md`` (issue 11)
        has both methods' error and speed on the chest CT.
    lod : int or "auto"
        Level of detail (:mod:`synxray.carm.levels`).  ``0`` (default): the
        native volume, the accuracy against the float64 integrator that
        ``render_carm`` has always had (0.0006-0.004 % on the chest CT,
        bench/RESULTS.md).  An int ``L`` renders every view at level ``L`` of
        the 2 x 2 x 2 volume pyramid.  ``"auto"`` renders each view at the
        coarsest level whose voxel is at most
        :data:`synxray.carm.levels.LOD_FRACTION` of the pixel footprint at the
        isocentre: faster at large pixels, and less accurate (0.24-4.4 % off
        the float64 integrator on the chest CT at 4 mm pitch).  Per call:
        ``render(..., lod=)``; :meth:`preview` picks the level and detector
        size that fit a time budget.
    counts : {"auto", "exact", "box"}
        How the ``lut`` model gets its counts ``D`` (geometry only).
        ``"exact"``: the splat of every (sub-)voxel of the box, one pass over
        the whole box per new geometry (seconds on a native CT: the cost of a
        live view's every frame).  ``"box"``: the closed form of the area
        splat of the box, from each pixel's chord through it
        (:func:`synxray.carm.splat.box_counts`; milliseconds; 0.2-0.7 %
        relative L2 off the exact sums, all of it within a footprint of the
        box's silhouette and in the voxel lattice's beat, bench/RESULTS.md).
        ``"auto"`` (default): ``"box"`` for ``splat="area"``, ``"exact"``
        for ``nearest`` and ``bilinear`` (the thesis's counts).
    threads : int, optional
        Warp on the CPU: threads per view, each filling a private accumulator
        over a fixed range of slices (:mod:`synxray.kernels.threads`; default
        ``$SYNXRAY_THREADS`` or every CPU).  Numba uses its own thread count.
    materials, labels, spectrum, kvp, mas, detector, noise, seed, look, window, blur, scatter, needle_material, step
        ``model="physics"`` only (:class:`synxray.carm.physics.PhysicsProjector`):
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

    def __init__(
        self,
        volume,
        *,
        model="lut",
        spacing=None,
        lam=DEFAULT_LAM,
        lut=None,
        mu_water=MU_WATER,
        splat=None,
        supersample=None,
        device=None,
        backend="warp",
        air_hu="auto",
        body=False,
        threads=None,
        method=None,
        lod=0,
        counts="auto",
        **physics,
    ):
        from synxray.kernels import threads as _threads

        self.model = _check_choice("model", model, MODELS)
        self.lod = _lv.check_lod(lod)
        self._levels = {}
        self._timing = {}
        self.method = _check_method(method, self.model, backend, splat, supersample)
        self._physics = None
        if self.model == "physics":
            self._init_physics(volume, spacing, device, backend, air_hu, body, threads, physics)
            self.lod = _lv.check_lod(lod, self.shape)
            return
        if physics:
            raise TypeError(f"{', '.join(sorted(physics))}: only model='physics' takes these arguments")
        self.splat = _check_choice("splat", "area" if splat is None else splat, SPLATS)
        self.counts = _check_counts(counts, self.splat)
        self.backend, self.device = devices.resolve(backend, device)
        self.spacing = _spacing(spacing, volume)
        from synxray.parallel.projector import _check_lam

        self.lam = _check_lam(lam)  # one rule for lam, shared with the parallel projector
        if (
            isinstance(mu_water, bool)
            or not isinstance(mu_water, (Real, np.floating, np.integer))
            or not math.isfinite(float(mu_water))
            or mu_water <= 0
        ):
            raise ValueError(f"mu_water must be a finite positive number (1/mm), got {mu_water!r}")
        self.mu_water = float(mu_water)
        self.air_hu = _check_air(air_hu, body, self.model, self.splat)
        self.body = body
        self.threads = _threads.resolve_threads(threads)
        # a coarse level splats with the automatic split whatever the thesis default (a coarse voxel projects
        # larger than a pixel: nearest with no split would leave gaps)
        self._level_supersample = "auto" if supersample is None else supersample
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
            host = _mu_of_hu(hu, self.mu_water)
            if keep is not None:
                host = np.where(keep, host, np.float32(0.0))
            host = np.ascontiguousarray(host, dtype=np.float32)
        self.shape = tuple(int(v) for v in host.shape)
        self._ray = None
        if self.method == "ray":
            from synxray.carm.rays import RayProjector

            # backend="numba" asks for the Numba ray kernel, the cross-check of the Warp one
            self._ray = RayProjector(
                mu=host,
                spacing=self.spacing,
                device=self.device,
                threads=threads,
                backend="numba" if self.backend == "numba" else "warp",
            )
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
            self._cpu = devices.is_cpu(self.device)
            self._host = host
            dt = wp.uint8 if self.model == "lut" else wp.float32
            self._vol = wp.array(host.reshape(-1), dtype=dt, device=self.device, copy=not self._cpu)
        else:
            from synxray.kernels import cone_numba as k

            self._cpu = True
            self._vol = host
        self._k = k
        # the ray method never splats: no per-line extents (a pass over the volume, 0.1-0.3 s at 512^3)
        self._extents = None if self.method == "ray" else self._arr(line_extents(nonzero[box]))
        if self.model == "lut":
            self._wtab = self._arr(self.lut.weights().astype(np.float32))
        self._cache = None
        self._counts = {}
        #: (tiles, voxels) the last new lut count of a view splatted exactly (counts="box": its silhouette band)
        self.last_count_tiles = None
        self.lod = _lv.check_lod(lod, self.shape)

    def _init_physics(self, volume, spacing, device, backend, air_hu, body, threads, physics):
        from synxray.carm.physics import PhysicsProjector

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
        self.counts = None  # rays: no lut counts
        self._physics_args = (hu, dict(physics), threads)  # the levels' mean HU is made from it, on first use
        self._cpu = devices.is_cpu(self.device)
        self._counts = {}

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
        key = (
            geometry.detector_shape,
            geometry.pixel_pitch,
            geometry.sdd if geometry.projection == "cone" else 0,
            geometry.principal_point,
            geometry.projection,
            sub,
        )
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

    def _host_image(self, acc, det):
        """An accumulator as a host (H, W) array (Warp's padding dropped; a copy off the CPU)."""
        H, W = det
        if self.backend == "numba":
            return acc.reshape(H, W)
        P = int(self._k.PAD)
        return acc.numpy().reshape(H + 2 * P, W + 2 * P)[P : P + H, P : P + W]

    def _from_host(self, D, det):
        """A host (H, W) array as this backend's accumulator (float32; Warp's padding added)."""
        D = np.asarray(D, dtype=np.float32)
        if self.backend == "warp":
            D = np.pad(D.reshape(det), int(self._k.PAD))
        return self._arr(D.reshape(-1))

    def _counts_cached(self, key, make):
        D = self._counts.pop(key, None)
        if D is None:
            D = make()
        if trim_cache(self._counts, D, _COUNT_CACHE):  # $SYNXRAY_COUNT_CACHE_MB bounds the bytes (issue 23)
            self._counts[key] = D
        return D

    def _flat_torch(self, a):
        """A flat accumulator as a torch tensor on its device (zero-copy)."""
        return torch.from_numpy(a) if self.backend == "numba" else self._wp.to_torch(a)

    def _hybrid(self, geometry, wscale, S, lattice, shape, spacing, sub, fp, splat_exact):
        """``counts="box"``: the closed form of the native box with the exact splat on the silhouette band
        (:mod:`synxray.carm.counts`); the whole box counted exactly where the footprint is too large for the
        closed form or the shell would be the whole box.  The band's tiles are summed and merged on the device."""
        det = lattice.detector_shape
        iso = max(fp) / (lattice.sid if lattice.projection == "cone" else 1.0)
        if iso > BOX_MAX_FOOTPRINT:
            self.last_count_tiles = None
            return splat_exact((0, 0, 0), shape)
        chord = box_chords(geometry, self.shape, self.spacing)
        box = box_counts(geometry, self.shape, self.spacing, sub, wscale, chord=chord)
        # the widest footprint: the kernels' width ar / d at the depth nearest the source, capped as they cap it
        m = max_magnification(lattice, shape, spacing)
        f = (m / lattice.sdd) if lattice.projection == "cone" else 1.0
        cap = float(self._k.MAX_FOOTPRINT)
        fpx = min(max(fp) * f, cap) if math.isfinite(m) else cap
        # where S is zero, I = 0 whatever D: on the CPU the band is cut to S > 0 (a zero-copy read); on a GPU it
        # is not read back (more tiles, the same D)
        weighted = self._host_image(S, det) > 0 if self._cpu else np.ones(det, dtype=bool)
        band, tiles = band_plan(chord, weighted, lattice, shape, spacing, fpx)
        if tiles is None:
            self.last_count_tiles = None
            return splat_exact((0, 0, 0), shape)
        self.last_count_tiles = (len(tiles), sum(int(np.prod(sz)) for _, sz in tiles))
        D = self._from_host(box, det)
        if not tiles:
            return D
        parts = [splat_exact(off, size) for off, size in tiles]
        mask = self._from_host(band, det)
        if not self._cpu:
            self._wp.synchronize_device(self.device)  # the splats done before torch reads them
        shell = self._flat_torch(parts[0])
        for p in parts[1:]:
            shell += self._flat_torch(p)
        out = self._flat_torch(D)
        torch.where(self._flat_torch(mask) > 0, shell, out, out=out)
        if not self._cpu:
            torch.cuda.synchronize(torch.device(str(self.device)))  # written before a Warp kernel reads D
        return D

    def _counts_for(self, geometry, sub, mode, footprint, wscale, scratch, S):
        """The lut counts ``D`` of ``geometry`` (geometry only), computed once and kept (LRU); ``S`` (this view's
        weights, already summed) tells the hybrid where the band matters."""
        det = geometry.detector_shape
        P = geometry.matrix(self.shape, self.spacing)

        def splat_exact(off, size):
            Pt = P.copy()
            Pt[:, 3] += P[:, :3] @ np.asarray(off, dtype=np.float64)
            D = self._zeros(self._k.accumulator_size(det))
            self._k.accumulate_counts(
                self._tables(Pt, size, sub), sub, size, det, mode, footprint, wscale, D, *self._parts(scratch)
            )
            return D

        def make():
            if self.counts == "exact":
                return splat_exact((0, 0, 0), self.shape)
            return self._hybrid(geometry, wscale, S, geometry, self.shape, self.spacing, sub, footprint, splat_exact)

        return self._counts_cached((geometry, sub, mode, self.counts), make)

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
            S = scratch[0]
            self._k.accumulate_weights(
                self._vol,
                self._extents,
                self._wtab,
                tables,
                sub,
                self.crop_shape,
                det,
                mode,
                fp,
                wscale,
                S,
                *self._parts(scratch),
            )
            D = self._counts_for(geometry, sub, mode, fp, wscale, scratch, S)
            self._k.finish_lut(S, D, self.lam, det, extra, image)
        else:
            A = scratch[0]
            self._k.accumulate_attenuation(
                self._vol, self._extents, tables, sub, self.crop_shape, det, mode, fp, A, *self._parts(scratch)
            )
            self._k.finish_attenuation(A, scale, det, extra, image, integral)

    # -- levels of detail (synxray.carm.levels) ------------------------------
    @property
    def max_level(self) -> int:
        """The coarsest level this volume offers (:func:`synxray.carm.levels.max_level`)."""
        return _lv.max_level(self.shape)

    def level_for(self, geometry: Geometry, lod=None) -> int:
        """The level a view through ``geometry`` renders at: ``lod`` (default the projector's), ``"auto"`` resolved
        by :func:`synxray.carm.levels.auto_level`."""
        lod = self.lod if lod is None else _lv.check_lod(lod, self.shape)
        if lod == "auto":
            return _lv.auto_level(geometry, self.shape, self.spacing)
        return lod

    def _region(self):
        """Level 0 of the splat paths as an array aligned to ``2**max_level`` cells: the cropped volume with the
        zeros around it that the alignment needs (transient, made while a level is built)."""
        A = 2**self.max_level
        crop = self._host if self.backend == "warp" else self._vol
        lo = [(o // A) * A for o in self._offset]
        hi = [min(-(-(o + c) // A) * A, n) for o, c, n in zip(self._offset, self.crop_shape, self.shape)]
        reg = np.zeros([h - l for l, h in zip(lo, hi)], dtype=crop.dtype)
        sl = tuple(slice(o - l, o - l + c) for o, l, c in zip(self._offset, lo, self.crop_shape))
        reg[sl] = crop
        return reg, lo

    def _level_host(self, L):
        """Host data of level ``L >= 1``, made from level ``L - 1`` on first use and kept (module levels)."""
        st = self._levels.get(L)
        if st is not None:
            return st
        prev = self._level_host(L - 1) if L > 1 else None
        st = {"shape": _lv.level_shape(self.shape, L), "spacing": _lv.level_spacing(self.spacing, L)}
        if self._physics is not None:
            src = self._physics_args[0] if prev is None else prev["data"]
            st["data"] = _lv.reduce_mean(src)
        elif self._ray is not None:
            st["data"] = _lv.reduce_mean(self._ray.mu_host if prev is None else prev["data"])
        else:
            if prev is None:
                reg, lo = self._region()
            else:
                reg, lo = prev["data"], prev["lo"]
            if self.model == "lut":
                st["data"] = _lv.reduce_sum_count(reg, wtab=self.lut.weights() if prev is None else None)[0]
            else:
                st["data"] = _lv.reduce_mean(reg)
            st["lo"] = [v // 2 for v in lo]
        self._levels[L] = st
        return st

    def _level(self, L):
        """Device state of level ``L >= 1`` (its projector or its splat arrays), built on first use."""
        st = self._level_host(L)
        if "ready" in st:
            return st
        shape, sp = st["shape"], st["spacing"]
        if self._physics is not None:
            from synxray.carm.physics import PhysicsProjector

            hu, kw, threads = self._physics_args
            kw = dict(kw)
            if kw.get("step") is not None:
                kw["step"] = float(kw["step"]) * 2.0**L  # the step scales with the voxel
            st["proj"] = PhysicsProjector(st["data"], sp, device=self.device, threads=threads, **kw)
        elif self._ray is not None:
            from synxray.carm.rays import RayProjector

            # a padded level's box runs past the native box (odd axes): the rays see the native box only, which
            # is [0, n / 2**L] per axis in the level's voxel-edge space (levels module, "Odd sizes")
            st["proj"] = RayProjector(
                mu=st["data"],
                spacing=sp,
                device=self.device,
                threads=self._ray.threads,
                backend=self._ray.backend,
                clip=(np.zeros(3), np.asarray(self.shape, dtype=np.float64) / 2.0**L),
            )
        else:
            data, lo = st["data"], st["lo"]
            if self.model == "attenuation":
                # a padded cell (odd axis) holds the mean of the fine voxels it has: its mass is that mean times
                # the part of the cell inside the native box (the lut sums need nothing: they hold what exists)
                fr = [
                    np.clip(n - 2**L * (a + np.arange(m)), 0, 2**L).astype(np.float32) / 2**L
                    for n, a, m in zip(self.shape, lo, data.shape)
                ]
                data = data * (fr[0][:, None, None] * fr[1][None, :, None] * fr[2][None, None, :])
            nonzero = data != 0
            off, box = _crop_box(nonzero)
            crop = np.ascontiguousarray(data[box], dtype=np.float32)
            st["offset"] = tuple(int(a + b) for a, b in zip(lo, off))
            st["crop_shape"] = tuple(int(v) for v in crop.shape)
            st["extents"] = self._arr(line_extents(nonzero[box]))
            st["vol"] = self._arr(crop.reshape(-1)) if self.backend == "warp" else crop
            if self.model == "lut":
                # counts: fine voxels per cell over the whole box (partial cells at odd edges), the count volume
                # that the sum reduction of ones gives
                c = [np.minimum(2**L, n - 2**L * np.arange(m)).astype(np.float32) for n, m in zip(self.shape, shape)]
                C = np.ascontiguousarray(c[0][:, None, None] * c[1][None, :, None] * c[2][None, None, :])
                st["counts"] = C
                st["cvol"] = self._arr(C.reshape(-1)) if self.backend == "warp" else C
                full = np.zeros((shape[0] * shape[1], 2), dtype=np.int32)
                full[:, 1] = shape[2]
                st["cext"] = self._arr(full)
        st["ready"] = True
        return st

    def _level_scratch(self, det):
        key = ("level", det)
        if getattr(self, "_lscratch", None) is None or self._lscratch[0] != key:
            HW = det[0] * det[1]
            acc = self._k.accumulator_size(det)
            spare = self.threads - 1 if (self.backend == "warp" and self._cpu) else 0
            self._lscratch = (key, [self._zeros(acc) for _ in range(1 + spare)], self._zeros(HW))
        return self._lscratch[1:]

    def _view_level(self, geometry, needle, image, integral, L):
        """One splat view at level ``L >= 1``: the level's volume through the same view (module levels)."""
        st = self._level(L)
        shape, sp = st["shape"], st["spacing"]
        gL = _lv.level_geometry(geometry, self.shape, self.spacing, L)
        sub = _check_supersample(self._level_supersample, gL, sp, shape, self.splat)
        det = geometry.detector_shape
        scratch, zero = self._level_scratch(det)
        extra = self._needle_extra(geometry, needle, image.shape[0]) if needle is not None else zero
        P = gL.matrix(shape, sp)
        Pc = P.copy()
        Pc[:, 3] += P[:, :3] @ np.asarray(st["offset"], dtype=np.float64)
        tables = self._tables(Pc, st["crop_shape"], sub)
        mode = SPLATS.index(self.splat)
        cam = gL.camera_matrix(shape, sp)[:3, :3]
        edge = np.asarray(sp, dtype=np.float64) / np.asarray(sub, dtype=np.float64)
        ext = np.sqrt(((cam[:2] * edge[None, :]) ** 2).sum(axis=1))
        f = gL.sdd if gL.projection == "cone" else 1.0
        fp = (float(ext[0] * f / gL.pixel_pitch[0]), float(ext[1] * f / gL.pixel_pitch[1]))
        acc = scratch[0]
        self._k.accumulate_attenuation(
            st["vol"], st["extents"], tables, sub, st["crop_shape"], det, mode, fp, acc, *self._parts(scratch)
        )
        if self.model == "lut":
            # D of this level: the count volume through the same splat (both sums lack the sid**2 of the native
            # footprint weight; it cancels in S / D)
            def splat_exact(off, size):
                D = self._zeros(self._k.accumulator_size(det))
                if tuple(off) == (0, 0, 0) and tuple(size) == tuple(shape):
                    vol, ex, tab = st["cvol"], st["cext"], self._tables(P, shape, sub)
                else:
                    C = st["counts"][tuple(slice(o, o + n) for o, n in zip(off, size))]
                    vol = (
                        self._arr(np.ascontiguousarray(C).reshape(-1))
                        if self.backend == "warp"
                        else np.ascontiguousarray(C)
                    )
                    full = np.zeros((size[0] * size[1], 2), dtype=np.int32)
                    full[:, 1] = size[2]
                    ex = self._arr(full)
                    Pt = P.copy()
                    Pt[:, 3] += P[:, :3] @ np.asarray(off, dtype=np.float64)
                    tab = self._tables(Pt, size, sub)
                self._k.accumulate_attenuation(vol, ex, tab, sub, size, det, mode, fp, D, *self._parts(scratch))
                return D

            def make():
                if self.counts == "exact":
                    return splat_exact((0, 0, 0), shape)
                # the native box and voxel: a cell carries its fine voxels (counts.box_counts)
                return self._hybrid(geometry, 1.0, acc, gL, shape, sp, sub, fp, splat_exact)

            D = self._counts_cached((geometry, sub, mode, L, self.counts), make)
            self._k.finish_lut(acc, D, self.lam, det, extra, image)
        else:
            # the per-pixel scale depends on the detector and the split only: uploaded once per detector (H * W
            # float32), not per view, as _setup does at level 0
            skey = (
                L,
                det,
                geometry.pixel_pitch,
                geometry.sdd if geometry.projection == "cone" else 0,
                geometry.principal_point,
                geometry.projection,
                sub,
            )
            if getattr(self, "_lscale", None) is None or self._lscale[0] != skey:
                vsub = float(np.prod(sp)) / float(np.prod(sub))
                self._lscale = (skey, self._arr((vsub / geometry.pixel_factor()).astype(np.float32).reshape(-1)))
            self._k.finish_attenuation(acc, self._lscale[1], det, extra, image, integral)

    # -- public ------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget the cached lut counts (the next view of each geometry computes them: 'cold')."""
        self._counts.clear()

    def render(self, geometry: Geometry, needle: Needle | None = None, seed=None, lod=None) -> CarmImage:
        """One view through ``geometry``, with ``needle`` composited into it.

        ``seed`` (``physics`` with noise) overrides the projector's seed for
        this view.  ``lod`` (default the projector's, 0 = the native volume
        unless the projector was made with another): an int level or
        ``"auto"`` (:mod:`synxray.carm.levels`; :meth:`level_for` says which
        level a view uses).

        Returns
        -------
        CarmImage
            ``image`` (H, W) float32 on the projector's device; ``integral``
            (H, W) for ``attenuation``.  ``lut`` with a needle: the needle's
            transmission ``T = exp(-mu * chord)`` blends the pixel toward 255
            (bone-bright), ``I' = T * I + (1 - T) * 255``; ``attenuation``
            adds ``mu * chord`` to the line integral; ``physics`` adds the
            needle's metal as a path-length channel (:mod:`synxray.carm.physics`).
        """
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        return self.sweep([geometry], needle=needle, seed=seed, lod=lod)._replace_first()

    def sweep(self, geometries, needle: Needle | None = None, seed=None, lod=None) -> _Stack:
        """Many views: ``image`` (and ``integral``) stacked (V, H, W) for a sequence of geometries.

        All geometries must share the detector shape.  ``seed``: ``physics``
        only (view ``v`` draws its noise from ``SeedSequence([seed, v])``).
        ``lod``: as :meth:`render`, resolved per view.
        """
        if seed is not None and self._physics is None:
            raise ValueError("seed applies to model='physics' (the noise); the other models are deterministic")
        geoms = sweep_geometries(geometries)
        lod = self.lod if lod is None else _lv.check_lod(lod, self.shape)
        levels = [self.level_for(g, lod) for g in geoms]
        if len(set(levels)) > 1:  # views at different levels: one batch per view, stacked
            parts = [
                self.sweep([g], needle=needle, seed=None if seed is None else seed, lod=L)
                for g, L in zip(geoms, levels)
            ]
            return _Stack(
                *(None if parts[0][i] is None else torch.cat([q[i] for q in parts]) for i in range(3)),
                parts[0].materials,
            )
        L = levels[0]
        det = geoms[0].detector_shape
        V, HW = len(geoms), det[0] * det[1]
        # before any allocation: outputs (image, integral), accumulators (S/A, D, one private part per
        # thread) and the ray path's per-view buffers, 4 to 8 bytes a pixel each
        from synxray._shared.memory import _check_memory

        if self._physics is not None:
            # rays (three float64 copies, 144 B), path lengths (three float32 copies per channel), signal and
            # outputs per pixel; one view's detector temporaries
            m = len(self._physics.names) + 1
            _check_memory(
                V * HW * (144 + 12 * m + 24) + 16 * HW * (m + 8),
                f"a C-arm physics sweep of {V} view(s) at {det[0]} rows x {det[1]} columns",
            )
            return self._sweep_physics(geoms, needle, seed, L)
        _check_memory(
            8 * (3 * V * HW + (self.threads + 4) * (det[0] + 8) * (det[1] + 8)),
            f"a C-arm sweep of {V} view(s) at {det[0]} rows x {det[1]} columns",
        )
        if self._ray is not None:
            return self._sweep_ray(geoms, needle, L)
        img = self._zeros(V * HW)
        integ = self._zeros(V * HW) if self.model == "attenuation" else None
        for v, g in enumerate(geoms):
            sl = slice(v * HW, (v + 1) * HW)
            if L:
                self._view_level(g, needle, img[sl], integ[sl] if integ is not None else None, L)
            else:
                self._view(g, needle, img[sl], integ[sl] if integ is not None else None)
        return _Stack(self._torch(img, (V,) + det), None if integ is None else self._torch(integ, (V,) + det))

    def preview(
        self, geometry: Geometry, budget_s: float = PREVIEW_BUDGET_S, needle: Needle | None = None, seed=None
    ) -> Preview:
        """A view of ``geometry`` rendered within a time budget: the level and detector size that fit it.

        For a live view (a game engine, a notebook slider, ``synxray serve``).
        Options are pairs ``(level, detector divisor f)``: levels from
        ``lod="auto"``'s level for this view (:mod:`synxray.carm.levels`) to
        the coarsest, divisors 1, 2, 4, ... while the smaller detector side
        keeps at least :data:`PREVIEW_MIN_SIZE` pixels (a 256^2 request:
        256^2 or 128^2; a request under 256 keeps its size), the pitch
        scaled by ``f`` (the same field of view).  Rule: the finest level
        whose time fits ``budget_s``, at the largest size that fits at that
        level; so a finer level at 128^2 is preferred to a coarser one at
        256^2 when both fit (the level's error, a few % per level on the chest
        CT, outweighs the halved pixel count, bench/RESULTS.md).

        Times are measured online: each call times its own render (a running
        mean per option and detector shape).  An option not yet timed is tried
        when the best option that fits predicts it fits too (its time scaled
        by pixels and by 2 per level: the ray samples); with nothing known to
        fit, the fastest option timed, or the coarsest untried option after it
        (at first: the coarsest level at the smallest size).  Options over budget
        are tried again as their estimates decay (3 % a call).  Building a
        level the first time is not counted (it runs once).

        Parameters
        ----------
        geometry : synxray.carm.Geometry
            The view (the final one: :meth:`render` of it is the full-quality frame).
        budget_s : float
            Seconds per frame (default :data:`PREVIEW_BUDGET_S`, 35 ms).
        needle, seed
            As :meth:`render`.

        Returns
        -------
        Preview
            ``image`` (a :class:`CarmImage` at the preview's detector size),
            ``level``, ``geometry`` (the one rendered), ``seconds`` (render
            time) and ``final`` (True when it is exactly ``render(geometry)``:
            the same level and detector).
        """
        import time

        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        if (
            isinstance(budget_s, bool)
            or not isinstance(budget_s, (Real, np.floating, np.integer))
            or not math.isfinite(float(budget_s))
            or budget_s <= 0
        ):
            raise ValueError(f"budget_s must be a positive number of seconds, got {budget_s!r}")
        ladder = self._ladder(geometry)  # best first: (level, divisor) by level, then by divisor
        det = geometry.detector_shape
        est = lambda o: self._timing.get((det, o))  # noqa: E731
        ok = [i for i, o in enumerate(ladder) if est(o) is not None and est(o) <= budget_s]
        if ok:
            i = ok[0]
            for j in range(i):  # better options once over budget: retried as their estimates decay
                if est(ladder[j]) is not None:
                    self._timing[(det, ladder[j])] = 0.97 * est(ladder[j])
            (Li, fi), ti = ladder[i], est(ladder[i])
            for j in range(i):  # the best untried option that the fitting one predicts to fit
                (Lj, fj) = ladder[j]
                if est(ladder[j]) is None and ti * (fi / fj) ** 2 * 2.0 ** (Li - Lj) <= budget_s:
                    i = j
                    break
        else:
            # nothing known to fit: the fastest option timed, or an untried one after it (coarser or smaller)
            known = [j for j, o in enumerate(ladder) if est(o) is not None]
            b = min(known, key=lambda j: est(ladder[j])) if known else -1
            later = [j for j in range(b + 1, len(ladder)) if est(ladder[j]) is None]
            i = later[-1] if later else b
        L, f = ladder[i]
        g = _scaled_detector(geometry, f)
        if L:
            self._level(L)  # built once, outside the timing
        t0 = time.perf_counter()
        res = self.render(g, needle=needle, seed=seed, lod=L)
        if not self._cpu:
            devices._wp().synchronize_device(self.device)
        dt = time.perf_counter() - t0
        old = est((L, f))
        self._timing[(det, (L, f))] = dt if old is None else 0.5 * (old + dt)
        return Preview(res, L, g, dt, L == self.level_for(geometry) and f == 1)

    def _ladder(self, geometry):
        """Preview options ``(level, detector divisor)``, best first (:meth:`preview`)."""
        base = self.level_for(geometry, "auto")
        top = max(base, self.max_level)
        H, W = geometry.detector_shape
        fs = [1] + [f for f in (2, 4, 8) if min(H, W) // f >= PREVIEW_MIN_SIZE]
        return [(L, f) for L in range(base, top + 1) for f in fs]

    def _sweep_ray(self, geoms, needle, L=0):
        """Attenuation by the ray-driven kernel (:mod:`synxray.carm.rays`), the needle's ``mu * chord`` added."""
        # on_device: the integrals stay where the kernel wrote them (zero copy; the default copies a CUDA result
        # to the host, which the image would then bring back)
        if L:
            integ = self._level(L)["proj"].sweep(
                [_lv.level_geometry(g, self.shape, self.spacing, L) for g in geoms], on_device=True
            )
        else:
            integ = self._ray.sweep(geoms, on_device=True)
        if needle is not None:
            if not isinstance(needle, Needle):
                raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
            for v, g in enumerate(geoms):
                o, d = pixel_rays(g, self.shape, self.spacing)
                # the chord is computed on the host: one upload of H * W float32 per view with a needle
                chord = torch.from_numpy((needle.mu * needle_chord(needle, o, d)).astype(np.float32))
                integ[v] += chord.to(integ.device)
        return _Stack(torch.exp(-integ), integ)

    def _sweep_physics(self, geoms, needle, seed, level=0):
        if level:
            proj = self._level(level)["proj"]
            geoms = [_lv.level_geometry(g, self.shape, self.spacing, level) for g in geoms]
            needle = _lv.level_needle(needle, self.spacing, level)
        else:
            proj = self._physics
        img, integ, L, names = proj.sweep(geoms, needle=needle, seed=seed)  # on the projector's device
        return _Stack(img, integ, L, names)


class Preview(NamedTuple):
    """A frame of :meth:`CarmProjector.preview`.

    Attributes
    ----------
    image : CarmImage
        The view, (H', W') at the preview's detector size.
    level : int
        The volume level it was rendered at (0 = native).
    geometry : synxray.carm.Geometry
        The geometry rendered: the request's, with its detector divided by an
        integer (pitch scaled to keep the field of view) where the budget asked.
    seconds : float
        Render time of this frame.
    final : bool
        True when the frame is the full-quality one (``render(geometry)``).
    """

    image: CarmImage
    level: int
    geometry: Geometry
    seconds: float
    final: bool


def _scaled_detector(g: Geometry, f: int) -> Geometry:
    """``g`` with ``detector_shape // f`` pixels whose pitch covers the same field (f = 1: ``g`` itself)."""
    if f == 1:
        return g
    import dataclasses

    H, W = g.detector_shape
    h, w = max(1, H // f), max(1, W // f)
    return dataclasses.replace(
        g, detector_shape=(h, w), pixel_pitch=(g.pixel_pitch[0] * H / h, g.pixel_pitch[1] * W / w)
    )


class _Stack(CarmImage):
    def _replace_first(self) -> CarmImage:
        return CarmImage(
            self.image[0],
            None if self.integral is None else self.integral[0],
            None if self.path_lengths is None else self.path_lengths[0],
            self.materials,
        )


def render_carm(
    volume,
    geometry: Geometry,
    *,
    model="lut",
    needle: Needle | None = None,
    spacing=None,
    lam=DEFAULT_LAM,
    lut=None,
    mu_water=MU_WATER,
    splat=None,
    supersample=None,
    device=None,
    backend="warp",
    air_hu="auto",
    body=False,
    threads=None,
    method=None,
    lod=0,
    **physics,
) -> CarmImage:
    """Render one C-arm view of a CT volume, with an optional needle, in one call.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        See :class:`CarmProjector`.
    geometry : synxray.carm.Geometry
        Cone-beam or parallel geometry (mm, degrees).
    model : {"lut", "attenuation", "physics"}
        Thesis LUT model, physical line integral, or materials through a tube
        spectrum and a detector (:mod:`synxray.carm.physics`).
    needle : synxray.carm.Needle, optional
        Composited into the same image.
    spacing, lam, lut, mu_water, splat, supersample, device, backend, air_hu, body, threads, method, lod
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
    proj = CarmProjector(
        volume,
        model=model,
        spacing=spacing,
        lam=lam,
        lut=lut,
        mu_water=mu_water,
        splat=splat,
        supersample=supersample,
        device=device,
        backend=backend,
        air_hu=air_hu,
        body=body,
        threads=threads,
        method=method,
        lod=lod,
        **physics,
    )
    return proj.render(geometry, needle=needle)

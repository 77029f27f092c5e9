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
import time
from numbers import Real

import numpy as np

from synxray._shared import cache as _cache
from synxray._shared import devices
from synxray._shared.memory import check_memory
from synxray.carm import levels as _lv
from synxray.carm.geometry import Geometry, sweep_geometries
from synxray.carm.image import CarmImage, Stack
from synxray.carm.needle import Needle
from synxray.carm.preview import (
    PREVIEW_BUDGET_S,
    PREVIEW_MIN_SIZE,
    Preview,
    PreviewPolicy,
    check_budget,
    preview_options,
    scaled_detector,
)
from synxray.carm.render_rays import LutRayRenderer, PhysicsRenderer, RayRenderer
from synxray.carm.render_splat import BOX_MAX_FOOTPRINT, SplatRenderer
from synxray.carm.splat import SPLATS, _check_supersample
from synxray.carm.volume import MU_WATER, PreparedVolume, check_mu_water
from synxray.parallel.lut import DEFAULT_LAM, as_lut

__all__ = ["CarmProjector", "CarmImage", "Preview", "PreparedVolume", "render_carm", "MODELS", "AUTO_AIR_HU"]
__all__ += ["PREVIEW_BUDGET_S", "PREVIEW_MIN_SIZE", "BOX_MAX_FOOTPRINT", "COUNTS", "METHODS"]

#: Accepted values of ``model``.
MODELS = ("lut", "attenuation", "physics")
#: Accepted values of ``counts`` (the ``lut`` model's ``D``).
COUNTS = ("auto", "exact", "box")
#: Accepted values of ``method``: trilinear rays, Joseph rays (one bilinear sample per slice), the voxel splat.
METHODS = ("ray", "joseph", "splat")
#: ``air_hu="auto"``: the lut model's threshold from the error table in bench/RESULTS.md (<= 0.06 % relative L2
#: on the chest CT, a quarter less work); the attenuation model keeps every voxel (-950 HU already costs 0.75 %).
AUTO_AIR_HU = {"lut": -900.0, "attenuation": None, "physics": None}


def _check_choice(name, v, options):
    if not isinstance(v, str) or v not in options:
        raise ValueError(f"unknown {name} {v!r}; choose one of {', '.join(options)}")
    return v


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


def _check_counts(counts, splat):
    _check_choice("counts", counts, COUNTS)
    if counts == "auto":
        # the closed form is the area splat's continuum value; nearest and bilinear keep the thesis's exact sums
        return "box" if splat == "area" else "exact"
    if counts == "box" and splat != "area":
        raise ValueError(f"counts='box' is the area splat's closed form; use counts='exact' with splat={splat!r}")
    return counts


def _check_method(method, model, backend, splat, supersample):
    if model == "physics":
        if splat is not None or supersample is not None or method not in (None, "ray"):  # physics: trilinear
            raise ValueError("model='physics' casts rays (method='ray'); splat and supersample do not apply")
        if backend == "numba":
            raise ValueError("model='physics' runs on Warp; pass backend='warp' or 'auto'")
        return "ray"
    if method is None:
        # attenuation: Joseph rays, the documented pixel within 0.04 % of the float64 integrator on the chest CT
        # and 1.7-2.8x faster than trilinear rays (bench/RESULTS.md); asking for a splat mode selects the splat
        return "joseph" if model == "attenuation" and splat is None and supersample is None else "splat"
    return _check_choice("method", method, METHODS)


def _check_geometry(geometry):
    if not isinstance(geometry, Geometry):
        raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")


class CarmProjector:
    """A CT volume resident on one device, rendered through any number of C-arm geometries.

    Parameters
    ----------
    volume : synxray.carm.PreparedVolume, synxray.Volume or array_like (n, h, w)
        Axes (slice, row, column).  A :class:`~synxray.carm.volume.PreparedVolume` is read as it is (its
        fields, levels and device copies shared: no build); anything else is prepared first (a Volume's
        ``gray`` feeds ``lut``, its ``hu`` the others; a ``uint8`` array is gray, any other numeric one HU).
    model : {"lut", "attenuation", "physics"}
    spacing : (float, float, float), optional
        mm per voxel along axes 0, 1, 2; default the volume's, else 1 mm.
    lam, lut, mu_water
        Brightness and lookup table of ``lut``; 1/mm, ``mu = mu_water * (1 + HU / 1000)`` clipped at 0.
    splat : {"area", "nearest", "bilinear"}, optional
        Default ``area`` (no grid artefacts, module docstring); ``nearest`` with ``supersample=1``: the thesis.
    supersample : int, (int, int, int), "auto" or None
        Sub-voxels per voxel along axes 0, 1, 2 (``"auto"``: :func:`synxray.carm.splat.auto_supersample`, per
        geometry).  None (default): 1 for ``nearest`` (thesis-exact counts), ``"auto"`` otherwise and at every
        coarser level.
    air_hu : float, "auto" or None
        Voxels below this HU are air: no weight (``lut``, the threshold taken in gray through the volume's own
        window) or ``mu = 0`` (``attenuation``), so the kernels skip them.  An approximation (its effect is
        tabulated in ``bench/RESULTS.md``); None keeps every voxel.  ``"auto"`` (default):
        :data:`AUTO_AIR_HU` of the model, None for ``splat="nearest"``.  ``lut`` counts ``D`` over the whole box.
    body : bool
        Keep only the largest connected component above ``air_hu`` (:func:`synxray.carm.volume.body_mask`).
    device, backend
        As :class:`synxray.Projector`.
    method : {"joseph", "ray", "splat"}, optional
        Default ``"joseph"`` for ``attenuation`` unless ``splat`` or ``supersample`` is given, else ``"splat"``.
        Rays, one per pixel (:mod:`synxray.carm.render_rays`): ``"joseph"`` one bilinear sample per slice of
        the dominant axis, ``"ray"`` trilinear ``mu`` every half voxel; ``lut`` by rays divides the integral of
        ``w(g)`` by the chord through the box.  Warp, or with ``backend="numba"`` the Numba kernels.
    lod : int or "auto"
        Level of detail (:mod:`synxray.carm.levels`): 0 (default) the native volume, an int ``L`` level ``L`` of
        the 2 x 2 x 2 pyramid, ``"auto"`` the coarsest level whose voxel is at most
        :data:`synxray.carm.levels.LOD_FRACTION` of the pixel footprint at the isocentre (faster at large
        pixels, less accurate).  Per call: ``render(..., lod=)``; :meth:`preview` fits a time budget.
    counts : {"auto", "exact", "box"}
        How the ``lut`` model gets ``D`` (geometry only; kept in :data:`synxray._shared.cache.COUNT_CACHE`).
        ``"exact"``: the splat of every (sub-)voxel of the box.  ``"box"``: the area splat's closed form from
        each pixel's chord through the box (:func:`synxray.carm.counts.box_counts`), exact on the silhouette
        band.  ``"auto"`` (default): ``"box"`` for ``splat="area"``, else ``"exact"``.
    threads : int, optional
        CPU threads per view (default ``$SYNXRAY_THREADS`` or every CPU; :mod:`synxray.kernels.threads`).
    **physics
        ``model="physics"`` only, as :class:`synxray.carm.physics.PhysicsProjector` (``materials``, ``spectrum``,
        ``kvp``, ``mas``, ``noise``, ``look``, ...); ``lam``, ``lut``, ``mu_water``, ``air_hu``, ``body`` do not apply.

    Attributes
    ----------
    prepared, renderer, preview_policy
        The :class:`PreparedVolume`; the method's renderer (:mod:`synxray.carm.render_splat`,
        :mod:`synxray.carm.render_rays`); :meth:`preview`'s chooser and the times it learned.
    """

    def __init__(
        self, volume, *, model="lut", spacing=None, lam=DEFAULT_LAM, lut=None, mu_water=MU_WATER, splat=None,
        supersample=None, device=None, backend="warp", air_hu="auto", body=False, threads=None, method=None,
        lod=0, counts="auto", **physics,
    ):  # fmt: skip
        from synxray.kernels.threads import resolve_threads

        self.model = _check_choice("model", model, MODELS)
        self.lod = _lv.check_lod(lod)
        self.method = _check_method(method, self.model, backend, splat, supersample)
        # a finer level costs 2x the ray samples, 8x the splat's voxels
        self.preview_policy = PreviewPolicy(8.0 if self.method == "splat" else 2.0)
        if self.model == "physics":
            if (air_hu not in ("auto", None)) or body:
                raise ValueError("air_hu and body do not apply to model='physics' (air is a material there)")
            self.backend, self.device = devices.resolve("warp" if backend == "auto" else backend, device)
            self.splat = self.counts = None
        else:
            if physics:
                raise TypeError(f"{', '.join(sorted(physics))}: only model='physics' takes these arguments")
            self.splat = _check_choice("splat", "area" if splat is None else splat, SPLATS)
            self.counts = _check_counts(counts, self.splat)
            self.backend, self.device = devices.resolve(backend, device)
        self.prepared = self._prepare(volume, spacing)
        self.spacing, self.shape = self.prepared.spacing, self.prepared.shape
        self.threads = resolve_threads(threads)
        if self.model == "physics":
            self.renderer = PhysicsRenderer(self.prepared.field("physics"), self.device, threads, physics)
        else:
            self._init_voxel_model(lam, lut, mu_water, air_hu, body, supersample, threads)
        self.lod = _lv.check_lod(lod, self.shape)

    def _prepare(self, volume, spacing) -> PreparedVolume:
        if not isinstance(volume, PreparedVolume):
            return PreparedVolume(volume, spacing=spacing)
        if spacing is not None and tuple(float(s) for s in spacing) != volume.spacing:
            raise ValueError(f"spacing is fixed when the volume is prepared ({volume.spacing}); pass it there")
        return volume

    def _init_voxel_model(self, lam, lut, mu_water, air_hu, body, supersample, threads):
        from synxray.parallel.projector import _check_lam

        self.lam = _check_lam(lam)  # one rule for lam, shared with the parallel projector
        self.mu_water = check_mu_water(mu_water)
        self.air_hu = _check_air(air_hu, body, self.model, self.splat)
        self.body = body
        # a coarse voxel projects larger than a pixel: the levels split automatically whatever the default
        level_sub = "auto" if supersample is None else supersample
        if supersample is None:
            supersample = 1 if self.splat == "nearest" else "auto"
        _check_supersample(supersample, Geometry(), self.spacing)  # validate early
        self.lut = as_lut(lut)
        field = self.prepared.field(
            self.model,
            air_hu=self.air_hu,
            body=body,
            mu_water=self.mu_water,
            lut=self.lut if self.model == "lut" else None,
        )
        if self.method in ("ray", "joseph"):
            kind = "numba" if self.backend == "numba" else "warp"
            how = "joseph" if self.method == "joseph" else "trilinear"
            self.renderer = (
                LutRayRenderer(field, kind, self.device, threads, self.lam, how)
                if self.model == "lut"
                else RayRenderer(field, kind, self.device, threads, how)
            )
        else:
            args = (self.splat, supersample, level_sub, self.counts, self.lam)
            self.renderer = SplatRenderer(field, self.backend, self.device, self.threads, *args)

    # -- what the volume is ------------------------------------------------------
    @property
    def field(self):
        """The :class:`synxray.carm.volume.Field` the renderer reads (its data, crop and levels)."""
        return self.renderer.field

    @property
    def voxels_kept(self) -> int:
        """Voxels that add to the image (after ``air_hu`` and ``body``)."""
        return self.field.kept()

    @property
    def crop_shape(self) -> tuple:
        """The box of those voxels at level 0 (the splat's crop)."""
        return self.field.level0().crop_shape

    @property
    def max_level(self) -> int:
        """The coarsest level this volume offers (:func:`synxray.carm.levels.max_level`)."""
        return _lv.max_level(self.shape)

    @property
    def last_count_tiles(self):
        """``(tiles, voxels)`` the last new ``lut`` count splatted exactly (``counts="box"``: its band), or None."""
        return getattr(self.renderer, "last_count_tiles", None)

    def level_for(self, geometry: Geometry, lod=None) -> int:
        """The level a view through ``geometry`` renders at: ``lod`` (default the projector's), ``"auto"`` resolved
        by :func:`synxray.carm.levels.auto_level`."""
        lod = self.lod if lod is None else _lv.check_lod(lod, self.shape)
        return _lv.auto_level(geometry, self.shape, self.spacing) if lod == "auto" else lod

    def supersample_for(self, geometry: Geometry, lod=0) -> tuple[int, int, int]:
        """The split ``(s0, s1, s2)`` a splat view through ``geometry`` uses at level ``lod``."""
        if self.method != "splat":
            raise ValueError(f"model={self.model!r} with method={self.method!r} casts rays; it has no supersample")
        return self.renderer.supersample_for(geometry, self.level_for(geometry, lod))

    # -- views ---------------------------------------------------------------
    def clear_cache(self) -> None:
        """Forget every cached C-arm lut count (the cache is the process's: the next view of each geometry
        computes them, 'cold')."""
        _cache.COUNT_CACHE.clear(lambda k: k[0] == "carm")

    def render(self, geometry: Geometry, needle: Needle | None = None, seed=None, lod=None) -> CarmImage:
        """One view through ``geometry``, with ``needle`` composited into it.

        ``seed`` (``physics`` with noise) overrides the projector's seed for this view.  ``lod``: an int level
        or ``"auto"`` (default the projector's; :meth:`level_for` says which level a view uses).

        Returns a :class:`CarmImage`: ``image`` (H, W) float32 on the projector's device, ``integral`` (H, W)
        for ``attenuation``.  A needle: ``lut`` blends the pixel toward 255 by its transmission ``T = exp(-mu *
        chord)``, ``I' = T * I + (1 - T) * 255``; ``attenuation`` adds ``mu * chord`` to the line integral;
        ``physics`` adds the needle's metal as a path-length channel.
        """
        _check_geometry(geometry)
        return self.sweep([geometry], needle=needle, seed=seed, lod=lod).first()

    def sweep(self, geometries, needle: Needle | None = None, seed=None, lod=None) -> Stack:
        """Many views: ``image`` (and ``integral``) stacked (V, H, W) for a sequence of geometries.

        All geometries share the detector shape.  ``seed``: ``physics`` only (view ``v`` draws its noise from
        ``SeedSequence([seed, v])``).  ``lod``: as :meth:`render`, resolved per view.
        """
        if seed is not None and self.model != "physics":
            raise ValueError("seed applies to model='physics' (the noise); the other models are deterministic")
        geoms = sweep_geometries(geometries)
        lod = self.lod if lod is None else _lv.check_lod(lod, self.shape)
        levels = [self.level_for(g, lod) for g in geoms]
        if len(set(levels)) > 1:  # views at different levels: one batch per view, stacked
            return Stack.concat([self.sweep([g], needle=needle, seed=seed, lod=L) for g, L in zip(geoms, levels)])
        L, det = levels[0], geoms[0].detector_shape
        V, HW = len(geoms), det[0] * det[1]
        what = f"{V} view(s) at {det[0]} rows x {det[1]} columns"
        if self.model == "physics":
            # rays (three float64 copies), path lengths (three float32 copies per channel), signal and outputs
            m = len(self.renderer.projector(0).names) + 1
            check_memory(V * HW * (144 + 12 * m + 24) + 16 * HW * (m + 8), f"a C-arm physics sweep of {what}")
        else:  # outputs, accumulators (one private part per thread) and the ray path's buffers
            check_memory(
                8 * (3 * V * HW + (self.threads + 4) * (det[0] + 8) * (det[1] + 8)), f"a C-arm sweep of {what}"
            )
        if self.method != "splat":
            return self.renderer.sweep(geoms, L, needle=needle, seed=seed)
        b = self.renderer.backend
        img = b.zeros(V * HW)
        integ = b.zeros(V * HW) if self.model == "attenuation" else None
        for v, g in enumerate(geoms):
            sl = slice(v * HW, (v + 1) * HW)
            self.renderer.render(g, L, needle, img[sl], None if integ is None else integ[sl])
        shape = (V,) + tuple(det)
        return Stack(b.torch(img).view(*shape), None if integ is None else b.torch(integ).view(*shape))

    def lut_counts(self, geometry: Geometry, lod=None) -> np.ndarray:
        """The ``lut`` counts ``D`` of a view, float32 (H, W) on the host (rendered first if not cached)."""
        if self.model != "lut" or self.method != "splat":
            raise ValueError("lut_counts applies to model='lut' with method='splat' (rays divide by the chord)")
        _check_geometry(geometry)
        r, L = self.renderer, self.level_for(geometry, lod)
        key = r.count_key(r.view(geometry, L))
        if _cache.COUNT_CACHE.get(key) is None:
            self.render(geometry, lod=L)
        D = _cache.COUNT_CACHE.get(key)
        if D is None:  # larger than the whole cache: made for this call only
            v = r.view(geometry, L)
            scratch = r.scratch(v.det)[0]
            D = r.lut_counts(v, scratch[0], scratch, cache=False)
        return np.array(r.backend.host_image(D, geometry.detector_shape), dtype=np.float32)

    # -- live views --------------------------------------------------------------
    def preview_options(self, geometry: Geometry) -> list:
        """:meth:`preview`'s options ``(level, detector divisor)`` for ``geometry``, best first.

        From ``lod="auto"``'s level, but never level 0 where the volume has a coarser one: the native volume is
        the final frame's, and a time learned at a coarse level does not predict it (the lut splat's new-pose
        counts and the native weights pass cost more than the level factor says)."""
        base = max(self.level_for(geometry, "auto"), min(1, self.max_level))
        return preview_options(base, self.max_level, geometry.detector_shape)

    def preview(self, geometry: Geometry, budget_s: float = PREVIEW_BUDGET_S, needle=None, seed=None) -> Preview:
        """A view of ``geometry`` within a time budget: the level and detector size that fit it
        (:mod:`synxray.carm.preview`; building a level the first time is not counted).

        Returns a :class:`synxray.carm.preview.Preview`: the image at the preview's detector size, its
        level, the geometry rendered, the render time and whether it is exactly ``render(geometry)``.
        """
        _check_geometry(geometry)
        budget_s = check_budget(budget_s)
        det = geometry.detector_shape
        L, f = self.preview_policy.choose(self.preview_options(geometry), det, budget_s)
        g = scaled_detector(geometry, f)
        self.renderer.prepare(L)  # built once, outside the timing
        t0 = time.perf_counter()
        res = self.render(g, needle=needle, seed=seed, lod=L)
        if not devices.is_cpu(self.device):
            devices._wp().synchronize_device(self.device)
        dt = time.perf_counter() - t0
        self.preview_policy.record(det, (L, f), dt)
        return Preview(res, L, g, dt, L == self.level_for(geometry) and f == 1)


def render_carm(volume, geometry: Geometry, *, model="lut", needle: Needle | None = None, **options) -> CarmImage:
    """Render one C-arm view of a CT volume, with an optional needle, in one call.

    Parameters
    ----------
    volume : synxray.carm.PreparedVolume, synxray.Volume or array_like (n, h, w)
        See :class:`CarmProjector`.  Prepare a volume once (``PreparedVolume(vol)``) to render it many times
        without building anything again.
    geometry : synxray.carm.Geometry
        Cone-beam or parallel geometry (mm, degrees).
    model : {"lut", "attenuation", "physics"}
        Thesis LUT model, physical line integral, or materials through a tube spectrum and a detector
        (:mod:`synxray.carm.physics`).
    needle : synxray.carm.Needle, optional
        Composited into the same image.
    **options
        ``spacing``, ``lam``, ``lut``, ``mu_water``, ``splat``, ``supersample``, ``device``, ``backend``,
        ``air_hu``, ``body``, ``threads``, ``method``, ``lod``, ``counts`` and the ``physics`` options, as
        :class:`CarmProjector`.

    Returns
    -------
    CarmImage
        ``(image, integral, path_lengths, materials)``; ``integral`` is None for ``lut``, the last two are
        None except for ``physics``.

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
    return CarmProjector(volume, model=model, **options).render(geometry, needle=needle)

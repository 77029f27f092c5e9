"""``model="physics"`` of :func:`synxray.render_carm`: materials, a tube spectrum, the detector, noise.

Pipeline of one view (each step optional where marked, every random step seeded):

1. **Path lengths** (:mod:`synxray.kernels.material_warp`): the rays of the
   attenuation ray kernel (:func:`synxray.carm.rays.geometry_rays`, one per pixel
   centre), sampled at ``step`` mm; at each sample the trilinear HU, the
   partial densities of the :class:`~synxray.physics.MaterialModel`'s
   materials from its density table, and ``L_m = sum rho_m * dt`` in g/cm^2,
   all materials in one pass.  A label model takes the nearest voxel's label
   and its density from the HU.
2. **Needle** (optional): a metal channel, ``L = chord * density`` with the
   exact chord of :func:`synxray.carm.needle.needle_chord` (mm) and the registry
   density of ``needle_material`` (g/cm^3; default stainless steel, AISI 304,
   8.00 g/cm^3).  ``Needle.mu`` is not used by this model.
3. **Detector signal** (:func:`synxray.physics.detect`):
   ``I = sum_E N(E) E^k exp(-sum_m mu_m(E) L_m)`` with ``k = 1``
   (energy-integrating, default) or ``0`` (photon-counting), ``N(E)`` the
   spectrum's photons per mm^2 per mAs at 1 m times ``mas``, ``(1000 /
   sdd)**2`` and the pixel area (the geometry's ``sdd`` is used for parallel
   projections too), and ``I0`` the same detector with no object.
4. **Scatter** (optional, an approximation): ``I += spr * (G * I)`` with a
   normalised Gaussian ``G`` of ``kernel_sigma_mm`` on the detector
   (:func:`synxray.physics.scatter`).
5. **Quantum noise** (``noise``): Poisson on the expected photons,
   ``I * n0 / I0`` with ``n0`` the flat field's expected photons per pixel.
6. **Detector blur** (optional): Gaussian PSF or sampled MTF
   (:func:`synxray.physics.detector_blur`); after the Poisson draw, so the
   noise is blurred as a scintillator blurs it.
7. **Electronic noise** (``noise={"electronic": s}``): Gaussian, ``s`` in
   flat-field photon equivalents (signal units ``s * I0 / n0``), not blurred.
8. ``integral = -log(I / I0)`` (:func:`synxray.physics.log_image`) and the
   ``image`` in the chosen ``look``: ``"transmission"`` ``I / I0`` (default;
   ``exp(-integral)`` as the attenuation model's image), ``"log"`` the
   integral, ``"radiograph"`` the integral windowed to [0, 1] (bone bright),
   ``"fluoroscopy"`` one minus that (bone dark).  The window is ``window=(lo,
   hi)`` in line-integral units, else the 0.5 and 99.5 percentiles of each
   view.

Seeds: view ``v`` of a sweep draws its noise from
``numpy.random.SeedSequence([seed, v])``, so ``render`` equals the first view
of a sweep with the same seed, and views differ from one another.

Monochromatic limit: with ``Spectrum.monochromatic(E)``, a one-material model
``rho = 1 + HU / 1000`` and no noise or scatter, ``integral`` is
``mu/rho(E) * L``, the attenuation model's line integral with ``mu_water =
mu/rho(water, E) * 1 g/cm^3`` (1/mm after dividing by 10): checked in
``tests/carm/test_physics_carm.py``.
"""

from __future__ import annotations

import functools
import math
from numbers import Integral

import numpy as np
import torch

from synxray._shared.checks import check_number, check_window
from synxray.carm.geometry import pixel_rays, sweep_geometries
from synxray.carm.needle import Needle, needle_chord

__all__ = [
    "PhysicsProjector",
    "default_spectrum",
    "LOOKS",
    "DETECTORS",
    "DEFAULT_KVP",
    "DEFAULT_FILTRATION",
    "DEFAULT_SCATTER_SIGMA_MM",
    "MONO_FLUENCE",
]

#: Accepted values of ``look``.
LOOKS = ("transmission", "log", "radiograph", "fluoroscopy")
#: Accepted values of ``detector``.
DETECTORS = ("energy_integrating", "photon_counting")
#: Default tube voltage (kV) and filtration (mm) of the default spectrum: 2.5 mm Al is the minimum total
#: filtration IEC 60601-1-3 asks of a diagnostic tube above 70 kV.
DEFAULT_KVP = 120.0
DEFAULT_FILTRATION = {"Al": 2.5}
#: Scatter kernel width on the detector when only a ratio is given (mm): a chosen default, broad as
#: patient scatter kernels are (tens of mm), not a fit to measurements.
DEFAULT_SCATTER_SIGMA_MM = 40.0
#: Fluence given to a monochromatic beam by the command line (``--energy``): photons per mm^2 per mAs at
#: 1 m, the total of the default spectrum (SpekPy 2.5.x, 120 kV, 12 degree W anode, 2.5 mm Al: 3.6157e6).
MONO_FLUENCE = 3.6157e6


@functools.lru_cache(maxsize=16)
def _spekpy_spectrum(kvp: float, filtration: tuple):
    from synxray.physics import Spectrum

    return Spectrum.from_spekpy(kvp, filtration=dict(filtration))


def default_spectrum(kvp=DEFAULT_KVP, filtration=None):
    """SpekPy tungsten spectrum at ``kvp`` (default 120 kV), 12 degree anode, ``filtration`` (default 2.5 mm Al).

    Cached per (kvp, filtration).  Raises ImportError naming the fixes when SpekPy is absent.
    """
    filt = DEFAULT_FILTRATION if filtration is None else filtration
    try:
        return _spekpy_spectrum(float(kvp), tuple(sorted(dict(filt).items())))
    except ImportError:
        from synxray.physics.spectrum import SPEKPY_INSTALL

        raise ImportError(
            f"model='physics' needs a spectrum: the default {float(kvp):g} kVp tube spectrum comes "
            f"from SpekPy, which is not installed ({SPEKPY_INSTALL}); or pass "
            f"spectrum=synxray.physics.Spectrum.monochromatic(energy_kev)"
        ) from None


def _number(name, v, *, lo=None, positive=False):
    v = check_number(v, f"{name} must be a finite number")
    if positive and v <= 0:
        raise ValueError(f"{name} must be > 0, got {v:g}")
    if lo is not None and v < lo:
        raise ValueError(f"{name} must be >= {lo:g}, got {v:g}")
    return v


def _seed(seed):
    if isinstance(seed, bool) or not isinstance(seed, (Integral, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def _view_seed(seed, v):
    return int(np.random.SeedSequence([seed, v]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def _check_noise(noise):
    """``(quantum, electronic_sigma)`` from ``noise``: bool, or a dict with ``quantum`` and ``electronic``."""
    if isinstance(noise, bool):
        return noise, 0.0
    if isinstance(noise, dict):
        unknown = set(noise) - {"quantum", "electronic"}
        if unknown:
            raise ValueError(f"noise dict keys are 'quantum' (bool) and 'electronic' (photons), got {sorted(unknown)}")
        q = noise.get("quantum", True)
        if not isinstance(q, bool):
            raise ValueError(f"noise['quantum'] must be True or False, got {q!r}")
        return q, _number("noise['electronic'] (flat-field photon equivalents)", noise.get("electronic", 0.0), lo=0)
    raise ValueError(f"noise must be True, False or a dict(quantum=bool, electronic=sigma), got {noise!r}")


def _check_blur(blur):
    if blur is None:
        return None
    if isinstance(blur, dict):
        unknown = set(blur) - {"sigma_px", "mtf", "pixel_pitch", "pixel_pitch_mm", "pad_px"}
        if unknown:
            raise ValueError(
                f"blur dict takes synxray.physics.detector_blur's sigma_px, mtf, pixel_pitch, "
                f"pad_px; got {sorted(unknown)}"
            )
        return dict(blur)
    sigma = _number("blur (Gaussian sigma, pixels)", blur, lo=0)
    if sigma > MAX_BLUR_PX:
        raise ValueError(
            f"blur sigma {sigma:g} pixels is out of range; at most {MAX_BLUR_PX:g} (a real detector's "
            "PSF is a pixel or two)"
        )
    return {"sigma_px": sigma}


#: Largest Gaussian blur sigma (pixels) and scatter kernel sigma (mm) accepted; the FFT memory is checked too.
MAX_BLUR_PX = 1e5
MAX_SCATTER_SIGMA_MM = 1e5


def _check_scatter(sc):
    if sc is None:
        return None
    out = _check_scatter_numbers(sc)
    if out["kernel_sigma_mm"] > MAX_SCATTER_SIGMA_MM:
        raise ValueError(
            f"scatter kernel_sigma_mm {out['kernel_sigma_mm']:g} is out of range; at most "
            f"{MAX_SCATTER_SIGMA_MM:g} mm (patient scatter is tens of mm)"
        )
    return out


def _check_scatter_numbers(sc):
    if isinstance(sc, dict):
        unknown = set(sc) - {"spr", "kernel_sigma_mm"}
        if unknown or "spr" not in sc:
            raise ValueError(f"scatter dict takes spr (required) and kernel_sigma_mm, got {sorted(sc)}")
        return {
            "spr": _number("scatter spr", sc["spr"], lo=0),
            "kernel_sigma_mm": _number(
                "scatter kernel_sigma_mm", sc.get("kernel_sigma_mm", DEFAULT_SCATTER_SIGMA_MM), positive=True
            ),
        }
    return {"spr": _number("scatter (scatter-to-primary ratio)", sc, lo=0), "kernel_sigma_mm": DEFAULT_SCATTER_SIGMA_MM}


def _to_torch(arr):
    """A Warp array as a torch tensor on its device, without a copy."""
    from synxray._shared import devices

    return devices._wp().to_torch(arr)


def _check_window(window):
    return None if window is None else check_window(window, "line-integral units")


class PhysicsProjector:
    """A CT volume resident as HU (and optional labels) with a material model; physics views of it.

    Parameters
    ----------
    hu : ndarray float32 (n, h, w)
        Hounsfield units, axes (slice, row, column).
    spacing : (float, float, float)
        mm per voxel.
    materials : synxray.physics.MaterialModel, optional
        Default :meth:`MaterialModel.default` (air, lung, soft tissue, bone).
    labels : array_like (n, h, w) of int, optional
        Label map for a label model (:meth:`MaterialModel.from_labels`).
    spectrum : synxray.physics.Spectrum, optional
        Default :func:`default_spectrum` at ``kvp`` (SpekPy).
    kvp : float, optional
        Tube voltage of the default spectrum (default 120 kV); not with ``spectrum``.
    mas : float
        Tube current-time product, mAs (> 0; default 1).
    detector : {"energy_integrating", "photon_counting"}
    noise : bool or dict
        True: Poisson quantum noise; a dict ``{"quantum": bool, "electronic": s}`` adds
        Gaussian electronic noise of ``s`` flat-field photon equivalents.
    seed : int
        Seed of the noise (>= 0).
    look : {"transmission", "log", "radiograph", "fluoroscopy"}
        What ``image`` holds (module docstring).
    window : (float, float), optional
        Display window of ``radiograph``/``fluoroscopy`` in line-integral units.
    blur : float or dict, optional
        Gaussian PSF sigma in pixels, or keyword arguments of :func:`synxray.physics.detector_blur`.
    scatter : float or dict, optional
        Scatter-to-primary ratio, or ``{"spr": r, "kernel_sigma_mm": s}`` (default s 40 mm).
    needle_material : str
        Registry material of a needle (default ``"stainless_steel"``).
    step : float, optional
        Sampling step, mm (default half the smallest spacing, as the attenuation ray kernel).
    device : str
        Warp device.
    threads : int, optional
        CPU threads.
    """

    def __init__(
        self,
        hu,
        spacing,
        *,
        materials=None,
        labels=None,
        spectrum=None,
        kvp=None,
        mas=1.0,
        detector="energy_integrating",
        noise=False,
        seed=0,
        look="transmission",
        window=None,
        blur=None,
        scatter=None,
        needle_material="stainless_steel",
        step=None,
        device="cpu",
        threads=None,
    ):
        from synxray.kernels.material_warp import MaterialVolume
        from synxray.physics import MaterialModel, Spectrum, get_material

        if materials is None:
            materials = MaterialModel.default()
        if not hasattr(materials, "density_table") or not hasattr(materials, "names"):
            raise TypeError(f"materials must be a synxray.physics.MaterialModel, got {type(materials).__name__}")
        self.materials = materials
        if spectrum is not None and kvp is not None:
            raise ValueError("give spectrum= or kvp= (the default SpekPy spectrum at that voltage), not both")
        if spectrum is None:
            spectrum = default_spectrum(DEFAULT_KVP if kvp is None else _number("kvp", kvp, positive=True))
        if not isinstance(spectrum, Spectrum):
            raise TypeError(f"spectrum must be a synxray.physics.Spectrum, got {type(spectrum).__name__}")
        self.spectrum = spectrum
        self.mas = _number("mas (tube current-time product, mAs)", mas, positive=True)
        if not isinstance(detector, str) or detector not in DETECTORS:
            raise ValueError(f"unknown detector {detector!r}; choose one of {', '.join(DETECTORS)}")
        self.detector = detector
        self.quantum, self.electronic = _check_noise(noise)
        self.seed = _seed(seed)
        if not isinstance(look, str) or look not in LOOKS:
            raise ValueError(f"unknown look {look!r}; choose one of {', '.join(LOOKS)}")
        self.look = look
        self.window = _check_window(window)
        self.blur = _check_blur(blur)
        self.scatter = _check_scatter(scatter)
        self.needle_material = get_material(needle_material).name
        self.needle_density = get_material(needle_material).density
        self.spacing = tuple(float(s) for s in spacing)
        if step is None:
            step = 0.5 * min(self.spacing)
        step = _number("step (mm)", step, positive=True)
        if not 1e-3 * min(self.spacing) <= step <= 1e3:
            raise ValueError(f"step must be a number of mm in [{1e-3 * min(self.spacing):g}, 1000], got {step:g}")
        self.step = step
        self.threads = threads
        self.device = device
        self._vol = MaterialVolume.from_model(hu, materials, labels=labels, device=device)
        self.shape = self._vol.shape
        self._mu = {}

    @property
    def names(self) -> tuple:
        """Channel names of the path lengths without a needle (the model's materials)."""
        return tuple(self.materials.names)

    def _mass_mu(self, names):
        if names not in self._mu:
            from synxray.physics import mass_attenuation

            self._mu[names] = mass_attenuation(names, self.spectrum.energies_kev)
        return self._mu[names]

    def path_lengths(self, geoms, needle=None):
        """Per-material path lengths, float32 torch (V, M, H, W) g/cm^2, and the channel names."""
        from synxray.carm.rays import geometry_rays
        from synxray.kernels.material_warp import path_lengths

        geoms = sweep_geometries(geoms, "physics sweep")  # the rays of all views are reshaped together
        H, W = geoms[0].detector_shape
        # the rays are made on the host (geometry_rays) and uploaded, 48 bytes per pixel; the path lengths stay on
        # the device (zero copy), and so does the detector pipeline of sweep()
        rays = [geometry_rays(g, self.shape, self.spacing) for g in geoms]
        o = torch.cat([r[0] for r in rays]).numpy()
        d = torch.cat([r[1] for r in rays]).numpy()
        out = path_lengths(self._vol, self.spacing, o, d, self.step, threads=self.threads, on_device=True)
        L = _to_torch(out).view(len(geoms), H, W, -1).permute(0, 3, 1, 2).contiguous()
        names = self.names
        if needle is not None:
            if not isinstance(needle, Needle):
                raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
            if self.needle_material in names:
                m = names.index(self.needle_material)
            else:
                m = len(names)
                names = names + (self.needle_material,)
                L = torch.cat([L, torch.zeros((len(geoms), 1, H, W), dtype=L.dtype, device=L.device)], dim=1)
            for v, g in enumerate(geoms):
                po, pd = pixel_rays(g, self.shape, self.spacing)
                chord_mm = needle_chord(needle, po, pd)  # on the host: one upload of H * W float32 per view
                L[v, m] += torch.from_numpy((chord_mm * (self.needle_density / 10.0)).astype(np.float32)).to(L.device)
        return L, names

    def _check_filters(self, g) -> None:
        """Refuse a blur or scatter whose padded FFT would exceed the memory limit (one line, before any work).

        :func:`synxray.physics.detector_blur` pads ``ceil(4 sigma)`` pixels on each side and
        :func:`synxray.physics.scatter` ``min(ceil(3 sigma / pitch), 4 H)``; the filter holds about
        32 bytes per padded pixel (the float32 image, its complex half spectrum, the float64 transfer).
        """
        from synxray._shared.memory import check_memory

        H, W = g.detector_shape
        if self.blur is not None:
            pad = self.blur.get("pad_px")
            if pad is None and self.blur.get("sigma_px") is not None:
                py = px = math.ceil(4.0 * float(self.blur["sigma_px"]))
            elif pad is None:
                py, px = H // 4, W // 4
            else:
                py, px = (float(v) for v in np.broadcast_to(np.asarray(pad, dtype=np.float64), (2,)))
            check_memory(
                32.0 * (H + 2.0 * py) * (W + 2.0 * px),
                f"a detector blur of {H}x{W} pixels padded by {py:g} x {px:g}",
                "use a smaller --blur sigma (in pixels: a few at most for a real detector)",
            )
        if self.scatter is not None:
            pr, pc = g.pixel_pitch
            sy, sx = self.scatter["kernel_sigma_mm"] / pr, self.scatter["kernel_sigma_mm"] / pc
            py, px = min(math.ceil(3 * sy), 4 * H), min(math.ceil(3 * sx), 4 * W)
            check_memory(
                32.0 * (H + 2.0 * py) * (W + 2.0 * px),
                f"a scatter kernel on {H}x{W} pixels",
                "use a smaller detector or --scatter-sigma",
            )

    def sweep(self, geoms, needle=None, seed=None):
        """``(image, integral, path_lengths, names)`` for a list of geometries sharing a detector shape."""
        from synxray import physics as ph

        seed = self.seed if seed is None else _seed(seed)
        geoms = sweep_geometries(geoms, "physics sweep")  # a list: an iterator would be spent by path_lengths
        self._check_filters(geoms[0])  # blur/scatter kernels from user numbers: estimate before any work
        L, names = self.path_lengths(geoms, needle)
        mu = self._mass_mu(names)
        images, integrals = [], []
        for v, g in enumerate(geoms):
            area = float(g.pixel_pitch[0] * g.pixel_pitch[1])
            sig, flat = ph.detect(
                L[v], mu, self.spectrum, mode=self.detector, mas=self.mas, sdd_mm=g.sdd, pixel_area_mm2=area
            )
            if self.scatter is not None:
                sig = ph.scatter(
                    sig,
                    spr=self.scatter["spr"],
                    kernel_sigma_mm=self.scatter["kernel_sigma_mm"],
                    pixel_pitch=g.pixel_pitch,
                )
            n0 = self.spectrum.photons_per_pixel(mas=self.mas, sdd_mm=g.sdd, pixel_area_mm2=area)
            vs = _view_seed(seed, v)
            if self.quantum:
                sig = ph.add_quantum_noise(torch.clamp(sig, min=0.0), seed=vs, photons_per_pixel=n0, flat=flat)
            if self.blur is not None:
                sig = ph.detector_blur(sig, **self.blur)
            if self.electronic > 0:
                sig = ph.add_electronic_noise(sig, self.electronic * flat / n0, seed=vs)
            p = ph.log_image(sig, flat).to(torch.float32)
            integrals.append(p)
            images.append(self._look(sig, flat, p))
        return torch.stack(images), torch.stack(integrals), L, names

    def _look(self, sig, flat, p):
        from synxray import physics as ph

        if self.look == "transmission":
            return (sig / flat).to(torch.float32)
        if self.look == "log":
            return p
        lo, hi = self.window if self.window is not None else ph.auto_window(p)
        r = ph.window(p, lo, hi).to(torch.float32)
        return r if self.look == "radiograph" else 1.0 - r

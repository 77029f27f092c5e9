"""X-ray tube spectra: SpekPy (optional extra) or a monochromatic line.

Fluence convention: ``fluence[i]`` is the number of photons in energy bin ``i`` per mm^2 per mAs
at 1 m from the focal spot, in air (SpekPy's ``get_spectrum(diff=False)`` at ``z=100`` cm and
1 mAs, divided by 100 mm^2/cm^2).  Scale by ``mas * (1000 / sdd_mm)**2 * pixel_area_mm2`` for the
photons reaching one detector pixel (:func:`synxray.physics.detect`).
"""

from __future__ import annotations

import copy
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .attenuation import _energies, mass_attenuation, muen_air
from .materials import _check_number, get_material

__all__ = ["SPEKPY_INSTALL", "SPEKPY_KVP_RANGE", "Spectrum"]

#: SpekPy's own kVp limits for its default (casim) physics: tungsten 10-500 kV, other anodes 10-50 kV.
SPEKPY_KVP_RANGE = {"W": (10.0, 500.0), "other": (10.0, 50.0)}
SPEKPY_INSTALL = "pip install 'synxray[physics]'"

# SpekPy filter names for a few common spellings
_FILTER_ALIASES = {"aluminium": "Al", "aluminum": "Al", "copper": "Cu", "beryllium": "Be", "tin": "Sn"}


def _spekpy():
    try:
        import spekpy
    except ImportError as exc:  # pragma: no cover - exercised where SpekPy is absent
        raise ImportError(
            f"tube spectra need SpekPy: {SPEKPY_INSTALL} (or use Spectrum.monochromatic(energy_kev))"
        ) from exc
    return spekpy


_SPEK_CACHE: OrderedDict[tuple, object] = OrderedDict()
_SPEK_LOCK = threading.Lock()


def _spek_base(kvp, th, dk, target):
    """An unfiltered SpekPy model, cached: building one takes seconds (its bremsstrahlung integral)."""
    spekpy = _spekpy()
    key = (kvp, th, dk, target)
    with _SPEK_LOCK:
        if key in _SPEK_CACHE:
            _SPEK_CACHE.move_to_end(key)
            return _SPEK_CACHE[key]
    spek = spekpy.Spek(kvp=kvp, th=th, dk=dk, targ=target)
    with _SPEK_LOCK:
        _SPEK_CACHE[key] = spek
        while len(_SPEK_CACHE) > 16:
            _SPEK_CACHE.popitem(last=False)
    return spek


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class Spectrum:
    """A photon spectrum: energy bins and the fluence in each.

    Attributes
    ----------
    energies_kev : ndarray (E,) float64
        Bin centres, keV.
    fluence : ndarray (E,) float64
        Photons per bin per mm^2 per mAs at 1 m (see the module docstring).
    kvp : float
        Tube voltage in kV (for a monochromatic spectrum, its energy).
    filtration : dict
        Filter material -> thickness in mm (SpekPy spectra), for the record.
    anode_angle : float or None
        Degrees (SpekPy spectra).
    """

    energies_kev: np.ndarray
    fluence: np.ndarray
    kvp: float
    filtration: dict = field(default_factory=dict)
    anode_angle: float | None = None

    def __post_init__(self):
        e = _energies(self.energies_kev)
        f = np.atleast_1d(np.asarray(self.fluence, dtype=np.float64))
        if f.shape != e.shape:
            raise ValueError(f"fluence shape {f.shape} must match energies_kev shape {e.shape}")
        if not np.all(np.isfinite(f)) or np.any(f < 0) or not np.any(f > 0):
            raise ValueError("fluence must be finite, >= 0 and not all zero")
        e.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "energies_kev", e)
        object.__setattr__(self, "fluence", f)

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def monochromatic(cls, energy_kev, fluence=1.0) -> Spectrum:
        """One line at ``energy_kev`` (keV) carrying ``fluence`` photons / (mm^2 mAs) at 1 m."""
        e = _check_number("energy_kev", energy_kev, positive=True)
        f = _check_number("fluence", fluence, positive=True)
        return cls(np.array([e]), np.array([f]), kvp=e)

    @classmethod
    def from_spekpy(
        cls, kvp, filtration=None, anode_angle=12.0, *, dk=0.5, target="W", keep_zero_bins=False
    ) -> Spectrum:
        """Tube spectrum from SpekPy (Poludniowski et al., Phys. Med. Biol. 66, 2021).

        Parameters
        ----------
        kvp : float
            Tube voltage, kV, within SpekPy's limits (:data:`SPEKPY_KVP_RANGE`).
        filtration : dict of str to float, optional
            Filter material (SpekPy name or ``"aluminium"``/``"copper"``...) -> thickness in mm.
            Default ``{"Al": 2.5}``.  ``{}`` for the bare anode output.
        anode_angle : float
            Anode angle in degrees, 0 < angle < 90.
        dk : float
            Energy bin width in keV (SpekPy's default 0.5).
        target : str
            Anode material (SpekPy: W, Mo, Rh, Cr, Cu, Ag, Au).
        keep_zero_bins : bool
            Keep bins of zero fluence (by default they are dropped: they contribute nothing).

        Returns
        -------
        Spectrum with bin centres from ``dk`` upwards, below ``kvp``.
        """
        kv = _check_number("kvp", kvp)
        lo, hi = SPEKPY_KVP_RANGE["W" if target == "W" else "other"]
        if not lo <= kv <= hi:
            raise ValueError(f"kvp {kv:g} kV is outside SpekPy's tables for a {target} anode ({lo:g}-{hi:g} kV)")
        th = _check_number("anode_angle", anode_angle)
        if not 0.0 < th < 90.0:
            raise ValueError(f"anode_angle must lie in (0, 90) degrees, got {th:g}")
        dk = _check_number("dk", dk, positive=True)
        if dk > 5.0:
            raise ValueError(f"dk must be <= 5 keV, got {dk:g}")
        filt = {"Al": 2.5} if filtration is None else dict(filtration)
        filt = {
            _FILTER_ALIASES.get(str(k).lower(), k): _check_number(f"filtration[{k!r}]", v, nonneg=True)
            for k, v in filt.items()
        }
        _spekpy()  # ImportError naming the extra, before SpekPy's own errors are wrapped below
        try:
            s = copy.deepcopy(_spek_base(kv, th, dk, str(target)))
            for mat, mm in filt.items():
                if mm > 0:
                    s.filter(mat, mm)
            k, phi = s.get_spectrum(diff=False)  # photons / cm^2 per bin at 100 cm, 1 mAs
        except Exception as exc:  # SpekPy raises bare Exception for bad names
            raise ValueError(f"SpekPy refused kvp={kv:g}, filtration={filt}, target={target!r}: {exc}") from exc
        k = np.asarray(k, dtype=np.float64)
        phi = np.asarray(phi, dtype=np.float64) / 100.0  # per cm^2 -> per mm^2
        keep = (phi > 0) | bool(keep_zero_bins)
        keep &= k >= 1.0  # below 1 keV nothing leaves a tube housing; xraydb starts there
        return cls(k[keep], phi[keep], kvp=kv, filtration=filt, anode_angle=th)

    def rebin(self, width_kev) -> Spectrum:
        """Merge bins into ``width_kev`` wide groups: summed fluence at the fluence-weighted mean energy.

        Fewer bins make :func:`synxray.physics.detect` proportionally faster; the photon count
        and the mean energy are kept exactly, the attenuation within a group is taken at its mean
        energy (an approximation, close where mu is smooth; see ``docs/physics.md``).
        """
        w = _check_number("width_kev", width_kev, positive=True)
        e, f = self.energies_kev, self.fluence
        g = np.floor((e - e[0]) / w + 1e-9).astype(np.int64)
        _, inv = np.unique(g, return_inverse=True)
        ff = np.bincount(inv, weights=f)
        ef = np.bincount(inv, weights=f * e)
        keep = ff > 0
        return Spectrum(ef[keep] / ff[keep], ff[keep], self.kvp, dict(self.filtration), self.anode_angle)

    # -- derived quantities -------------------------------------------------------------------
    def mean_energy(self) -> float:
        """Fluence-weighted mean energy, keV."""
        return float(np.sum(self.fluence * self.energies_kev) / np.sum(self.fluence))

    def total_fluence(self) -> float:
        """Photons per mm^2 per mAs at 1 m, summed over bins."""
        return float(np.sum(self.fluence))

    def photons_per_pixel(self, *, mas=1.0, sdd_mm=1000.0, pixel_area_mm2=1.0) -> float:
        """Expected photons reaching one pixel of the flat field (no object), inverse-square scaled."""
        mas = _check_number("mas", mas, nonneg=True)
        sdd = _check_number("sdd_mm", sdd_mm, positive=True)
        area = _check_number("pixel_area_mm2", pixel_area_mm2, positive=True)
        return self.total_fluence() * mas * (1000.0 / sdd) ** 2 * area

    def filtered(self, material, thickness_mm, density=None) -> Spectrum:
        """This spectrum after ``thickness_mm`` of ``material`` (Beer-Lambert per bin, xraydb mu/rho)."""
        t = _check_number("thickness_mm", thickness_mm, nonneg=True)
        rho = get_material(material).density if density is None else _check_number("density", density, positive=True)
        mu = mass_attenuation(material, self.energies_kev)[0] * rho  # 1/cm
        return Spectrum(
            self.energies_kev,
            self.fluence * np.exp(-mu * t / 10.0),
            self.kvp,
            dict(self.filtration, **{material: self.filtration.get(material, 0.0) + t}),
            self.anode_angle,
        )

    def air_kerma_weights(self) -> np.ndarray:
        """Per-bin air kerma up to a constant: ``fluence * E * mu_en/rho(air, E)`` (NIST table)."""
        return self.fluence * self.energies_kev * muen_air(self.energies_kev)

    def hvl(self, material="Al", *, density=None) -> float:
        """First half-value layer in mm: the thickness that halves the air kerma.

        Computed here from xraydb ``mu/rho`` of ``material`` (narrow beam) and the NIST air
        ``mu_en/rho`` table, by bisection on ``sum_E w(E) exp(-mu(E) t) = sum_E w(E) / 2`` with
        ``w`` the air kerma weights -- not SpekPy's own routine.

        Parameters
        ----------
        material : str
            Registry name (``"aluminium"``, ``"water"``, ...) or ``"Al"``/``"Cu"`` (as SpekPy spells).
        density : float, optional
            g/cm^3; default the material's nominal density.
        """
        alias = {"Al": "aluminium", "Ti": "titanium"}
        name = alias.get(material, material)
        if name == "Cu":
            raise ValueError("copper is not in the material registry; use 'aluminium' or add Cu to MATERIALS")
        rho = get_material(name).density if density is None else _check_number("density", density, positive=True)
        mu = mass_attenuation(name, self.energies_kev)[0] * rho / 10.0  # 1/mm
        w = self.air_kerma_weights()
        k0 = w.sum()

        def frac(t):
            return float(np.sum(w * np.exp(-mu * t)) / k0) - 0.5

        lo, hi = 0.0, math.log(2.0) / mu.max()  # the most attenuated bin halves here
        while frac(hi) > 0:
            lo, hi = hi, hi * 2.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if frac(mid) > 0:
                lo = mid
            else:
                hi = mid
            if hi - lo < 1e-12 * max(hi, 1e-12):
                break
        return 0.5 * (lo + hi)

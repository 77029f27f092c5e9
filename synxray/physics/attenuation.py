"""Mass attenuation coefficients from xraydb (Elam, Ravel & Sieber tables, NIST-consistent).

``mu/rho`` of a material is the mass-fraction-weighted sum of its elements' total cross sections
(photoelectric + coherent + incoherent, as NIST XCOM "total with coherent"), the mixture rule of
NIST SRD 126.  The Elam tables hold from 1 keV to 800 keV here (xraydb warns outside 0.8-800 keV).
"""

from __future__ import annotations

import functools

import numpy as np

from .materials import get_material

__all__ = ["ENERGY_RANGE_KEV", "MUEN_AIR_NIST", "mass_attenuation", "muen_air"]

#: Energies accepted, keV (the reliable range of the Elam tables in xraydb).
ENERGY_RANGE_KEV = (1.0, 800.0)


def _energies(energies_kev) -> np.ndarray:
    e = np.atleast_1d(np.asarray(energies_kev, dtype=np.float64))
    if e.ndim != 1 or e.size == 0:
        raise ValueError(f"energies_kev must be a non-empty 1-D sequence, got shape {e.shape}")
    if not np.all(np.isfinite(e)):
        raise ValueError("energies_kev hold NaN/inf")
    lo, hi = ENERGY_RANGE_KEV
    if e.min() < lo or e.max() > hi:
        raise ValueError(
            f"energies must lie in {lo:g}..{hi:g} keV (xraydb's Elam tables), got {e.min():g}..{e.max():g} keV"
        )
    return e


@functools.lru_cache(maxsize=256)
def _mu_rho(name: str, energies: tuple) -> np.ndarray:
    import warnings

    import xraydb

    mat = get_material(name)
    e_ev = np.asarray(energies) * 1000.0
    out = np.zeros(len(energies))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # range already checked
        for el, w in mat.composition.items():
            out += w * np.asarray(xraydb.mu_elam(el, e_ev, kind="total"), dtype=np.float64)
    out.setflags(write=False)
    return out


def mass_attenuation(names, energies_kev) -> np.ndarray:
    """Mass attenuation coefficient of each material at each energy.

    Parameters
    ----------
    names : str or sequence of str
        Material names from :data:`synxray.physics.MATERIALS`.
    energies_kev : array_like (E,)
        Photon energies in keV, within :data:`ENERGY_RANGE_KEV`.

    Returns
    -------
    ndarray float64 (M, E), cm^2/g: total attenuation including coherent scattering (NIST XCOM
    "total with coherent"), from xraydb's Elam tables, cached per material and energy grid.
    """
    if isinstance(names, str):
        names = (names,)
    names = tuple(names)
    if not names:
        raise ValueError("names must name at least one material")
    for n in names:
        get_material(n)
    e = _energies(energies_kev)
    key = tuple(e.tolist())
    return np.stack([_mu_rho(n, key) for n in names]).copy()


# Dry air mass energy-absorption coefficient, NIST SRD 126 Table 4 (Hubbell & Seltzer 2004),
# "Air, Dry (near sea level)", energy (keV), mu_en/rho (cm^2/g); the Ar K edge at 3.2029 keV.
MUEN_AIR_NIST = np.array(
    [
        [1.0, 3599.0],
        [1.5, 1188.0],
        [2.0, 526.2],
        [3.0, 161.4],
        [3.2029, 133.0],
        [3.2029, 146.0],
        [4.0, 76.36],
        [5.0, 39.31],
        [6.0, 22.70],
        [8.0, 9.446],
        [10.0, 4.742],
        [15.0, 1.334],
        [20.0, 0.5389],
        [30.0, 0.1537],
        [40.0, 0.06833],
        [50.0, 0.04098],
        [60.0, 0.03041],
        [80.0, 0.02407],
        [100.0, 0.02325],
        [150.0, 0.02496],
        [200.0, 0.02672],
        [300.0, 0.02872],
        [400.0, 0.02949],
        [500.0, 0.02966],
        [600.0, 0.02953],
        [800.0, 0.02882],
    ]
)


def muen_air(energies_kev) -> np.ndarray:
    """Air mass energy-absorption coefficient (cm^2/g) by log-log interpolation of the NIST table.

    Parameters
    ----------
    energies_kev : array_like (E,)
        keV within :data:`ENERGY_RANGE_KEV`.

    Returns
    -------
    ndarray float64 (E,).  Used to weight a spectrum by air kerma (HVL).
    """
    e = _energies(energies_kev)
    ek, mu = MUEN_AIR_NIST[:, 0], MUEN_AIR_NIST[:, 1]
    edge = 3.2029
    le = np.log(e)
    below = e < edge
    out = np.empty_like(e)
    # interpolate each side of the argon K edge on its own rows
    lo_rows = ek <= edge
    lo_rows[5] = False
    hi_rows = ~lo_rows
    out[below] = np.exp(np.interp(le[below], np.log(ek[lo_rows]), np.log(mu[lo_rows])))
    out[~below] = np.exp(np.interp(le[~below], np.log(ek[hi_rows]), np.log(mu[hi_rows])))
    return out

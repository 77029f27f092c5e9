"""synxray.physics.Spectrum: SpekPy spectra, our own HVL against SpekPy's, monochromatic fallback."""

import copy
import math
import re
import sys

import numpy as np
import pytest

from synxray.physics import Spectrum, mass_attenuation
from synxray.physics.spectrum import _spek_base

spekpy = pytest.importorskip("spekpy", reason="SpekPy is the physics extra: pip install 'synxray[physics]'")

# (kVp, filtration in mm) spanning fluoroscopy to chest radiography, with and without copper
DK = 1.0  # keV bins: half of SpekPy's default work, the same physics
HVL_CASES = [(50, {"Al": 2.5}), (80, {"Al": 3.0}), (120, {"Al": 2.5, "Cu": 0.2})]  # 80 kVp reused below


@pytest.mark.parametrize("kvp, filt", HVL_CASES)
def test_hvl_in_aluminium_matches_spekpy_within_2_percent(kvp, filt):
    ours = Spectrum.from_spekpy(kvp, filt, anode_angle=12, dk=DK)
    # SpekPy's own model object (the unfiltered one synxray built and cached, copied: building one
    # takes seconds); SpekPy filters it and computes its HVL with its own attenuation tables
    ref = copy.deepcopy(_spek_base(float(kvp), 12.0, DK, "W"))
    for mat, mm in filt.items():
        ref.filter(mat, mm)
    # our HVL: xraydb mu/rho of Al and NIST air mu_en/rho over the spectrum; SpekPy: its own tables
    assert ours.hvl("Al") == pytest.approx(ref.get_hvl1(matl="Al", to="air"), rel=0.02)
    # the spectrum itself is SpekPy's: photons per bin per cm^2 at 1 m, 1 mAs, /100 -> per mm^2
    k, phi = ref.get_spectrum(diff=False)
    keep = phi > 0
    np.testing.assert_allclose(ours.energies_kev, k[keep])
    np.testing.assert_allclose(ours.fluence, phi[keep] / 100.0, rtol=1e-12)
    assert ours.kvp == kvp and ours.energies_kev.max() < kvp
    # mean energy: an independent plain sum
    assert ours.mean_energy() == pytest.approx(sum(e * f for e, f in zip(k, phi)) / sum(phi), rel=1e-12)


def test_more_filtration_hardens_the_beam():
    soft = Spectrum.from_spekpy(80, {"Al": 1.0}, dk=DK)
    hard = soft.filtered("aluminium", 3.0)
    assert hard.hvl("aluminium") > soft.hvl("aluminium")
    assert hard.mean_energy() > soft.mean_energy()
    assert hard.filtration["aluminium"] == 3.0


def test_monochromatic_hvl_and_mean_energy_are_analytic():
    s = Spectrum.monochromatic(60.0, fluence=1e4)
    assert s.mean_energy() == 60.0 and s.kvp == 60.0 and s.total_fluence() == 1e4
    mu_mm = mass_attenuation("aluminium", [60.0])[0, 0] * 2.699 / 10.0
    assert s.hvl("aluminium") == pytest.approx(math.log(2.0) / mu_mm, rel=1e-9)


def test_photons_per_pixel_inverse_square_and_linear_in_mas():
    s = Spectrum.monochromatic(50.0, fluence=2.0e4)  # photons / (mm^2 mAs) at 1 m
    assert s.photons_per_pixel(mas=1.0, sdd_mm=1000.0, pixel_area_mm2=1.0) == pytest.approx(2.0e4)
    assert s.photons_per_pixel(mas=2.5, sdd_mm=2000.0, pixel_area_mm2=0.16) == pytest.approx(2.0e4 * 2.5 / 4 * 0.16)


def test_without_spekpy_the_error_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "spekpy", None)  # import spekpy now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'synxray\[physics\]'"):
        Spectrum.from_spekpy(80)
    assert Spectrum.monochromatic(70.0).mean_energy() == 70.0  # the fallback needs nothing


@pytest.mark.parametrize(
    "call, msg",
    [
        (lambda: Spectrum.from_spekpy(5), "outside SpekPy's tables"),
        (lambda: Spectrum.from_spekpy(600), "outside SpekPy's tables"),
        (lambda: Spectrum.from_spekpy(80, target="Mo"), "outside SpekPy's tables"),
        (lambda: Spectrum.from_spekpy(80, {"Al": -1.0}), "must be >= 0"),
        (lambda: Spectrum.from_spekpy(80, anode_angle=95), "anode_angle"),
        (lambda: Spectrum.from_spekpy(80, {"Kryptonite": 1.0}, dk=DK), "SpekPy refused"),
        (lambda: Spectrum.monochromatic(-60.0), "energy_kev must be > 0"),
        (lambda: Spectrum.monochromatic(0.5), "energies must lie in 1..800 keV"),
        (lambda: Spectrum.monochromatic(60.0, fluence=-1.0), "fluence must be > 0"),
        (lambda: Spectrum(np.array([50.0, 60.0]), np.array([1.0]), kvp=60.0), "must match"),
        (lambda: Spectrum.monochromatic(60.0).photons_per_pixel(mas=-1.0), "mas must be >= 0"),
        (lambda: Spectrum.monochromatic(60.0).hvl("unobtainium"), "unknown material"),
    ],
)
def test_bad_parameters_are_rejected(call, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        call()

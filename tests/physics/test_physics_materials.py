"""synxray.physics materials and attenuation against published tables (NIST SRD 126, Schneider 1996)."""

import re

import numpy as np
import pytest

from synxray.physics import (
    DEFAULT_BANDS_HU,
    MATERIALS,
    MaterialModel,
    hu_to_density,
    mass_attenuation,
    muen_air,
)

# mu/rho in cm^2/g, typed from NIST SRD 126 Table 4 (J. H. Hubbell and S. M. Seltzer, "Tables of
# X-Ray Mass Attenuation Coefficients and Mass Energy-Absorption Coefficients", NISTIR 5632,
# version 1.4, 2004; physics.nist.gov/PhysRefData/XrayMassCoef/ComTab/{water,bone,air}.html),
# at 30, 60 and 100 keV.
NIST_MU_RHO = {
    "water": (0.3756, 0.2059, 0.1707),  # Water, Liquid
    "cortical_bone": (1.331, 0.3148, 0.1855),  # Bone, Cortical (ICRU-44)
    "bone": (1.331, 0.3148, 0.1855),  # the default model's bone is the same ICRU-44 tissue
    "air": (0.3538, 0.1875, 0.1541),  # Air, Dry (near sea level)
}
# mu_en/rho of dry air from the same table (the kerma weights of the HVL)
NIST_MUEN_AIR = {30.0: 0.1537, 60.0: 0.03041, 100.0: 0.02325}


@pytest.mark.parametrize("name", sorted(NIST_MU_RHO))
def test_mass_attenuation_matches_nist_table(name):
    got = mass_attenuation(name, [30.0, 60.0, 100.0])
    assert got.shape == (1, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got[0], NIST_MU_RHO[name], rtol=0.01)


def test_mass_attenuation_shape_order_and_cache_is_not_shared_mutable():
    e = np.linspace(20.0, 120.0, 11)
    a = mass_attenuation(["water", "bone", "titanium"], e)
    assert a.shape == (3, 11)
    assert np.all(np.diff(a[0]) < 0)  # no edges in water over 20-120 keV: falls monotonically
    # up to 60 keV titanium attenuates far more per gram than water (photoelectric ~ Z^3)
    assert np.all(a[2][e <= 60] > 2.0 * a[0][e <= 60])
    before = mass_attenuation("water", e)
    a[:] = 0  # the caller's copy; the cache must not change
    np.testing.assert_array_equal(mass_attenuation("water", e), before)


def test_muen_air_reproduces_table_and_interpolates_log_log():
    for e, v in NIST_MUEN_AIR.items():
        assert muen_air([e])[0] == pytest.approx(v, rel=1e-12)
    # halfway in log energy between 60 and 80 keV: the geometric mean of the two table values
    mid = np.sqrt(60.0 * 80.0)
    assert muen_air([mid])[0] == pytest.approx(np.sqrt(0.03041 * 0.02407), rel=1e-9)


def test_density_calibration_pins_and_schneider_points():
    # water and dry air pinned; the tissue points of Schneider, Pedroni & Lomax (PMB 41, 111, 1996),
    # their CT numbers minus 1000: inflated lung 259 -> 0.26, adipose 930 -> 0.95, 1098 -> 1.10,
    # bone 1260 -> 1.18, cortical bone 2376 -> 1.92 g/cm^3
    hu = [-1000, 0, -741, -70, 98, 260, 1376]
    rho = [1.205e-3, 1.0, 0.26, 0.95, 1.10, 1.18, 1.92]
    np.testing.assert_allclose(hu_to_density(hu), rho, rtol=1e-12)
    assert hu_to_density(-3024) == pytest.approx(1.205e-3)
    # above cortical bone the slope of their bone fit (0.6625 kg/m^3 per CT number)
    assert hu_to_density(2376) - hu_to_density(1376) == pytest.approx(0.6625, rel=1e-9)
    h = np.arange(-1024, 3072, 1.0)
    assert np.all(np.diff(hu_to_density(h)) >= 0)


def test_default_model_fractions_and_partial_density():
    m = MaterialModel.default()
    assert m.names == ("air", "lung", "soft_tissue", "bone") and not m.is_label_model
    h = np.arange(-1100.0, 3072.0, 0.5)
    f = m.fractions(h)
    assert f.shape == (4, h.size)
    np.testing.assert_allclose(f.sum(0), 1.0, atol=1e-12)
    assert f.min() >= 0
    pd = m.partial_density(h)
    np.testing.assert_allclose(pd.sum(0), hu_to_density(h), rtol=1e-12)
    # pure materials outside the documented bands, half-half at each band's middle
    (_, a1), (b0, b1), (c0, _) = DEFAULT_BANDS_HU
    pure = {-1000.0: 0, (a1 + b0) / 2: 1, (b1 + c0) / 2: 2, 2000.0: 3}
    for hu, idx in pure.items():
        np.testing.assert_array_equal(m.fractions([hu])[:, 0], np.eye(4)[idx])
    for k, (lo, hi) in enumerate(DEFAULT_BANDS_HU):
        fr = m.fractions([(lo + hi) / 2])[:, 0]
        assert fr[k] == pytest.approx(0.5) and fr[k + 1] == pytest.approx(0.5)
    # shape of a volume is kept
    assert m.partial_density(np.zeros((2, 3, 5))).shape == (4, 2, 3, 5)


def test_density_table_samples_partial_density():
    m = MaterialModel.default()
    t = m.density_table(-1024, 3071, 1.0)
    assert t.table.shape == (4, 4096) and t.table.dtype == np.float32
    assert (t.hu_min, t.step) == (-1024.0, 1.0)
    hu = t.hu_min + t.step * np.arange(t.table.shape[1])
    np.testing.assert_allclose(t.table, m.partial_density(hu), rtol=2e-7, atol=1e-9)
    # a kernel's linear interpolation between entries stays close to the exact curve (rho * fraction
    # is quadratic inside a band, so 1-HU linear interpolation is off by ~1e-6 g/cm^3 there)
    q = np.array([-950.3, -420.7, 55.5, 612.25])
    idx = (q - t.hu_min) / t.step
    interp = np.stack([np.interp(idx, np.arange(t.table.shape[1]), row) for row in t.table])
    np.testing.assert_allclose(interp, m.partial_density(q), atol=1e-5)
    coarse = m.density_table(-1000, 1000, 2.5)
    assert coarse.table.shape == (4, 801)


def test_label_model_one_hot_with_hu_or_nominal_density():
    names = ("soft_tissue", "bone", "stainless_steel")
    m = MaterialModel.from_labels(names)
    assert m.is_label_model and m.names == names
    hu = np.array([[0.0, 1376.0, 3071.0]])
    lab = np.array([[0, 1, 2]])
    pd = m.partial_density(hu, lab)
    expect = np.zeros((3, 1, 3))
    expect[0, 0, 0], expect[1, 0, 1], expect[2, 0, 2] = 1.0, 1.92, hu_to_density(3071.0)
    np.testing.assert_allclose(pd, expect, rtol=1e-12)
    nom = MaterialModel.from_labels(names, density="nominal").partial_density(hu, lab)
    assert nom[2, 0, 2] == MATERIALS["stainless_steel"].density == 8.0
    tab = MaterialModel.from_labels(names, density="nominal").density_table(-100, 100, 100)
    np.testing.assert_allclose(tab.table[:, 0], [1.06, 1.92, 8.0], rtol=1e-6)


def test_metals_and_tools_by_name():
    for name, rho in [
        ("stainless_steel", 8.0),
        ("titanium", 4.54),
        ("aluminium", 2.699),
        ("water", 1.0),
        ("cortical_bone", 1.92),
    ]:
        assert MATERIALS[name].density == rho
        assert sum(MATERIALS[name].composition.values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    "call, msg",
    [
        (lambda: mass_attenuation("unobtainium", [60.0]), "unknown material 'unobtainium'"),
        (lambda: mass_attenuation("water", [0.5]), "energies must lie in 1..800 keV"),
        (lambda: mass_attenuation("water", [60.0, 900.0]), "energies must lie in 1..800 keV"),
        (lambda: mass_attenuation("water", [np.nan]), "NaN"),
        (lambda: MaterialModel(("air", "bogus")), "unknown material 'bogus'"),
        (lambda: MaterialModel(("air", "water")), "bands"),
        (lambda: MaterialModel(("air", "lung", "water"), [(0, 10), (5, 20)]), "not overlapping"),
        (lambda: MaterialModel.default().partial_density([np.inf]), "NaN/inf"),
        (lambda: MaterialModel.default().density_table(0, -5), "must exceed"),
        (lambda: MaterialModel.default().density_table(step=0), "step must be > 0"),
        (lambda: MaterialModel.from_labels(("air", "water")).partial_density([0.0]), "needs labels"),
        (lambda: MaterialModel.from_labels(("air", "water")).partial_density([0.0], [2]), "0..1"),
        (lambda: MaterialModel.from_labels(("air",), density="x"), "'hu' or 'nominal'"),
    ],
)
def test_bad_parameters_are_rejected_with_one_clear_line(call, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        call()

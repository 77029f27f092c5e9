"""``model="physics"`` of render_carm and ``synxray carm --model physics`` (issue 14)."""

import numpy as np
import pytest
import torch

from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.needle import Needle, needle_chord
from synxray.carm.projector import CarmProjector, render_carm
from synxray.carm.rays import geometry_rays
from synxray.cli import main
from synxray.kernels import material_numpy
from synxray.physics import MaterialModel, Spectrum, mass_attenuation
from synxray.physics.materials import DensityTable

SPACING = (1.2, 0.9, 1.1)


class LinearWater(MaterialModel):
    """One material (water), ``rho = max(0, 1 + HU / 1000)`` g/cm^3: the attenuation model's HU mapping."""

    def __init__(self):
        super().__init__(("water",))

    def partial_density(self, hu, labels=None):
        return np.maximum(0.0, 1.0 + np.asarray(hu, np.float64) / 1000.0)[None]

    def density_table(self, hu_min=-1024.0, hu_max=3071.0, step=1.0):
        h = hu_min + step * np.arange(int((hu_max - hu_min) / step) + 1)
        return DensityTable(self.partial_density(h).astype(np.float32), hu_min, step)


def _volume(rng, shape=(14, 16, 15)):
    """Smooth random HU in [-1000, 2500] (no clipping in either model)."""
    from scipy.ndimage import gaussian_filter

    hu = gaussian_filter(rng.uniform(-1000, 2500, shape), 1.0)
    return np.clip(hu, -1000, 2500).astype(np.float32)


def _geoms():
    cone = Geometry(
        detector_shape=(18, 20),
        pixel_pitch=(1.6, 1.6),
        sid=120.0,
        sdd=200.0,
        primary=25.0,
        secondary=-12.0,
        inplane=5.0,
    )
    par = Geometry(
        detector_shape=(18, 20), pixel_pitch=(1.0, 1.0), projection="parallel", primary=-50.0, secondary=15.0
    )
    return cone, par


def _three_lines():
    # a small polychromatic spectrum (no SpekPy needed): 40, 60, 90 keV
    return Spectrum(np.array([40.0, 60.0, 90.0]), np.array([2.0e5, 5.0e5, 1.5e5]), kvp=100.0)


@pytest.mark.parametrize("energy", [30.0, 60.0, 100.0])
def test_monochromatic_limit_equals_attenuation_model(energy):
    """One water material with rho = 1 + HU/1000 and a line spectrum at E: -log(I/I0) is the attenuation
    model's integral with mu_water = rho_water * mu/rho(water, E) (1 g/cm^3, cm^-1 -> mm^-1)."""
    hu = _volume(np.random.default_rng(1))
    mu_water = 1.0 * float(mass_attenuation("water", [energy])[0, 0]) / 10.0
    for g in _geoms():
        phys = render_carm(
            hu,
            g,
            model="physics",
            spacing=SPACING,
            materials=LinearWater(),
            spectrum=Spectrum.monochromatic(energy),
            device="cpu",
        )
        att = render_carm(hu, g, model="attenuation", spacing=SPACING, mu_water=mu_water, method="ray", device="cpu")
        p, a = phys.integral.numpy(), att.integral.numpy()
        assert a.max() > 0.5  # thick enough to matter
        np.testing.assert_allclose(p, a, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(phys.image.numpy(), att.image.numpy(), rtol=2e-5, atol=1e-6)
        assert phys.materials == ("water",) and phys.path_lengths.shape == (1, 18, 20)


def test_polychromatic_signal_is_the_direct_sum_over_energies():
    """Default four materials, three energy lines: integral = -log(sum_E w_E exp(-sum_m mu_m(E) L_m) / sum w)
    with L from the float64 NumPy reference and mu from xraydb, beam hardening included."""
    model = MaterialModel.default()
    hu = _volume(np.random.default_rng(2))
    sp = _three_lines()
    for g in _geoms():
        res = render_carm(hu, g, model="physics", spacing=SPACING, spectrum=sp, device="cpu")
        o, d = geometry_rays(g, hu.shape, SPACING)
        L = material_numpy.path_lengths(
            hu, SPACING, o.numpy(), d.numpy(), model.partial_density, 0.5 * min(SPACING), hu_range=(-1024, 3071)
        )  # (R, M)
        mu = mass_attenuation(model.names, sp.energies_kev)  # (M, E)
        w = sp.fluence * sp.energies_kev  # energy-integrating
        I = np.exp(-L @ mu) @ w
        ref = -np.log(I / w.sum()).reshape(g.detector_shape)
        assert res.materials == model.names
        np.testing.assert_allclose(res.path_lengths.numpy(), L.T.reshape(4, *g.detector_shape), rtol=3e-4, atol=1e-6)
        np.testing.assert_allclose(res.integral.numpy(), ref, rtol=1e-4, atol=1e-5)
        # photon counting weights photons, not energy: a softer effective beam, so more attenuation
        pc = render_carm(hu, g, model="physics", spacing=SPACING, spectrum=sp, detector="photon_counting", device="cpu")
        refpc = -np.log((np.exp(-L @ mu) @ sp.fluence) / sp.fluence.sum()).reshape(g.detector_shape)
        np.testing.assert_allclose(pc.integral.numpy(), refpc, rtol=1e-4, atol=1e-5)
        thick = ref > 1.0
        assert (pc.integral.numpy()[thick] > res.integral.numpy()[thick]).all()


def test_needle_is_a_metal_channel():
    hu = np.zeros((12, 12, 12), np.float32)
    g = Geometry(detector_shape=(16, 16), pixel_pitch=(1.0, 1.0), projection="parallel")
    needle = Needle.from_points([1.0, 5.5, 5.5, 10.0, 5.5, 5.5], radius=1.5, tip_length=2.0)
    chord = needle_chord(needle, *pixel_rays(g, hu.shape, (1.0, 1.0, 1.0)))
    assert chord.max() > 2.0
    sp = Spectrum.monochromatic(60.0)
    base = render_carm(hu, g, model="physics", spectrum=sp, device="cpu")
    for metal, rho in (("stainless_steel", 8.00), ("titanium", 4.54)):
        res = render_carm(hu, g, model="physics", spectrum=sp, needle=needle, needle_material=metal, device="cpu")
        assert res.materials == ("air", "lung", "soft_tissue", "bone", metal)
        np.testing.assert_allclose(res.path_lengths[4].numpy(), chord * rho / 10.0, rtol=1e-6, atol=1e-7)
        mu = float(mass_attenuation(metal, [60.0])[0, 0])
        np.testing.assert_allclose(
            (res.integral - base.integral).numpy(), mu * chord * rho / 10.0, rtol=1e-4, atol=2e-5
        )
    # a label model that already holds the metal adds the needle to that channel
    lab = MaterialModel.from_labels(("soft_tissue", "titanium"))
    res = render_carm(
        hu,
        g,
        model="physics",
        spectrum=sp,
        materials=lab,
        labels=np.zeros(hu.shape, np.uint8),
        needle=needle,
        needle_material="titanium",
        device="cpu",
    )
    assert res.materials == ("soft_tissue", "titanium")
    np.testing.assert_allclose(res.path_lengths[1].numpy(), chord * 0.454, rtol=1e-6, atol=1e-7)


def test_same_seed_same_noise_other_seed_other_noise():
    hu = _volume(np.random.default_rng(4))
    g = _geoms()[0]
    kw = dict(model="physics", spacing=SPACING, spectrum=_three_lines(), mas=0.05, noise=True, device="cpu")
    a = render_carm(hu, g, seed=7, **kw).image
    b = render_carm(hu, g, seed=7, **kw).image
    c = render_carm(hu, g, seed=8, **kw).image
    clean = render_carm(hu, g, model="physics", spacing=SPACING, spectrum=_three_lines(), mas=0.05, device="cpu")
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    # the noise is the Poisson size: relative std of the transmission about 1/sqrt(photons)
    n0 = _three_lines().photons_per_pixel(mas=0.05, sdd_mm=g.sdd, pixel_area_mm2=1.6 * 1.6)
    rel = ((a - clean.image) / clean.image).numpy()
    assert 0.3 / np.sqrt(n0) < rel.std() < 30 / np.sqrt(n0)
    # a projector's render equals view 0 of a sweep with the same seed; identical views get other noise
    proj = CarmProjector(hu, **kw)
    st = proj.sweep([g, g], seed=7)
    assert torch.equal(st.image[0], a)
    assert not torch.equal(st.image[0], st.image[1])
    assert torch.equal(proj.render(g, seed=8).image, c)


def test_electronic_noise_blur_and_scatter_in_their_order():
    """A 10 mm water slab (0 HU is 1 g/cm^3 soft tissue) filling a parallel detector: every pixel is the same,
    so blur leaves it, scatter adds spr of it, electronic noise has the asked sigma in photon units."""
    hu = np.zeros((10, 24, 24), np.float32)
    g = Geometry(detector_shape=(16, 16), pixel_pitch=(1.0, 1.0), projection="parallel")
    sp = Spectrum.monochromatic(60.0, fluence=1e4)
    kw = dict(model="physics", spectrum=sp, device="cpu")
    p = float(mass_attenuation("soft_tissue", [60.0])[0, 0]) * 1.0  # 10 mm of 1 g/cm^3
    base = render_carm(hu, g, **kw)
    np.testing.assert_allclose(base.integral.numpy(), p, rtol=1e-5)
    np.testing.assert_allclose(render_carm(hu, g, blur=2.0, **kw).integral.numpy(), p, rtol=1e-5)
    sc = render_carm(hu, g, scatter={"spr": 0.3, "kernel_sigma_mm": 5.0}, **kw)
    np.testing.assert_allclose(sc.integral.numpy(), p - np.log(1.3), rtol=1e-5)
    n0 = sp.photons_per_pixel(mas=1.0, sdd_mm=g.sdd, pixel_area_mm2=1.0)
    el = render_carm(hu, g, noise={"quantum": False, "electronic": 50.0}, seed=1, **kw)
    t = el.image.numpy() * n0  # transmission in flat-field photons
    assert abs(t.std() - 50.0) < 0.25 * 50.0
    assert abs(t.mean() - n0 * np.exp(-p)) < 4 * 50.0 / 16
    # blur after the Poisson draw smooths the noise
    q = render_carm(hu, g, noise=True, seed=2, **kw).image.numpy()
    qb = render_carm(hu, g, noise=True, seed=2, blur=1.0, **kw).image.numpy()
    assert qb.std() < 0.6 * q.std()


def test_looks():
    hu = _volume(np.random.default_rng(5))
    g = _geoms()[0]
    kw = dict(model="physics", spacing=SPACING, spectrum=_three_lines(), device="cpu")
    tr = render_carm(hu, g, **kw)
    np.testing.assert_allclose(tr.image.numpy(), np.exp(-tr.integral.numpy()), rtol=1e-5)
    lg = render_carm(hu, g, look="log", **kw)
    np.testing.assert_array_equal(lg.image.numpy(), tr.integral.numpy())
    rg = render_carm(hu, g, look="radiograph", window=(0.5, 2.0), **kw).image.numpy()
    np.testing.assert_allclose(rg, np.clip((tr.integral.numpy() - 0.5) / 1.5, 0, 1), atol=1e-6)
    fl = render_carm(hu, g, look="fluoroscopy", window=(0.5, 2.0), **kw).image.numpy()
    np.testing.assert_allclose(fl, 1.0 - rg, atol=1e-6)
    auto = render_carm(hu, g, look="radiograph", **kw).image.numpy()
    lo, hi = np.percentile(tr.integral.numpy(), [0.5, 99.5])
    np.testing.assert_allclose(auto, np.clip((tr.integral.numpy() - lo) / (hi - lo), 0, 1), atol=1e-5)


def test_label_map_render():
    """Two labelled halves of one HU value: each material's channel holds its half."""
    hu = np.zeros((10, 10, 10), np.float32)
    labels = np.zeros(hu.shape, np.uint8)
    labels[:, :, 5:] = 1
    g = Geometry(detector_shape=(10, 10), pixel_pitch=(1.0, 1.0), projection="parallel")
    res = render_carm(
        hu,
        g,
        model="physics",
        materials=MaterialModel.from_labels(("soft_tissue", "bone")),
        labels=labels,
        spectrum=Spectrum.monochromatic(60.0),
        device="cpu",
    )
    L = res.path_lengths.numpy()
    # 10 mm at 1 g/cm^3 (HU 0) in the channel of each half; columns 0-4 soft tissue, 5-9 bone
    np.testing.assert_allclose(L[0][:, :5], 1.0, rtol=1e-5)
    np.testing.assert_allclose(L[1][:, 5:], 1.0, rtol=1e-5)
    np.testing.assert_allclose(L[0][:, 5:], 0.0, atol=1e-7)
    np.testing.assert_allclose(L[1][:, :5], 0.0, atol=1e-7)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(kvp=5.0), "outside SpekPy's tables"),
        (dict(kvp=600.0), "outside SpekPy's tables"),
        (dict(mas=-1.0), "mas"),
        (dict(mas=0.0), "mas"),
        (dict(needle_material="unobtanium"), "unknown material 'unobtanium'"),
        (dict(look="xray"), "unknown look"),
        (dict(detector="ccd"), "unknown detector"),
        (dict(noise="yes"), "noise must be"),
        (dict(noise={"electronic": -1.0}), "electronic"),
        (dict(seed=-3), "seed"),
        (dict(scatter=-0.1), "scatter"),
        (dict(blur=-1.0), "blur"),
        (dict(window=(2.0, 1.0)), "window"),
        (dict(step=0.0), "step"),
        (dict(spectrum=Spectrum.monochromatic(60.0), kvp=70.0), "not both"),
        (dict(splat="area"), "splat and supersample do not apply"),
        (dict(backend="numba"), "runs on Warp"),
        (dict(air_hu=-900.0), "do not apply to model='physics'"),
        (dict(materials=MaterialModel.from_labels(("air", "bone"))), "needs labels"),
    ],
)
def test_bad_parameters_rejected(kw, match):
    hu = np.zeros((6, 6, 6), np.float32)
    g = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0))
    kw = dict(kw)
    if "kvp" not in kw and "spectrum" not in kw:
        kw["spectrum"] = Spectrum.monochromatic(60.0)
    with pytest.raises(ValueError, match=match):
        render_carm(hu, g, model="physics", device=kw.pop("device", "cpu"), **kw)


def test_physics_arguments_refused_by_other_models_and_seed_by_them():
    hu = np.zeros((6, 6, 6), np.float32)
    g = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0))
    with pytest.raises(TypeError, match="only model='physics'"):
        render_carm(hu, g, model="attenuation", mas=2.0, device="cpu")
    with pytest.raises(ValueError, match="seed applies to model='physics'"):
        CarmProjector(hu, model="attenuation", device="cpu").render(g, seed=1)


def test_missing_spekpy_names_the_fixes(monkeypatch, tmp_path, capsys):
    import synxray.physics.spectrum as spectrum
    from synxray.carm import physics as carm_physics

    def absent():
        raise ImportError("No module named 'spekpy'")

    monkeypatch.setattr(spectrum, "_spekpy", absent)
    carm_physics._spekpy_spectrum.cache_clear()
    hu = np.zeros((6, 6, 6), np.float32)
    with pytest.raises(ImportError, match=r"Spectrum.monochromatic\(energy_kev\)") as exc:
        render_carm(hu, Geometry(detector_shape=(4, 4)), model="physics", kvp=81.0, device="cpu")
    assert "synxray[physics]" in str(exc.value)
    # the command line says the same in one line, exit 2
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--model", "physics", "--kvp", "81"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "synxray[physics]" in err[0] and "--energy KEV" in err[0]
    carm_physics._spekpy_spectrum.cache_clear()


def test_default_spectrum_is_spekpy_120_kvp():
    pytest.importorskip("spekpy", reason="the default spectrum comes from SpekPy (pip install 'synxray[physics]')")
    from synxray.carm.physics import DEFAULT_FILTRATION, MONO_FLUENCE, default_spectrum

    proj = CarmProjector(np.zeros((6, 6, 6), np.float32), model="physics", device="cpu")
    s = proj.renderer.projector(0).spectrum
    assert s is default_spectrum() and s.kvp == 120.0 and s.filtration == DEFAULT_FILTRATION
    assert s.energies_kev.max() < 120.0
    np.testing.assert_allclose(s.total_fluence(), MONO_FLUENCE, rtol=1e-4)  # the CLI's --energy fluence


# -- command line ------------------------------------------------------------------------------------------
@pytest.fixture
def geom(tmp_path):
    path = tmp_path / "g.json"
    Geometry(detector_shape=(20, 18), pixel_pitch=(2.0, 2.0), sid=300.0, sdd=600.0).save(path)
    return path


def test_cli_physics_seeded_noise_and_integral(tmp_path, geom, capsys):
    args = ["carm", "phantom:20", "--geometry", str(geom), "--model", "physics", "--energy", "60", "--device", "cpu"]
    outs = []
    for i, seed in enumerate(["3", "3", "4"]):
        out = tmp_path / f"n{i}.npy"
        assert main(args + ["-o", str(out), "--noise", "--mas", "0.02", "--seed", seed, "--look", "log"]) == 0
        outs.append(np.load(out))
    assert np.array_equal(outs[0], outs[1]) and not np.array_equal(outs[0], outs[2])
    assert "noise seed 3" in capsys.readouterr().out
    clean = tmp_path / "c.npy"
    assert main(args + ["-o", str(clean), "--integral"]) == 0
    from synxray.carm.physics import MONO_FLUENCE
    from synxray.ct.load import phantom_volume

    ref = render_carm(
        phantom_volume(20),
        Geometry.load(geom),
        model="physics",
        spectrum=Spectrum.monochromatic(60.0, fluence=MONO_FLUENCE),
        device="cpu",
    )
    np.testing.assert_allclose(np.load(clean), ref.integral.numpy(), rtol=1e-6)
    png = tmp_path / "r.png"
    assert main(args + ["-o", str(png), "--look", "fluoroscopy", "--blur", "0.8", "--scatter", "0.2"]) == 0
    from PIL import Image

    img = np.asarray(Image.open(png))
    assert img.shape == (20, 18) and img.dtype == np.uint8 and img.std() > 3


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--mas", "-1"], "mas (tube current-time product, mAs) must be > 0"),
        (["--energy", "0.1"], "energies must lie in 1..800 keV"),
        (["--needle", "1", "1", "1", "9", "9", "9", "--needle-material", "unobtanium"], "unknown material"),
        (["--seed", "-2", "--noise"], "seed must be an integer >= 0"),
        (["--splat", "area"], "--splat does not apply to --model physics"),
        (["--air-hu", "-900"], "--air-hu and --body do not apply"),
        (["--kvp", "70", "--energy", "60"], "--energy (a monochromatic beam) excludes --kvp"),
        (["--scatter-sigma", "10"], "--scatter-sigma needs --scatter"),
    ],
)
def test_cli_bad_physics_parameters_exit_2_with_one_line(tmp_path, geom, capsys, extra, match):
    args = [
        "carm",
        "phantom:8",
        "-o",
        str(tmp_path / "x.png"),
        "--geometry",
        str(geom),
        "--model",
        "physics",
        "--device",
        "cpu",
    ]
    if "--kvp" not in extra and "--energy" not in extra:
        args += ["--energy", "60"]
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err


def test_cli_physics_options_need_the_physics_model(tmp_path, capsys):
    assert main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--kvp", "70", "--noise"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--kvp, --noise: only for --model physics" in err[0]
    with pytest.raises(SystemExit) as exc:  # argparse's own choice check
        main(["carm", "phantom:8", "-o", str(tmp_path / "x.png"), "--model", "physics", "--look", "xray"])
    assert exc.value.code == 2

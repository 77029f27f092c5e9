"""synxray.physics detector signal, looks, noise, blur and scatter against independent references."""

import math
import re

import numpy as np
import pytest
import torch
from scipy import ndimage

from synxray.physics import (
    Spectrum,
    add_electronic_noise,
    add_quantum_noise,
    detect,
    detector_blur,
    fluoroscopy,
    gaussian_mtf,
    log_image,
    mass_attenuation,
    radiograph,
    scatter,
)

NAMES = ("air", "lung", "soft_tissue", "bone")


def _poly_spectrum():
    # a made-up tube-like spectrum (no SpekPy): bremsstrahlung-ish ramp times a low-energy cut-off
    e = np.arange(15.0, 120.0, 2.5)
    f = (120.0 - e) * (1.0 - np.exp(-((e / 30.0) ** 3))) * 1.0e3
    return Spectrum(e, f, kvp=120.0)


def _loop_reference(L, mu, spec, k, scale):
    # plain loop over energies, written independently of detect()
    out = np.zeros(L.shape[1:])
    for j, (e, phi) in enumerate(zip(spec.energies_kev, spec.fluence)):
        expo = np.zeros(L.shape[1:])
        for m in range(L.shape[0]):
            expo += mu[m, j] * L[m]
        out += phi * scale * e**k * np.exp(-expo)
    return out


def test_monochromatic_limit_is_beer_lambert():
    spec = Spectrum.monochromatic(60.0, fluence=5.0e3)
    mu = mass_attenuation(NAMES, [60.0])
    rng = np.random.default_rng(1)
    L = rng.uniform(0.0, 4.0, (4, 9, 7))
    for mode, k in (("energy_integrating", 1), ("photon_counting", 0)):
        I, I0 = detect(L, mu, spec, mode=mode, mas=2.0, sdd_mm=1200.0, pixel_area_mm2=0.25)
        expect_I0 = 5.0e3 * 2.0 * (1000.0 / 1200.0) ** 2 * 0.25 * 60.0**k
        assert I0 == pytest.approx(expect_I0, rel=1e-14)
        np.testing.assert_allclose(I, I0 * np.exp(-np.tensordot(mu[:, 0], L, axes=1)), rtol=1e-13)


def test_beam_hardening_water_effective_mu_falls_and_matches_direct_sum():
    spec = _poly_spectrum()
    mu = mass_attenuation(["water"], spec.energies_kev)
    t = np.array([0.5, 1, 2, 5, 10, 20, 30.0])  # cm of water = g/cm^2
    L = t.reshape(1, 1, -1)
    I, I0 = detect(L, mu, spec)
    mu_eff = -np.log(I[0] / I0) / t
    assert np.all(np.diff(mu_eff) < 0), mu_eff  # the beam hardens with depth
    # bounded by water's mu/rho at the spectrum's extreme energies
    assert mu[0].min() < mu_eff.min() and mu_eff.max() < mu[0].max()
    np.testing.assert_allclose(I, _loop_reference(L, mu, spec, 1, 1.0), rtol=1e-12)
    assert I0 == pytest.approx(float(np.sum(spec.fluence * spec.energies_kev)), rel=1e-13)


@pytest.mark.parametrize("mode, k", [("energy_integrating", 1), ("photon_counting", 0)])
def test_polychromatic_four_materials_numpy_torch_batched_and_chunked(mode, k):
    spec = _poly_spectrum()
    mu = mass_attenuation(NAMES, spec.energies_kev)
    rng = np.random.default_rng(2)
    L = rng.uniform(0.0, 3.0, (2, 4, 12, 10)) * np.array([0.001, 0.3, 1.0, 0.5])[None, :, None, None]
    scale = 3.0 * (1000.0 / 900.0) ** 2 * 0.5
    ref = np.stack([_loop_reference(L[v], mu, spec, k, scale) for v in range(2)])
    kw = dict(mode=mode, mas=3.0, sdd_mm=900.0, pixel_area_mm2=0.5)
    I, I0 = detect(L, mu, spec, **kw)
    assert I.shape == (2, 12, 10) and I.dtype == np.float64
    np.testing.assert_allclose(I, ref, rtol=1e-12)
    # a tiny chunk (one energy bin at a time) gives the same sums
    np.testing.assert_allclose(detect(L, mu, spec, chunk_mb=1e-6, **kw).signal, ref, rtol=1e-12)
    np.testing.assert_allclose(detect(L[0], mu, spec, **kw).signal, ref[0], rtol=1e-12)
    t64, f64 = detect(torch.tensor(L), mu, spec, **kw)
    assert t64.dtype == torch.float64 and f64 == pytest.approx(I0)
    np.testing.assert_allclose(t64.numpy(), ref, rtol=1e-12)
    t32 = detect(torch.tensor(L, dtype=torch.float32), mu, spec, **kw).signal
    assert t32.dtype == torch.float32
    np.testing.assert_allclose(t32.numpy(), ref, rtol=2e-5)


def test_log_image_and_looks():
    I0 = 1000.0
    I = np.array([[1000.0, 500.0, 10.0, 0.0, -3.0, np.nan]])
    p = log_image(I, I0)
    assert np.all(np.isfinite(p))
    np.testing.assert_allclose(p[0, :3], -np.log([1.0, 0.5, 0.01]), rtol=1e-14)
    assert p[0, 3] == p[0, 4] == pytest.approx(-math.log(1e-12))
    pt = log_image(torch.tensor(I), I0)
    np.testing.assert_allclose(pt.numpy(), p, rtol=1e-12)
    # radiograph: more attenuation is brighter; fluoroscopy: inverted, then the gamma
    sig = np.array([[900.0, 400.0, 50.0]])
    r = radiograph(sig, I0, window=(0.0, -math.log(0.05)))
    np.testing.assert_allclose(r, np.clip(-np.log(sig / I0) / -math.log(0.05), 0, 1), rtol=1e-12)
    assert r[0, 0] < r[0, 1] < r[0, 2] <= 1.0
    f = fluoroscopy(sig, I0, window=(0.0, -math.log(0.05)), gamma=0.5)
    np.testing.assert_allclose(f, (1.0 - r) ** 0.5, rtol=1e-12)


# Flat-field variance: the sample variance of n independent pixels has a relative standard error
# of about sqrt(2 / n) (plus a Poisson kurtosis term 1/(n*lam), negligible here); for 512 x 512
# pixels that is 0.28 %, so a 2 % tolerance is 7 standard errors: a wrong noise model fails it,
# sampling luck does not.
N_PIX = (512, 512)


@pytest.mark.parametrize("photons", [10.0, 100.0, 1000.0])
def test_flat_field_quantum_noise_variance_is_poisson(photons):
    spec = Spectrum.monochromatic(50.0, fluence=photons)  # photons per mm^2 per mAs at 1 m
    # photon counting: the signal is the expected count itself
    I, I0 = detect(np.zeros((1,) + N_PIX), np.ones((1, 1)), spec, mode="photon_counting")
    assert I0 == pytest.approx(photons)
    noisy = add_quantum_noise(I, seed=3)
    assert noisy.mean() == pytest.approx(photons, rel=0.01)
    assert noisy.var() == pytest.approx(photons, rel=0.02)
    # energy integrating: Poisson on photons_per_pixel, the signal scaled to its units
    Ie, I0e = detect(np.zeros((1,) + N_PIX), np.ones((1, 1)), spec)
    n0 = spec.photons_per_pixel()
    noisy_e = add_quantum_noise(Ie, seed=4, photons_per_pixel=n0, flat=I0e)
    assert noisy_e.var() == pytest.approx(I0e**2 / n0, rel=0.02)
    assert noisy_e.mean() == pytest.approx(I0e, rel=0.01)


def test_electronic_noise_variance_and_torch():
    flat = np.full(N_PIX, 40.0)
    noisy = add_electronic_noise(flat, 3.0, seed=5)
    assert noisy.var() == pytest.approx(9.0, rel=0.02)
    assert abs(noisy.mean() - 40.0) < 5 * 3.0 / 512
    nt = add_electronic_noise(torch.tensor(flat), 3.0, seed=5)
    assert float(nt.var()) == pytest.approx(9.0, rel=0.02)
    qt = add_quantum_noise(torch.full(N_PIX, 100.0, dtype=torch.float64), seed=5)
    assert float(qt.var()) == pytest.approx(100.0, rel=0.02)


def test_same_seed_same_image_other_seed_other_image():
    x = np.full((64, 64), 200.0)
    for fn in (lambda a, s: add_quantum_noise(a, seed=s), lambda a, s: add_electronic_noise(a, 2.0, seed=s)):
        np.testing.assert_array_equal(fn(x, 7), fn(x, 7))
        assert np.mean(fn(x, 7) != fn(x, 8)) > 0.5
        xt = torch.tensor(x)
        assert torch.equal(fn(xt, 7), fn(xt, 7))
        assert float((fn(xt, 7) != fn(xt, 8)).double().mean()) > 0.5
    # positional (signal, photons_per_pixel, seed) / (signal, sigma, seed) as in the interface
    np.testing.assert_array_equal(add_quantum_noise(x, None, 7), add_quantum_noise(x, seed=7))
    np.testing.assert_array_equal(add_electronic_noise(x, 2.0, 7), add_electronic_noise(x, 2.0, seed=7))
    # no global state: drawing elsewhere in between changes nothing
    a = add_quantum_noise(x, seed=9)
    np.random.seed(0), torch.manual_seed(0), np.random.rand(10)
    np.testing.assert_array_equal(a, add_quantum_noise(x, seed=9))


def test_gaussian_blur_mtf_equals_the_analytic_mtf():
    n, sigma = 128, 2.0
    img = np.zeros((n, n))
    img[n // 2, n // 2] = 1.0
    psf = detector_blur(img, sigma_px=sigma)
    assert psf.sum() == pytest.approx(1.0, abs=1e-12)
    mtf = np.abs(np.fft.fft2(psf))
    f = np.fft.fftfreq(n)
    analytic = np.exp(-2 * math.pi**2 * sigma**2 * (f[:, None] ** 2 + f[None, :] ** 2))
    np.testing.assert_allclose(mtf, analytic, atol=1e-7)
    np.testing.assert_allclose(gaussian_mtf(f, sigma), analytic[0], rtol=1e-14)
    # spatially it is the Gaussian filter of scipy.ndimage (a truncated sampled kernel)
    np.testing.assert_allclose(psf, ndimage.gaussian_filter(img, sigma, truncate=8.0), atol=2e-5)
    # a sampled MTF curve in cycles/mm at 0.5 mm pitch reproduces the Gaussian
    fq = np.linspace(0.0, 1.5, 3001)  # fine enough that linear interpolation of the curve is exact to 1e-7
    curve = gaussian_mtf(fq * 0.5, sigma)
    np.testing.assert_allclose(detector_blur(img, mtf=(fq, curve), pixel_pitch=0.5, pad_px=16), psf, atol=1e-6)
    # torch, and a flat field stays flat
    np.testing.assert_allclose(detector_blur(torch.tensor(img), sigma_px=sigma).numpy(), psf, atol=1e-12)
    np.testing.assert_allclose(detector_blur(np.full((30, 40), 7.0), sigma_px=3.0), 7.0, rtol=1e-12)


def test_scatter_keeps_the_spr_on_a_flat_field():
    flat = np.full((48, 64), 123.0)
    for spr in (0.0, 0.4, 2.5):
        tot = scatter(flat, spr=spr, kernel_sigma_mm=60.0, pixel_pitch=(0.8, 1.2))
        np.testing.assert_allclose((tot - flat) / flat, spr, rtol=1e-10, atol=1e-12)
    s = scatter(torch.tensor(flat), spr=0.4, kernel_sigma_mm=60.0, pixel_pitch_mm=1.0, return_scatter=True)
    np.testing.assert_allclose(s.numpy(), 0.4 * 123.0, rtol=1e-10)
    # a broad kernel smears: the scatter of a half-dark field is smooth and between the two levels
    half = np.ones((64, 64))
    half[:, 32:] = 0.01
    sc = scatter(half, spr=1.0, kernel_sigma_mm=20.0, pixel_pitch=1.0, return_scatter=True)
    assert 0.01 < sc.min() < sc.max() < 1.0 and np.abs(np.diff(sc, axis=1)).max() < 0.05


@pytest.mark.parametrize(
    "call, msg",
    [
        (lambda: detect(np.zeros((4, 2, 2)), np.ones((4, 1)), Spectrum.monochromatic(60), mas=-1), "mas must be >= 0"),
        (lambda: detect(np.zeros((4, 2, 2)), np.ones((4, 1)), Spectrum.monochromatic(60), mode="film"), "mode must be"),
        (lambda: detect(np.zeros((3, 2, 2)), np.ones((4, 1)), Spectrum.monochromatic(60)), "M = 4 materials"),
        (lambda: detect(np.zeros((4, 2, 2)), np.ones((4, 2)), Spectrum.monochromatic(60)), "mass_mu must be"),
        (lambda: detect(-np.ones((4, 2, 2)), np.ones((4, 1)), Spectrum.monochromatic(60)), "path_lengths must be"),
        (
            lambda: detect(np.zeros((4, 2, 2)), np.ones((4, 1)), Spectrum.monochromatic(60), sdd_mm=0),
            "sdd_mm must be > 0",
        ),
        (
            lambda: add_quantum_noise(np.ones(3), seed=1, photons_per_pixel=-5, flat=1.0),
            "photons_per_pixel must be >= 0",
        ),
        (lambda: add_quantum_noise(np.ones(3), seed=1, photons_per_pixel=5), "needs flat="),
        (lambda: add_quantum_noise(-np.ones(3), seed=1), "signal must be finite and >= 0"),
        (lambda: add_quantum_noise(np.ones(3), seed=-1), "seed must be an integer >= 0"),
        (lambda: add_quantum_noise(np.ones(3)), "seed is required"),
        (lambda: add_electronic_noise(np.ones(3), -1.0, seed=1), "sigma must be >= 0"),
        (lambda: detector_blur(np.ones((4, 4)), sigma_px=-1), "sigma_px must be >= 0"),
        (lambda: detector_blur(np.ones((4, 4))), "exactly one of"),
        (lambda: detector_blur(np.ones((4, 4)), mtf=([0, 1], [1, 2])), "values finite in"),
        (lambda: scatter(np.ones((4, 4)), spr=-0.1, kernel_sigma_mm=10, pixel_pitch=1), "spr must be"),
        (lambda: scatter(np.ones((4, 4)), spr=0.1, kernel_sigma_mm=0, pixel_pitch=1), "kernel_sigma_mm must be > 0"),
        (
            lambda: scatter(np.ones((4, 4)), spr=0.1, kernel_sigma_mm=5),
            "pixel_pitch (mm, one value or (row, column)) is required",
        ),
        (lambda: scatter(np.ones((4, 4)), spr=0.1, kernel_sigma_mm=5, pixel_pitch=1, pixel_pitch_mm=1), "not both"),
        (lambda: log_image(np.ones(2), 0.0), "I0 must be finite and > 0"),
    ],
)
def test_bad_parameters_are_rejected(call, msg):
    with pytest.raises(ValueError, match=re.escape(msg)):
        call()


def test_rebin_keeps_photons_and_energy_and_nearly_the_signal():
    spec = Spectrum(np.arange(15.25, 120.0, 0.5), np.linspace(1.0, 0.1, 210) * 1e3, kvp=120.0)
    coarse = spec.rebin(2.0)
    assert coarse.energies_kev.size == 53
    assert coarse.total_fluence() == pytest.approx(spec.total_fluence(), rel=1e-13)
    assert coarse.mean_energy() == pytest.approx(spec.mean_energy(), rel=1e-13)
    # through 0-30 cm of water the 2 keV groups change the signal by well under 0.5 %
    L = np.array([0.0, 2, 10, 30]).reshape(1, 1, 4)
    full = detect(L, mass_attenuation("water", spec.energies_kev), spec)
    reb = detect(L, mass_attenuation("water", coarse.energies_kev), coarse)
    assert reb.flat == pytest.approx(full.flat, rel=1e-13)
    np.testing.assert_allclose(reb.signal, full.signal, rtol=5e-3)
    assert not np.allclose(reb.signal[0, 1:], full.signal[0, 1:], rtol=1e-6)  # it is an approximation


def test_torch_detect_is_differentiable_in_the_path_lengths():
    spec = Spectrum(np.array([40.0, 60.0, 80.0]), np.array([1.0, 2.0, 1.0]), kvp=80.0)
    mu = mass_attenuation(["water", "bone"], spec.energies_kev)
    L = torch.rand(2, 3, 4, dtype=torch.float64, requires_grad=True)
    detect(L, mu, spec).signal.sum().backward()
    # dI/dL_m = -sum_E w(E) mu_m(E) exp(-sum_m' mu_m'(E) L_m'), written out with einsum
    w = spec.fluence * spec.energies_kev
    A = np.exp(-np.einsum("me,mhw->ehw", mu, L.detach().numpy()))
    np.testing.assert_allclose(L.grad.numpy(), -np.einsum("e,me,ehw->mhw", w, mu, A), rtol=1e-12)

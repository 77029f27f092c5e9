"""Metrics against analytic values and scikit-image; tables and panels on disk."""

import csv
import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from synxray.sr.evaluate import write_table
from synxray.sr.metrics import all_metrics, psnr, psnr_y, ssim, ssim_y, to_uint8
from synxray.sr.plot import magnitude_spectrum

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_psnr_of_constant_offset_is_analytic():
    hr = np.full((16, 16), 100, np.uint8)
    for d in (1, 5, 20):
        assert psnr(hr + np.uint8(d), hr) == pytest.approx(20 * math.log10(255 / d), abs=1e-9)
    assert psnr(hr, hr) == math.inf
    assert ssim(hr, hr) == pytest.approx(1.0)


def _ssim_uniform_numpy(x, y, win=7, L=255.0):
    """SSIM (Wang et al. 2004) re-stated with plain loops: win x win uniform windows fully inside
    the image, sample (N-1) covariances, C1 = (0.01 L)^2, C2 = (0.03 L)^2, mean over windows."""
    x, y = x.astype(np.float64), y.astype(np.float64)
    n, vals = win * win, []
    for i in range(x.shape[0] - win + 1):
        for j in range(x.shape[1] - win + 1):
            a, b = x[i : i + win, j : j + win].ravel(), y[i : i + win, j : j + win].ravel()
            ma, mb = a.mean(), b.mean()
            va, vb = ((a - ma) ** 2).sum() / (n - 1), ((b - mb) ** 2).sum() / (n - 1)
            cab = ((a - ma) * (b - mb)).sum() / (n - 1)
            c1, c2 = (0.01 * L) ** 2, (0.03 * L) ** 2
            vals.append((2 * ma * mb + c1) * (2 * cab + c2) / ((ma * ma + mb * mb + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def test_metrics_equal_independent_formulas_on_tensors():
    rng = np.random.default_rng(0)
    hr8 = rng.integers(0, 256, (24, 28), dtype=np.uint8)
    sr_f = np.clip(hr8 / 255.0 + rng.normal(0, 0.05, hr8.shape), -0.1, 1.1)
    sr8 = np.round(np.clip(sr_f, 0, 1) * 255).astype(np.uint8)  # independent quantisation
    mse = np.mean((sr8.astype(np.float64) - hr8) ** 2)
    t = torch.from_numpy(sr_f).float()[None]
    assert np.array_equal(to_uint8(t), sr8)
    assert psnr(t, hr8) == pytest.approx(10 * math.log10(255**2 / mse), rel=1e-4)
    assert ssim(t, hr8) == pytest.approx(_ssim_uniform_numpy(sr8, hr8), abs=1e-9)
    assert 0 < ssim(t, hr8) < 1


def test_ssim_of_constant_images_is_the_luminance_term():
    """Constant images a, b: the contrast-structure term is C2 / C2 = 1, so SSIM = (2ab + C1) / (a^2 + b^2 + C1)."""
    c1 = (0.01 * 255) ** 2
    for a, b in ((100, 120), (30, 200)):
        want = (2 * a * b + c1) / (a * a + b * b + c1)
        assert ssim(np.full((16, 16), a, np.uint8), np.full((16, 16), b, np.uint8)) == pytest.approx(want, rel=1e-12)


def test_y_channel_psnr_is_gray_psnr_plus_1_322_db():
    rng = np.random.default_rng(1)
    hr8 = rng.integers(0, 256, (20, 20), dtype=np.uint8)
    sr8 = np.clip(hr8.astype(int) + rng.integers(-9, 10, hr8.shape), 0, 255).astype(np.uint8)
    # official utils.calc_psnr on the replicated RGB, re-stated: weighted channel sum of the difference
    rgb_s, rgb_h = (np.repeat(x[..., None].astype(np.float64), 3, 2) for x in (sr8, hr8))
    diff = (rgb_s - rgb_h) / 255.0
    diff = diff[..., 0] * 65.738 / 256 + diff[..., 1] * 129.057 / 256 + diff[..., 2] * 25.064 / 256
    want = -10 * math.log10(np.mean(diff**2))
    assert psnr_y(sr8, hr8) == pytest.approx(want, rel=1e-12)
    assert psnr_y(sr8, hr8) - psnr(sr8, hr8) == pytest.approx(20 * math.log10(256 / 219.859), abs=1e-9)


def test_y_channel_ssim_equals_scikit_image_with_the_official_parameters():
    """skimage.metrics.structural_similarity with gaussian_weights=True, sigma=1.5 (an 11x11 window at its
    truncate=3.5), use_sample_covariance=False, data_range=255, on Y = 0.85882 g + 16: the official
    calc_ssim (cv2.filter2D with an 11x11 Gaussian, valid region), computed by other code."""
    rng = np.random.default_rng(2)
    hr8 = rng.integers(0, 256, (30, 26), dtype=np.uint8)
    sr8 = np.clip(hr8.astype(int) + rng.normal(0, 12, hr8.shape), 0, 255).astype(np.uint8)
    y = lambda g: g.astype(np.float64) * (65.738 + 129.057 + 25.064) / 256 + 16  # noqa: E731
    want = structural_similarity(
        y(hr8), y(sr8), gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=255
    )
    assert ssim_y(sr8, hr8) == pytest.approx(want, abs=1e-12)
    assert ssim_y(hr8, hr8) == pytest.approx(1.0)
    assert all_metrics(sr8, hr8)["ssim_y"] == ssim_y(sr8, hr8)


def test_metric_shape_mismatch_raises():
    with pytest.raises(ValueError, match="do not match"):
        psnr(np.zeros((4, 4), np.uint8), np.zeros((4, 5), np.uint8))


def test_magnitude_spectrum_of_cosine_has_two_peaks():
    x = np.arange(32)
    img = 127.5 + 100 * np.cos(2 * np.pi * 4 * x / 32)[None, :].repeat(32, 0)
    ms = magnitude_spectrum(img)
    peaks = set(zip(*np.nonzero(ms >= ms.max() - 60)))
    assert peaks == {(16, 16), (16, 12), (16, 20)}  # DC and +-4 cycles, centred


def test_write_table_markdown_and_csv(tmp_path):
    def res(p, n=3):
        per = [{"psnr": p + d, "ssim": 0.9, "psnr_y": p + d + 1.322, "ssim_y": 0.92} for d in (-0.5, 0.0, 0.5)][:n]
        return {"psnr": p, "ssim": 0.9, "psnr_y": p + 1.322, "ssim_y": 0.92, "n": n, "per_image": per}

    levels = {
        lv: {
            k: {"Bicubic": res(30.0 + i), "TTSR": res(31.5 + i + j)} for i, k in enumerate(("pil_bicubic", "cv_cubic"))
        }
        for j, lv in enumerate(("L1", "L2"))
    }
    md, cv = write_table({}, tmp_path, "t", "demo", levels=levels)
    text = md.read_text()
    assert "| Method | pil_bicubic | cv_cubic |" in text and "| TTSR | 31.500/0.9000 | 32.500/0.9000 |" in text
    assert "| TTSR | 32.822/0.9200 | 33.822/0.9200 |" in text  # the Y-channel table
    assert text.index("Reference level L1 (headline)") < text.index("Reference level L2")
    rows = list(csv.DictReader(open(cv)))
    assert len(rows) == 2 * 2 * 2 and {r["method"] for r in rows} == {"Bicubic", "TTSR"}
    assert {r["level"] for r in rows} == {"L1", "L2"}
    per = list(csv.DictReader(open(tmp_path / "t_per_image.csv")))
    assert len(per) == 2 * 2 * 2 * 3 and float(per[0]["psnr"]) == 29.5
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".part")]

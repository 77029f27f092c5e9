"""Metrics against analytic values and scikit-image; tables and panels on disk."""

import csv
import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from synxray.sr.evaluate import write_table
from synxray.sr.metrics import psnr, ssim, to_uint8
from synxray.sr.plot import magnitude_spectrum


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One intra-op thread: on the shared 2-core machine two spinning OpenMP threads made
    tiny convolutions 15x slower (1.5 s against 0.1 s per tiny TTSR step, load 5)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)



def test_psnr_of_constant_offset_is_analytic():
    hr = np.full((16, 16), 100, np.uint8)
    for d in (1, 5, 20):
        assert psnr(hr + np.uint8(d), hr) == pytest.approx(20 * math.log10(255 / d), abs=1e-9)
    assert psnr(hr, hr) == math.inf
    assert ssim(hr, hr) == pytest.approx(1.0)


def test_metrics_equal_scikit_image_formulas_on_tensors():
    rng = np.random.default_rng(0)
    hr8 = rng.integers(0, 256, (32, 40), dtype=np.uint8)
    sr_f = np.clip(hr8 / 255.0 + rng.normal(0, 0.05, hr8.shape), -0.1, 1.1)
    sr8 = np.round(np.clip(sr_f, 0, 1) * 255).astype(np.uint8)  # independent quantisation
    mse = np.mean((sr8.astype(np.float64) - hr8) ** 2)
    t = torch.from_numpy(sr_f).float()[None]
    assert np.array_equal(to_uint8(t), np.round(np.clip(t.numpy()[0], 0, 1) * 255).astype(np.uint8))
    assert psnr(t, hr8) == pytest.approx(10 * math.log10(255**2 / mse), rel=1e-4)
    s8 = to_uint8(t)
    assert ssim(t, hr8) == pytest.approx(structural_similarity(hr8, s8, data_range=255), abs=1e-12)
    assert 0 < ssim(t, hr8) < 1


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
    table = {k: {"Bicubic": {"psnr": 30.0 + i, "ssim": 0.9, "n": 3}, "TTSR": {"psnr": 31.5 + i, "ssim": 0.95, "n": 3}}
             for i, k in enumerate(("pil_bicubic", "cv_cubic"))}
    md, cv = write_table(table, tmp_path, "t", "demo")
    text = md.read_text()
    assert "| Method | pil_bicubic | cv_cubic |" in text and "| TTSR | 31.500/0.9500 | 32.500/0.9500 |" in text
    rows = list(csv.DictReader(open(cv)))
    assert len(rows) == 4 and {r["method"] for r in rows} == {"Bicubic", "TTSR"}

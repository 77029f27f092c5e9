"""Image quality metrics: SPEC's gray PSNR/SSIM and the official TTSR code's Y-channel metric.

- :func:`psnr`, :func:`ssim`: the gray channel, data range 255 (thesis 2.11, SPEC 7), via
  scikit-image (SSIM with its defaults: 7x7 uniform window, sample covariance).
- :func:`psnr_y`, :func:`ssim_y`: what researchmm/TTSR's ``utils.calc_psnr_and_ssim`` reports,
  so tables compare with published TTSR numbers.  A gray image replicated to RGB has BT.601
  luma ``Y = (65.738 R + 129.057 G + 25.064 B) / 256 + 16 = 0.85882 g + 16``; the PSNR of Y
  (peak 255, no border crop) is therefore ``20 log10(256 / 219.859) = +1.322 dB`` above the
  gray PSNR.  SSIM on Y uses an 11x11 Gaussian window (sigma 1.5, weights normalised to 1),
  population statistics, ``C1 = (0.01 * 255)^2``, ``C2 = (0.03 * 255)^2`` and the mean over the
  valid region (5 pixels cropped on each side), as the MATLAB ``ssim_index`` it copies.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["to_uint8", "psnr", "ssim", "psnr_ssim", "gray_to_y", "psnr_y", "ssim_y", "all_metrics", "METRICS"]

#: Column names of :func:`all_metrics`, in order.
METRICS = ("psnr", "ssim", "psnr_y", "ssim_y")

_Y = (65.738 + 129.057 + 25.064) / 256.0  # luma gain of a gray pixel replicated to R = G = B


def to_uint8(x) -> np.ndarray:
    """A [0, 1] gray image (tensor (1, H, W) / (H, W), or array) -> uint8 (H, W), rounded."""
    if isinstance(x, torch.Tensor):
        x = x.detach().float().cpu().numpy()
    x = np.asarray(x)
    if x.ndim == 3 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 2:
        raise ValueError(f"expected a gray image (H, W) or (1, H, W), got shape {x.shape}")
    if x.dtype == np.uint8:
        return x
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def psnr(sr, hr) -> float:
    """PSNR in dB of 8-bit gray ``sr`` against ``hr`` (``skimage.metrics.peak_signal_noise_ratio``, range 255)."""
    from skimage.metrics import peak_signal_noise_ratio

    sr8, hr8 = to_uint8(sr), to_uint8(hr)
    if sr8.shape != hr8.shape:
        raise ValueError(f"sr and hr shapes do not match ({sr8.shape} vs {hr8.shape})")
    if np.array_equal(sr8, hr8):
        return float("inf")
    return float(peak_signal_noise_ratio(hr8, sr8, data_range=255))


def ssim(sr, hr) -> float:
    """SSIM of 8-bit gray ``sr`` against ``hr`` (``skimage.metrics.structural_similarity``, range 255)."""
    from skimage.metrics import structural_similarity

    sr8, hr8 = to_uint8(sr), to_uint8(hr)
    if sr8.shape != hr8.shape:
        raise ValueError(f"sr and hr shapes do not match ({sr8.shape} vs {hr8.shape})")
    return float(structural_similarity(hr8, sr8, data_range=255))


def psnr_ssim(sr, hr) -> tuple[float, float]:
    """``(psnr, ssim)`` on the gray channel."""
    return psnr(sr, hr), ssim(sr, hr)


def gray_to_y(img8: np.ndarray) -> np.ndarray:
    """BT.601 luma (float64) of a uint8 gray image replicated to RGB: ``0.85882 g + 16``."""
    return np.asarray(img8, np.float64) * _Y + 16.0


def _pair8(sr, hr):
    sr8, hr8 = to_uint8(sr), to_uint8(hr)
    if sr8.shape != hr8.shape:
        raise ValueError(f"sr and hr shapes do not match ({sr8.shape} vs {hr8.shape})")
    return sr8, hr8


def psnr_y(sr, hr) -> float:
    """PSNR (dB) of the Y channel of the replicated RGB, peak 255 (official TTSR ``calc_psnr``)."""
    sr8, hr8 = _pair8(sr, hr)
    mse = np.mean((gray_to_y(sr8) - gray_to_y(hr8)) ** 2)
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def _gauss_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    g = np.exp(-(x**2) / (2.0 * sigma**2))
    return g / g.sum()


def _filter_valid(img: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Separable correlation with the 1-D window ``g``, valid region only."""
    from numpy.lib.stride_tricks import sliding_window_view

    rows = sliding_window_view(img, g.size, axis=0) @ g
    return sliding_window_view(rows, g.size, axis=1) @ g


def ssim_y(sr, hr) -> float:
    """SSIM of the Y channel, 11x11 Gaussian window (sigma 1.5), valid region (official TTSR ``calc_ssim``)."""
    sr8, hr8 = _pair8(sr, hr)
    if min(sr8.shape) < 11:
        raise ValueError(f"ssim_y needs images of at least 11x11, got {sr8.shape}")
    a, b = gray_to_y(sr8), gray_to_y(hr8)
    g = _gauss_window()
    mu_a, mu_b = _filter_valid(a, g), _filter_valid(b, g)
    saa = _filter_valid(a * a, g) - mu_a**2
    sbb = _filter_valid(b * b, g) - mu_b**2
    sab = _filter_valid(a * b, g) - mu_a * mu_b
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    m = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))
    return float(m.mean())


def all_metrics(sr, hr) -> dict:
    """``{"psnr", "ssim", "psnr_y", "ssim_y"}`` of one SR image against its HR."""
    sr8, hr8 = _pair8(sr, hr)
    return {"psnr": psnr(sr8, hr8), "ssim": ssim(sr8, hr8), "psnr_y": psnr_y(sr8, hr8), "ssim_y": ssim_y(sr8, hr8)}

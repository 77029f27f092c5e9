"""PSNR and SSIM on the gray channel, data range 255 (thesis 2.11), via scikit-image."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["to_uint8", "psnr", "ssim", "psnr_ssim"]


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
    return psnr(sr, hr), ssim(sr, hr)

"""Degradation kernels for super-resolution LR images (SPEC 6), chosen by name.

One module used everywhere (datasets, training on the fly, evaluation), so a
kernel name in a manifest or a results table means exactly one operation.

======================  =================================================
name                    operation (x ``scale`` down, sizes floor-divided)
======================  =================================================
``pil_bicubic``         ``PIL.Image.resize(..., Image.BICUBIC)``
``pil_bilinear``        ``PIL.Image.resize(..., Image.BILINEAR)``
``pil_nearest``         ``PIL.Image.resize(..., Image.NEAREST)``
``cv_cubic``            ``cv2.resize(..., interpolation=cv2.INTER_CUBIC)``
``cv_linear``           ``cv2.resize(..., interpolation=cv2.INTER_LINEAR)``
======================  =================================================

DMK trains on the three PIL kernels; the OpenCV ones stay unseen (thesis 6.4).
Images are 2-D ``uint8`` arrays (gray) in and out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KERNELS", "TRAINING_KERNELS", "UNSEEN_KERNELS", "downscale", "resize"]

KERNELS = ("pil_bicubic", "pil_bilinear", "pil_nearest", "cv_cubic", "cv_linear")
TRAINING_KERNELS = ("pil_bicubic", "pil_bilinear", "pil_nearest")
UNSEEN_KERNELS = ("cv_cubic", "cv_linear")


def _check(img: np.ndarray, kernel: str) -> np.ndarray:
    if kernel not in KERNELS:
        raise ValueError(f"unknown degradation kernel {kernel!r}; choose one of {', '.join(KERNELS)}")
    img = np.asarray(img)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"degradation expects a 2-D uint8 gray image, got shape {img.shape} dtype {img.dtype}")
    return img


def resize(img: np.ndarray, size: tuple[int, int], kernel: str = "pil_bicubic") -> np.ndarray:
    """Resize a gray ``uint8`` image to ``size = (height, width)`` with a named kernel."""
    img = _check(img, kernel)
    h, w = int(size[0]), int(size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"resize target must be positive, got {size!r}")
    if kernel.startswith("pil_"):
        from PIL import Image

        mode = {"pil_bicubic": Image.BICUBIC, "pil_bilinear": Image.BILINEAR, "pil_nearest": Image.NEAREST}[kernel]
        return np.asarray(Image.fromarray(img).resize((w, h), mode))
    import cv2

    interp = {"cv_cubic": cv2.INTER_CUBIC, "cv_linear": cv2.INTER_LINEAR}[kernel]
    return cv2.resize(img, (w, h), interpolation=interp)


def downscale(img: np.ndarray, kernel: str = "pil_bicubic", scale: int = 4) -> np.ndarray:
    """LR image: ``img`` reduced ``scale`` times with a named kernel (sizes floor-divided)."""
    img = _check(img, kernel)
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    h, w = img.shape
    if h < scale or w < scale:
        raise ValueError(f"image {img.shape} is smaller than the scale {scale}")
    return resize(img, (h // scale, w // scale), kernel)

"""The CT as every C-arm model reads it: HU, mu (``mu_water * (1 + HU/1000)``, clipped at 0), gray, spacing, and the body mask."""

from __future__ import annotations

import numpy as np

from synxray.ct.volume import as_gray, check_volume_shape, hu_to_gray

__all__ = ["body_mask", "MU_WATER"]
#: Linear attenuation of water at about 70 keV (1/mm), SPEC 5.
MU_WATER = 0.02


def _spacing(spacing, volume) -> tuple[float, float, float]:
    """mm per voxel along axes 0, 1, 2: the argument, else the Volume's, else 1 mm."""
    from synxray.ct.load import _check_spacing

    if spacing is None:
        spacing = getattr(volume, "spacing", None)
    return (1.0, 1.0, 1.0) if spacing is None else _check_spacing(spacing)


def _mu_of_hu(hu: np.ndarray, mu_water: float) -> np.ndarray:
    """mu (1/mm) float32 from HU float32: ``max(mu_water * (1 + HU/1000), 0)``, in place on one new array.

    The same float32 operations in the same order as the expression (bit for bit), without its three
    full-size temporaries (a 512^3 CT: 0.2 s against 1 s, most of it first-touch page faults).
    """
    mu = hu / np.float32(1000.0)
    mu += np.float32(1.0)
    mu *= np.float32(mu_water)
    np.maximum(mu, np.float32(0.0), out=mu)
    return mu


def _hu_of(volume) -> np.ndarray:
    """HU float32 [n, h, w] from a Volume (its ``hu``, else its gray), a float HU array, or a gray uint8 array."""
    if hasattr(volume, "gray"):
        hu = getattr(volume, "hu", None)
        if hu is None:
            volume = volume.gray
        else:
            volume = hu
    if type(volume).__module__.startswith("torch"):
        volume = volume.detach().cpu().numpy()
    arr = np.asarray(volume)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"volume dtype {arr.dtype} is not supported; pass HU as float or gray as uint8")
    check_volume_shape(arr)
    if arr.dtype == np.uint8:
        # gray to HU by the inverse of the thesis window (SPEC 1)
        return arr.astype(np.float32) * np.float32(2000.0 / 255.0) - np.float32(1000.0)
    if not np.isfinite(arr).all():
        raise ValueError("HU volume holds NaN/inf values; replace them before rendering")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _gray_of(volume) -> np.ndarray:
    if hasattr(volume, "gray"):
        return as_gray(volume.gray)
    arr = volume.detach().cpu().numpy() if type(volume).__module__.startswith("torch") else np.asarray(volume)
    if (
        np.issubdtype(arr.dtype, np.floating)
        and arr.ndim == 3
        and arr.size
        and np.isfinite(arr).all()
        and (arr.min() < 0 or arr.max() > 255)
    ):
        return hu_to_gray(arr)  # a float array outside 0..255 is HU
    return as_gray(arr)


def _largest_component(mask: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    labels, count = ndimage.label(mask)
    if count <= 1:
        return mask
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


def body_mask(hu: np.ndarray, air_hu: float) -> np.ndarray:
    """The body: the largest 6-connected component of ``hu >= air_hu``, bool of ``hu``'s shape.

    An approximation: it removes the couch, the padding outside the scan
    circle and air noise wherever they do not touch the body, and also any
    tissue not connected to the largest part (an arm apart from the trunk);
    air inside the body (lungs, bowel) stays, as it is enclosed.
    """
    return _largest_component(np.asarray(hu) >= np.float32(air_hu))


def _crop_box(nonzero: np.ndarray):
    """``(offset, slices)`` of the smallest box holding every True voxel (a 1-voxel box at 0 if none)."""
    idx = []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        anyv = nonzero.any(axis=other)
        nz = np.flatnonzero(anyv)
        idx.append((int(nz[0]), int(nz[-1]) + 1) if nz.size else (0, 1))
    return tuple(lo for lo, _ in idx), tuple(slice(lo, hi) for lo, hi in idx)

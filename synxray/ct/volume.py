"""Gray volumes: validation and conversion to the ``uint8 [n, h, w]`` the projector reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["as_gray", "Volume"]

#: Voxel count limit of the int32 indexing in the kernels.
MAX_VOXELS = 2**31 - 1


def check_volume_shape(arr: np.ndarray) -> None:
    """Refuse an array that is not a non-empty 3-D volume ``[n, h, w]`` the kernels can index (int32)."""
    if arr.ndim != 3:
        raise ValueError(f"volume must be 3-D [n, h, w] (slice, row, column), got {arr.ndim}-D shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"volume is empty (shape {arr.shape}); every axis needs at least one voxel")
    if arr.size > MAX_VOXELS:
        raise ValueError(
            f"volume has {arr.size} voxels, more than the {MAX_VOXELS} the kernels index; crop or downsample it"
        )


def as_gray(volume) -> np.ndarray:
    """Return ``volume`` as a C-contiguous ``uint8`` array ``[n, h, w]``.

    Parameters
    ----------
    volume : array_like, shape (n, h, w)
        Gray values 0..255, axis 0 = slice, 1 = row, 2 = column.  ``uint8`` is
        used as it is; other integer and float arrays must be finite and within
        0..255 (floats are rounded half to even).  A ``torch.Tensor`` or an
        object with a ``gray`` attribute (``synxray.Volume``) is accepted.

    Raises
    ------
    TypeError
        For bool, complex, object or other non-numeric dtypes.
    ValueError
        For a wrong number of dimensions, an empty volume, NaN/inf, values
        outside 0..255, or more voxels than the kernels index.
    """
    if hasattr(volume, "gray"):
        volume = volume.gray
    if type(volume).__module__.startswith("torch"):
        volume = volume.detach().cpu().numpy()
    arr = np.asarray(volume)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(
            f"volume dtype {arr.dtype} is not supported; pass uint8 gray values "
            "(or integers/floats in 0..255, e.g. from synxray.ct.volume.hu_to_gray)"
        )
    check_volume_shape(arr)
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"volume holds {bad} NaN/inf values; replace them (e.g. np.nan_to_num) before rendering")
    lo, hi = arr.min(), arr.max()
    if lo < 0 or hi > 255:
        raise ValueError(
            f"volume values span {lo}..{hi}, outside the gray range 0..255; "
            "window CT numbers first (synxray.ct.volume.hu_to_gray) or pass uint8"
        )
    if np.issubdtype(arr.dtype, np.floating):
        arr = np.rint(arr)
    return np.ascontiguousarray(arr.astype(np.uint8))


def hu_to_gray(hu, window=(-1000.0, 1000.0)) -> np.ndarray:
    """Window Hounsfield units linearly to gray ``uint8`` (SPEC 1).

    ``g = clip(round((HU - lo) * 255 / (hi - lo)), 0, 255)``; the thesis window
    ``(-1000, 1000)`` maps air to 0 and dense bone to 255.  Rounding is half
    to even (``numpy.rint``).
    """
    lo, hi = (float(v) for v in window)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise ValueError(f"window must be (low, high) HU with high > low, got {window!r}")
    hu = np.asarray(hu, dtype=np.float64)
    if not np.isfinite(hu).all():
        raise ValueError("HU volume holds NaN/inf values; replace them before windowing")
    return np.clip(np.rint((hu - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


@dataclass
class Volume:
    """A CT volume ready for the projector.

    Attributes
    ----------
    gray : numpy.ndarray, uint8, shape (n, h, w)
        Windowed gray values, axes (slice, row, column) = the projector's
        (z, x, y); rays run along axis 0 at angles (0, 0).
    hu : numpy.ndarray, float32, shape (n, h, w), or None
        Hounsfield units on the same grid (None for gray-only inputs).
    spacing : (float, float, float)
        Voxel spacing in millimetres along axes 0, 1, 2.
    meta : dict
        Where the volume came from and how it was processed: ``format``,
        ``path``, ``view``, ``axes`` (the patient direction each axis points
        to, e.g. ``("A", "I", "L")``, or None), ``window``, ``resample``,
        ``native_shape``/``native_spacing`` (the file's own slice-axis-first
        grid), and format-specific keys (DICOM ``series_uid``, ``modality``,
        ``sorted_by``, ``slice_positions_mm``; NIfTI ``affine``).

    The projector accepts a ``Volume`` wherever it takes a gray array.
    """

    gray: np.ndarray
    hu: np.ndarray | None
    spacing: tuple[float, float, float]
    meta: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(n, h, w)`` voxels."""
        return tuple(self.gray.shape)

    @property
    def axes(self):
        """Patient direction letters of axes 0, 1, 2 (None when unknown)."""
        return self.meta.get("axes")

    def __repr__(self) -> str:
        sp = "x".join(f"{s:.4g}" for s in self.spacing)
        return (
            f"Volume(shape={self.shape}, spacing={sp} mm, axes={self.axes}, "
            f"hu={'yes' if self.hu is not None else 'no'}, format={self.meta.get('format')!r})"
        )

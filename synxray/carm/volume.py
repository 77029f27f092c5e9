"""A CT prepared once for the C-arm: its input kind, spacing, HU / gray / mu views, masks, crops and levels.

:class:`PreparedVolume` is made once from what the user passes (a
:class:`synxray.ct.volume.Volume`, an HU array or a gray array) and every
model and backend reads it; nothing else reads the raw input.  What a model
needs is a :class:`Field`: the voxels that model splats or integrates (gray
``uint8`` through the LUT's weights for ``lut``, mu ``float32`` for
``attenuation``, HU for ``physics``), with the air cut and body mask applied,
its crop box, per-line extents and the level pyramid, each made on first use
and kept.  Device copies are made once per (backend, device).

Axes (slice, row, column) = (0, 1, 2); spacing in mm; mu in 1/mm.
"""

from __future__ import annotations

import itertools

import numpy as np

from synxray._shared.checks import check_number
from synxray.carm import levels as _lv
from synxray.ct.volume import as_gray, check_volume_shape, hu_to_gray

__all__ = ["PreparedVolume", "Field", "LevelData", "body_mask", "MU_WATER", "INPUT_KINDS", "DEFAULT_WINDOW"]
#: Linear attenuation of water at about 70 keV (1/mm), SPEC 5.
MU_WATER = 0.02
#: Accepted values of ``kind``: what the array holds (a Volume carries both).
INPUT_KINDS = ("hu", "gray")
#: The thesis window (SPEC 1): the gray of a plain array, and of a Volume that does not state its own.
DEFAULT_WINDOW = (-1000.0, 1000.0)
_TOKENS = itertools.count()


def check_spacing(spacing, volume=None) -> tuple[float, float, float]:
    """mm per voxel along axes 0, 1, 2: the argument, else the Volume's, else 1 mm."""
    from synxray.ct.load import _check_spacing

    if spacing is None:
        spacing = getattr(volume, "spacing", None)
    return (1.0, 1.0, 1.0) if spacing is None else _check_spacing(spacing)


def mu_of_hu(hu: np.ndarray, mu_water: float) -> np.ndarray:
    """mu (1/mm) float32 from HU float32: ``max(mu_water * (1 + HU/1000), 0)``, on one new array.

    The same float32 operations in the same order as the expression (bit for bit), in place: no full-size
    temporaries.
    """
    mu = hu / np.float32(1000.0)
    mu += np.float32(1.0)
    mu *= np.float32(mu_water)
    np.maximum(mu, np.float32(0.0), out=mu)
    return mu


def check_mu_water(mu_water) -> float:
    """The attenuation of water, 1/mm: a finite positive number."""
    return check_number(mu_water, "mu_water must be a finite positive number (1/mm)", positive=True)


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


def crop_box(nonzero: np.ndarray):
    """``(offset, slices)`` of the smallest box holding every True voxel (a 1-voxel box at 0 if none)."""
    idx = []
    for ax in range(3):
        other = tuple(a for a in range(3) if a != ax)
        nz = np.flatnonzero(nonzero.any(axis=other))
        idx.append((int(nz[0]), int(nz[-1]) + 1) if nz.size else (0, 1))
    return tuple(lo for lo, _ in idx), tuple(slice(lo, hi) for lo, hi in idx)


def _numeric(arr: np.ndarray) -> np.ndarray:
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise TypeError(f"volume dtype {arr.dtype} is not supported; pass HU as float or gray as uint8")
    check_volume_shape(arr)
    return arr


class PreparedVolume:
    """A CT volume prepared once for any number of C-arm projectors, models and devices.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        A :class:`synxray.ct.volume.Volume` (its ``hu`` and ``gray``, its
        window and spacing), or an array (numpy or torch), axes (slice, row,
        column).
    kind : {"hu", "gray"}, optional
        What an array holds.  Default by dtype only, never by value range:
        ``uint8`` is gray (the thesis window, SPEC 1), every other numeric
        dtype is HU.  Pass ``kind="gray"`` for gray values in another dtype
        (integers or floats within 0..255).  Not used with a Volume.
    spacing : (float, float, float), optional
        mm per voxel along axes 0, 1, 2; default the Volume's, else 1 mm.

    Notes
    -----
    Memory: the views are made on first use and kept.  ``hu`` is float32 (4
    bytes a voxel; the input itself when it is already C-contiguous float32),
    ``gray`` uint8 (1 byte), each :class:`Field` one masked copy of its data
    (1 or 4 bytes a voxel) plus its crop, and its levels about 1/7 of that.
    :meth:`nbytes` says what is held.
    """

    def __init__(self, volume, *, kind=None, spacing=None):
        if isinstance(volume, PreparedVolume):
            raise TypeError("volume is already a PreparedVolume; pass it as it is")
        self.spacing = check_spacing(spacing, volume)
        self._hu = self._gray = None
        self._src_hu = self._src_gray = None
        if hasattr(volume, "gray"):  # a synxray Volume
            if kind is not None:
                raise ValueError("kind applies to arrays; a Volume states its own HU and gray")
            self.kind = "volume"
            self._src_gray = volume.gray
            self._src_hu = getattr(volume, "hu", None)
            meta = getattr(volume, "meta", None) or {}
            self.window = tuple(float(v) for v in meta.get("window") or DEFAULT_WINDOW)
            shape = np.shape(volume.gray)
        else:
            if type(volume).__module__.startswith("torch"):
                volume = volume.detach().cpu().numpy()
            arr = _numeric(np.asarray(volume))
            if kind is None:
                kind = "gray" if arr.dtype == np.uint8 else "hu"
            if not isinstance(kind, str) or kind not in INPUT_KINDS:
                raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(INPUT_KINDS)}")
            self.kind = kind
            self.window = DEFAULT_WINDOW
            if kind == "gray":
                self._src_gray = arr
            else:
                self._src_hu = arr
            shape = arr.shape
        self.shape = tuple(int(v) for v in shape)
        self._fields = {}
        self._masks = {}

    # -- views of the input ---------------------------------------------------
    @property
    def hu(self) -> np.ndarray:
        """HU float32 (n, h, w), made on first use: the input's HU, or its gray through the inverse thesis window."""
        if self._hu is None:
            if self._src_hu is None:
                gray = as_gray(self._src_gray)
                self._hu = gray.astype(np.float32) * np.float32(2000.0 / 255.0) - np.float32(1000.0)
            else:
                arr = _numeric(np.asarray(self._src_hu))
                if not np.isfinite(arr).all():
                    raise ValueError("HU volume holds NaN/inf values; replace them before rendering")
                self._hu = np.ascontiguousarray(arr, dtype=np.float32)
        return self._hu

    @property
    def gray(self) -> np.ndarray:
        """Gray uint8 (n, h, w), made on first use: the input's gray, or its HU through the thesis window."""
        if self._gray is None:
            if self._src_gray is not None:
                self._gray = as_gray(self._src_gray)
            else:
                self._gray = hu_to_gray(np.asarray(self._src_hu))
        return self._gray

    def keep(self, air_hu, body: bool, space: str):
        """The voxels a model keeps (bool (n, h, w)) under ``air_hu`` and ``body``, or None (all of them).

        ``space="gray"``: the threshold in gray values through this volume's
        window (the gray the ``lut`` model reads); ``"hu"``: in HU.  With
        ``body`` the largest connected component of ``hu >= air_hu``.
        """
        if air_hu is None:
            return None
        key = (float(air_hu), bool(body), space if not body else "hu")
        if key not in self._masks:
            if body:
                m = body_mask(self.hu, air_hu)
            elif space == "gray":
                m = self.gray >= hu_to_gray(np.float32(air_hu), self.window)
            else:
                m = self.hu >= np.float32(air_hu)
            self._masks[key] = m
        return self._masks[key]

    def field(self, model: str, *, air_hu=None, body=False, mu_water=MU_WATER, lut=None) -> Field:
        """The :class:`Field` a model reads (made once per model, air cut, body mask, water and LUT)."""
        wtab = None if lut is None or model != "lut" else np.asarray(lut.weights())
        key = (
            model,
            air_hu,
            body,
            mu_water if model == "attenuation" else None,
            None if wtab is None else wtab.tobytes(),
        )
        f = self._fields.get(key)
        if f is None:
            if model == "lut":
                data = self.gray
                keep = self.keep(air_hu, body, "gray")
                if keep is not None:
                    data = np.where(keep, data, np.uint8(0))  # w(0) = 0: no weight, still counted in D
                nonzero = (wtab != 0)[data]
            elif model == "attenuation":
                data = mu_of_hu(self.hu, mu_water)
                keep = self.keep(air_hu, body, "hu")
                if keep is not None:
                    data = np.where(keep, data, np.float32(0.0))
                data = np.ascontiguousarray(data, dtype=np.float32)
                nonzero = None
            else:
                data, nonzero = self.hu, None
            f = Field(self, model, data, nonzero, wtab)
            self._fields[key] = f
        return f

    def nbytes(self) -> int:
        """Bytes of host memory this object holds (views, masks, fields and their levels)."""
        seen, total = set(), 0
        arrays = [self._hu, self._gray, *self._masks.values()]
        for f in self._fields.values():
            arrays += f.arrays()
        for a in arrays:
            if isinstance(a, np.ndarray) and id(a) not in seen:
                seen.add(id(a))
                total += a.nbytes
        return total


class LevelData:
    """One level of a :class:`Field`'s pyramid on the host.

    Attributes
    ----------
    level : int
        0 = native.
    shape, spacing : tuple
        Cells per axis and mm per cell.
    data : numpy.ndarray
        The whole level (rays, physics: the mean per cell; splat levels: the
        cells of the crop region, see ``lo``).
    lo : list of int or None
        Splat levels: the cell of ``data[0, 0, 0]`` in the level's grid.
    offset, crop_shape, crop, extents
        Splat levels: the box of the cells that add anything, its data
        (C-contiguous) and per-line extents (:func:`synxray.carm.splat.line_extents`).
    counts : numpy.ndarray or None
        ``lut`` levels >= 1: fine voxels per cell over the whole box (float32).
    """

    def __init__(self, level, shape, spacing, data, lo=None):
        self.level, self.shape, self.spacing, self.data, self.lo = level, shape, spacing, data, lo
        self.offset = self.crop_shape = self.crop = self.extents = self.counts = None


class Field:
    """The voxels one model reads, with their crop, extents and levels (made by :meth:`PreparedVolume.field`).

    Attributes
    ----------
    model : str
    data : numpy.ndarray (n, h, w)
        ``lut``: gray uint8 (air cut to 0); ``attenuation``: mu float32 1/mm
        (air cut to 0); ``physics``: HU float32.
    weights : numpy.ndarray or None
        ``lut``: the LUT's weight table ``w(g)`` (256,), as :meth:`synxray.parallel.lut.LUT.weights` gives it.
    token : int
        Unique per field in the process (cache keys of what depends on its content).
    """

    def __init__(self, prepared, model, data, nonzero, weights):
        self.model, self.data, self.weights = model, data, weights
        self.shape, self.spacing = prepared.shape, prepared.spacing
        self.token = next(_TOKENS)
        self._nonzero = nonzero
        self._levels = {}
        self._full = {}
        self._devices = {}
        self._level0 = None
        self.voxels_kept = None if nonzero is None else int(np.count_nonzero(nonzero))

    def kept(self) -> int:
        """Voxels that add anything (non-zero weight or mu), counted once."""
        if self.voxels_kept is None:
            self.voxels_kept = int(np.count_nonzero(self.data))
        return self.voxels_kept

    def level0(self) -> LevelData:
        """Level 0 for the splat: the native crop box of the voxels that add anything, and its extents."""
        if self._level0 is None:
            from synxray.carm.splat import line_extents

            nonzero = self.data != 0 if self._nonzero is None else self._nonzero
            if self.voxels_kept is None:
                self.voxels_kept = int(np.count_nonzero(nonzero))
            st = LevelData(0, self.shape, self.spacing, self.data)
            off, box = crop_box(nonzero)
            st.offset, st.crop = off, np.ascontiguousarray(self.data[box])
            st.crop_shape = tuple(int(v) for v in st.crop.shape)
            st.extents = line_extents(nonzero[box])
            self._nonzero = None  # a bool volume: not kept once the crop and extents are made
            self._level0 = st
        return self._level0

    def level(self, L: int) -> LevelData:
        """Splat level ``L >= 0``: the crop region reduced ``L`` times (sums for ``lut``, means otherwise)."""
        if L == 0:
            return self.level0()
        st = self._levels.get(L)
        if st is None:
            prev = self.level(L - 1)
            if L == 1:
                reg, lo = self._region()
                data = _lv.reduce_sum_count(reg, wtab=self.weights)[0] if self.model == "lut" else _lv.reduce_mean(reg)
            else:
                lo = prev.lo
                data = _lv.reduce_sum_count(prev.data)[0] if self.model == "lut" else _lv.reduce_mean(prev.data)
            st = LevelData(
                L, _lv.level_shape(self.shape, L), _lv.level_spacing(self.spacing, L), data, [v // 2 for v in lo]
            )
            self._crop_level(st)
            self._levels[L] = st
        return st

    def _region(self):
        """Level 0 as an array aligned to ``2**max_level`` cells: the crop with the zeros the alignment needs."""
        st = self.level0()
        A = 2 ** _lv.max_level(self.shape)
        lo = [(o // A) * A for o in st.offset]
        hi = [min(-(-(o + c) // A) * A, n) for o, c, n in zip(st.offset, st.crop_shape, self.shape)]
        reg = np.zeros([h - lo_ for lo_, h in zip(lo, hi)], dtype=st.crop.dtype)
        reg[tuple(slice(o - lo_, o - lo_ + c) for o, lo_, c in zip(st.offset, lo, st.crop_shape))] = st.crop
        return reg, lo

    def _crop_level(self, st: LevelData) -> None:
        from synxray.carm.splat import line_extents

        L, data, lo = st.level, st.data, st.lo
        if self.model == "attenuation":
            # a padded cell (odd axis) holds the mean of the fine voxels it has: its mass is that mean times the
            # part of the cell inside the native box (the lut sums need nothing: they hold what exists)
            fr = [
                np.clip(n - 2**L * (a + np.arange(m)), 0, 2**L).astype(np.float32) / 2**L
                for n, a, m in zip(self.shape, lo, data.shape)
            ]
            data = data * (fr[0][:, None, None] * fr[1][None, :, None] * fr[2][None, None, :])
        nonzero = data != 0
        off, box = crop_box(nonzero)
        st.crop = np.ascontiguousarray(data[box], dtype=np.float32)
        st.offset = tuple(int(a + b) for a, b in zip(lo, off))
        st.crop_shape = tuple(int(v) for v in st.crop.shape)
        st.extents = line_extents(nonzero[box])
        if self.model == "lut":
            # fine voxels per cell over the whole box (partial cells at odd edges)
            c = [np.minimum(2**L, n - 2**L * np.arange(m)).astype(np.float32) for n, m in zip(self.shape, st.shape)]
            st.counts = np.ascontiguousarray(c[0][:, None, None] * c[1][None, :, None] * c[2][None, None, :])

    def full_level(self, L: int) -> np.ndarray:
        """The whole volume at level ``L`` (mean per cell, from level ``L - 1``): what rays and physics read."""
        if L == 0:
            return self.data
        if L not in self._full:
            self._full[L] = _lv.reduce_mean(self.full_level(L - 1))
        return self._full[L]

    def weights_level(self, L: int) -> np.ndarray:
        """``lut``: the LUT weight ``w(g)`` of every voxel, float32 (n, h, w), at level ``L`` (the mean per cell)."""
        key = ("w", L)
        if key not in self._full:
            if L == 0:
                self._full[key] = self.weights.astype(np.float32)[self.data]
            else:
                self._full[key] = _lv.reduce_mean(self.weights_level(L - 1))
        return self._full[key]

    def on_device(self, key, make):
        """A device object of this field (an uploaded array, a projector), made once per ``key``."""
        if key not in self._devices:
            self._devices[key] = make()
        return self._devices[key]

    def arrays(self) -> list:
        """The host arrays this field holds (for :meth:`PreparedVolume.nbytes`)."""
        out = [self.data, *self._full.values()]
        for st in [self._level0, *self._levels.values()]:
            if st is not None:
                out += [st.data, st.crop, st.extents, st.counts]
        return out

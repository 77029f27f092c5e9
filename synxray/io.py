"""CT input: DICOM series, NIfTI, NumPy and PNG/TIFF slice stacks to a :class:`Volume`.

Every loader ends in the same pipeline (SPEC 1 and 3):

1. the file's own voxel array ``[n, h, w]`` with axis 0 its slice axis
   (DICOM: slices sorted along the slice normal; NIfTI: voxel axes (k, j, i)),
   values in Hounsfield units (or 8-bit gray for PNG/TIFF stacks and uint8 ``.npy``);
2. linear interpolation along axis 0, to isotropic voxels or by an insertion count;
3. reorientation to a patient view (a permutation and flips of the axes,
   chosen from the DICOM/NIfTI patient orientation), so that the projector's
   angles (0, 0) -- rays along axis 0 -- give that view;
4. HU windowed to gray ``uint8`` (:func:`synxray.volume.hu_to_gray`).

Patient directions are DICOM's LPS frame: +x toward the patient's left (L),
+y posterior (P), +z superior (S); a letter names the direction in which an
array index increases.  The views (axis 0, axis 1 = image rows, axis 2 =
image columns), each seen from the ray source like a radiograph on a light box:

========  =========  =====================================================
view      axes       image at angles (0, 0)
========  =========  =====================================================
slice     as stored  the file's slice axis along the rays (thesis default)
ap        A, I, L    anterior-posterior: head up, patient's right on the left
pa        P, I, R    posterior-anterior: head up, patient's right on the right
lateral   L, I, P    from the patient's left: head up, face on the left
axial     I, P, L    from the feet: anterior up, patient's right on the left
========  =========  =====================================================

The named views are proper rotations of the patient frame, so non-zero
angles turn the patient, never a mirror image of it.  (With the parallel
mean projection, ``pa`` is ``ap`` mirrored left-right.)
"""

from __future__ import annotations

import itertools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from synxray import atomic
from synxray.volume import hu_to_gray

__all__ = ["Volume", "load_ct", "phantom_volume", "save_image", "check_output_path", "VIEWS", "IMAGE_SUFFIXES"]

#: Accepted values of ``view``.
VIEWS = ("slice", "ap", "pa", "lateral", "axial")

#: Output image formats of :func:`save_image`, by file suffix.
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy")

# patient direction letters as LPS unit vectors
_LPS = {
    "L": (1.0, 0.0, 0.0), "R": (-1.0, 0.0, 0.0),
    "P": (0.0, 1.0, 0.0), "A": (0.0, -1.0, 0.0),
    "S": (0.0, 0.0, 1.0), "I": (0.0, 0.0, -1.0),
}
_VIEW_AXES = {
    "ap": ("A", "I", "L"),
    "pa": ("P", "I", "R"),
    "lateral": ("L", "I", "P"),
    "axial": ("I", "P", "L"),
}
_SLICE_SUFFIXES = (".png", ".tif", ".tiff")
_HINT = "pass a DICOM series folder, a .nii/.nii.gz or .npy file, or a folder of 8-bit PNG/TIFF slices"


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
        return (f"Volume(shape={self.shape}, spacing={sp} mm, axes={self.axes}, "
                f"hu={'yes' if self.hu is not None else 'no'}, format={self.meta.get('format')!r})")


# ---------------------------------------------------------------------------
# option checks
# ---------------------------------------------------------------------------
def _check_window(window) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        raise ValueError(f"window must be (low, high) in HU, e.g. (-1000, 1000), got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ValueError(f"window must be (low, high) HU with high > low, got {window!r}")
    return lo, hi


def _check_spacing(spacing):
    if spacing is None:
        return None
    try:
        sp = tuple(float(v) for v in spacing)
    except (TypeError, ValueError):
        raise ValueError(f"spacing must be 3 positive numbers in mm (slice, row, column), got {spacing!r}") from None
    if len(sp) != 3 or not all(math.isfinite(v) and v > 0 for v in sp):
        raise ValueError(f"spacing must be 3 positive numbers in mm (slice, row, column), got {spacing!r}")
    return sp


def _check_insert(insert):
    if insert is None:
        return None
    if isinstance(insert, bool) or not isinstance(insert, (int, np.integer)) or insert < 0:
        raise ValueError(f"insert must be a non-negative int (slices added between neighbours), got {insert!r}")
    return int(insert)


# ---------------------------------------------------------------------------
# geometry helpers
# ---------------------------------------------------------------------------
def _axis_letter(v) -> str:
    """Closest patient direction letter of an LPS vector."""
    return max(_LPS, key=lambda k: float(np.dot(_LPS[k], v)))


def _reorient_plan(directions: np.ndarray, target: tuple[str, str, str]):
    """Permutation and flips taking array axes with ``directions`` to ``target``.

    ``directions[:, a]`` is the LPS unit vector of array axis ``a``.  Returns
    ``perm`` (new axis ``t`` is old axis ``perm[t]``), ``flip`` (bool per new
    axis) and the largest angle in degrees between a new axis and its target
    (0 for acquisitions aligned with the patient axes).
    """
    tv = np.array([_LPS[t] for t in target]).T
    dots = directions.T @ tv  # [old axis, target axis]
    perm = max(itertools.permutations(range(3)), key=lambda p: sum(abs(dots[p[t], t]) for t in range(3)))
    flip = tuple(bool(dots[perm[t], t] < 0) for t in range(3))
    cosines = [min(1.0, abs(dots[perm[t], t])) for t in range(3)]
    return perm, flip, max(math.degrees(math.acos(c)) for c in cosines)


def _apply_plan(arr: np.ndarray, perm, flip) -> np.ndarray:
    out = np.transpose(arr, perm)
    for ax, f in enumerate(flip):
        if f:
            out = np.flip(out, axis=ax)
    return np.ascontiguousarray(out)


def _interp_slices(data: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 at fractional slice indices ``u`` (float32 out)."""
    n = data.shape[0]
    out = np.empty((len(u),) + data.shape[1:], dtype=np.float32)
    tmp = np.empty(data.shape[1:], dtype=np.float32)
    for m, t in enumerate(u):
        i0 = min(int(math.floor(t)), n - 2)
        f = float(t - i0)
        a = data[i0]
        if f == 0.0:
            out[m] = a
        elif f == 1.0:
            out[m] = data[i0 + 1]
        else:
            # a + f * (b - a), in float32
            np.subtract(data[i0 + 1], a, out=tmp, dtype=np.float32)
            tmp *= np.float32(f)
            np.add(tmp, a, out=out[m], dtype=np.float32)
    return out


def _window_kernel():
    """Compile (once, cached on disk) the fused windowing loop."""
    global _WINDOW_KERNEL
    if _WINDOW_KERNEL is None:
        import numba

        @numba.njit(parallel=True, cache=True)
        def window_into(hu, lo, scale, out):
            # same float64 operations, in the same order, as synxray.volume.hu_to_gray
            for i in numba.prange(hu.size):
                g = np.rint((np.float64(hu[i]) - lo) * scale)
                out[i] = np.uint8(min(max(g, 0.0), 255.0))

        _WINDOW_KERNEL = window_into
    return _WINDOW_KERNEL


_WINDOW_KERNEL = None


def _window_chunked(hu: np.ndarray, window) -> np.ndarray:
    """:func:`hu_to_gray` of a float32 volume in one fused parallel pass (equal voxel for voxel)."""
    lo, hi = (float(v) for v in window)
    if hu.size < (1 << 25):  # below ~1 s of NumPy, not worth loading the compiled loop
        return hu_to_gray(hu, window)
    gray = np.empty(hu.shape, dtype=np.uint8)
    _window_kernel()(np.ascontiguousarray(hu, dtype=np.float32).reshape(-1), lo, 255.0 / (hi - lo), gray.reshape(-1))
    return gray


# ---------------------------------------------------------------------------
# the common pipeline
# ---------------------------------------------------------------------------
@dataclass
class _Raw:
    data: np.ndarray  # [n, h, w], float32 HU or uint8 gray, axis 0 = the file's slice axis
    is_hu: bool
    spacing: tuple  # mm along axes 0, 1, 2 (axis 0: median slice gap)
    positions: np.ndarray | None  # slice positions along axis 0 in mm (ascending), None = uniform
    directions: np.ndarray | None  # 3x3 LPS unit vectors of the axes (columns), None = unknown
    meta: dict


def _finish(raw: _Raw, *, window, resample, insert, view, spacing) -> Volume:
    data, meta = raw.data, dict(raw.meta)
    if data.ndim != 3 or min(data.shape) < 1:
        raise ValueError(f"{meta.get('path')}: volume must be 3-D [n, h, w], got shape {data.shape}")
    if data.shape[0] < 2:
        raise ValueError(f"{meta.get('path')}: a single slice is not a volume; pass all slices of the series")
    sp = list(raw.spacing) if spacing is None else list(spacing)
    positions = raw.positions if spacing is None else None
    n = data.shape[0]
    if positions is None:
        positions = np.arange(n, dtype=np.float64) * sp[0]
    gaps = np.diff(positions)
    uniform = bool(np.all(np.abs(gaps - np.median(gaps)) <= max(1e-3, 0.01 * abs(np.median(gaps)))))
    meta["native_shape"] = tuple(int(s) for s in data.shape)
    meta["native_spacing"] = tuple(float(s) for s in sp)

    # 2. slice interpolation along axis 0 (SPEC 3)
    if insert is not None:
        if not uniform:
            raise ValueError(f"{meta.get('path')}: slice gaps vary ({gaps.min():.4g} to {gaps.max():.4g} mm), so an "
                             "insertion count is ambiguous; use resample='isotropic' (CLI --resample isotropic)")
        u = np.arange((n - 1) * (insert + 1) + 1, dtype=np.float64) / (insert + 1)
        sp[0] = float(sp[0]) / (insert + 1)
        meta["resample"] = f"insert {insert}"
    elif resample == "isotropic":
        target = min(sp[1], sp[2])
        length = float(positions[-1] - positions[0])
        if uniform and abs(sp[0] - target) <= 1e-6 * target:
            u = None
        else:
            count = int(math.floor(length / target + 1e-6)) + 1
            u = np.interp(positions[0] + np.arange(count) * target, positions, np.arange(n, dtype=np.float64))
            sp[0] = target
        meta["resample"] = "isotropic"
    else:
        if not uniform:
            raise ValueError(f"{meta.get('path')}: slice gaps vary ({gaps.min():.4g} to {gaps.max():.4g} mm); "
                             "use resample='isotropic' (CLI --resample isotropic) to interpolate to even spacing")
        u = None
        meta["resample"] = None
    if u is not None:
        data = _interp_slices(data, u)
        if not raw.is_hu:
            data = np.clip(np.rint(data), 0, 255).astype(np.uint8)

    # 3. reorientation to the requested view
    if view == "slice":
        axes = None if raw.directions is None else tuple(_axis_letter(raw.directions[:, a]) for a in range(3))
        perm, flip, oblique = (0, 1, 2), (False, False, False), None
    else:
        if raw.directions is None:
            raise ValueError(f"{meta.get('path')}: view {view!r} needs the patient orientation, which "
                             f"{meta.get('format')} input lacks; use view='slice' and order the axes yourself")
        perm, flip, oblique = _reorient_plan(raw.directions, _VIEW_AXES[view])
        axes = _VIEW_AXES[view]
    data = _apply_plan(data, perm, flip)
    meta.update(view=view, axes=axes, obliquity_deg=oblique, permutation=perm, flipped=flip)
    spacing_out = tuple(float(sp[p]) for p in perm)

    # 4. windowing
    if raw.is_hu:
        hu = data.astype(np.float32, copy=False)
        gray = _window_chunked(hu, window)
        meta["window"] = tuple(window)
    else:
        hu, gray = None, np.ascontiguousarray(data, dtype=np.uint8)
        meta["window"] = None
    return Volume(gray=gray, hu=hu, spacing=spacing_out, meta=meta)


# ---------------------------------------------------------------------------
# DICOM
# ---------------------------------------------------------------------------
def _dicom_decoder_check(ds, path: Path) -> None:
    """Fail with the decoder package to install when a compressed syntax cannot be decoded."""
    from pydicom.pixels import get_decoder

    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    if ts is None or not ts.is_compressed:
        return
    try:
        dec = get_decoder(ts)
    except NotImplementedError:
        raise ValueError(f"{path.name}: pydicom cannot decode the transfer syntax {ts.name} ({ts}); "
                         "convert the series to an uncompressed syntax (e.g. gdcmconv --raw)") from None
    if not dec.is_available:
        options = "; ".join(dec.missing_dependencies) or "a pydicom pixel data plugin"
        raise ValueError(f"{path.name}: pixel data is compressed as {ts.name} and no decoder for it is installed; "
                         f"install one of: {options}")


def _dicom_pixels(ds, path: Path) -> np.ndarray:
    _dicom_decoder_check(ds, path)
    try:
        arr = ds.pixel_array
    except Exception as exc:  # pydicom raises many kinds for broken data
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot decode the pixel data of {path} ({msg}); the file is truncated or corrupt, "
                         "replace or remove it") from None
    if arr.ndim != 2:
        raise ValueError(f"{path.name}: pixel data has shape {arr.shape}, expected one 2-D gray slice per file "
                         "(multi-frame and colour DICOM are not supported; convert to NIfTI, e.g. with dcm2niix)")
    return arr


def _read_dicom_folder(folder: Path, series) -> _Raw:
    import pydicom
    from pydicom.errors import InvalidDicomError

    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        subs = sorted(p.name for p in folder.iterdir() if p.is_dir())
        if subs:
            shown = ", ".join(subs[:3]) + (", ..." if len(subs) > 3 else "")
            raise ValueError(f"{folder} holds only folders ({shown}); pass the folder of one series")
        raise ValueError(f"{folder} is an empty folder; {_HINT}")
    groups: dict[str, list] = {}
    skipped = []
    for p in files:
        try:
            ds = pydicom.dcmread(p, defer_size=4096)
        except InvalidDicomError:
            if p.suffix.lower() == ".dcm":
                raise ValueError(f"{p} is not a readable DICOM file (truncated or corrupt); replace or remove it") from None
            skipped.append(p.name)
            continue
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"cannot read DICOM file {p} ({msg}); it is truncated or corrupt, replace or remove it") from None
        sop = getattr(ds, "SOPClassUID", None) or getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
        sop_name = getattr(sop, "name", "") or ""
        if "PixelData" not in ds:
            if "Image Storage" in sop_name:
                raise ValueError(f"{p} is a {sop_name} file without pixel data: it is truncated or corrupt, "
                                 "replace or remove it")
            skipped.append(p.name)  # DICOMDIR, structured reports, ...
            continue
        groups.setdefault(str(getattr(ds, "SeriesInstanceUID", "") or ""), []).append((p, ds))
    if not groups:
        shown = ", ".join(skipped[:3]) + (", ..." if len(skipped) > 3 else "")
        raise ValueError(f"{folder} holds no DICOM image files ({len(files)} files checked: {shown}); {_HINT}")

    def describe(uid):
        ds0 = groups[uid][0][1]
        desc = str(getattr(ds0, "SeriesDescription", "") or "").strip()
        return f"{uid or '<no UID>'} ({len(groups[uid])} files, {getattr(ds0, 'Modality', '?')}{', ' + desc if desc else ''})"

    if series is None:
        if len(groups) > 1:
            listing = "; ".join(describe(u) for u in sorted(groups))
            raise ValueError(f"{folder} holds {len(groups)} DICOM series: {listing}; pick one with "
                             "series=UID (CLI --series UID)")
        uid = next(iter(groups))
    else:
        uid = str(series)
        if uid not in groups:
            listing = "; ".join(describe(u) for u in sorted(groups))
            raise ValueError(f"series {uid} is not in {folder}; it holds: {listing}")
    items = groups[uid]
    if len(items) < 2:
        raise ValueError(f"{folder}: series {uid or '<no UID>'} has a single image ({items[0][0].name}); "
                         "a CT volume needs at least 2 slices, pass the folder of the whole series")
    for p, ds in items:
        if int(getattr(ds, "NumberOfFrames", 1) or 1) > 1:
            raise ValueError(f"{p.name} is a multi-frame DICOM; only series of single-frame slices are read "
                             "(convert it to NIfTI, e.g. with dcm2niix)")

    # one grid for all slices
    p0, ds0 = items[0]
    size0 = (int(ds0.Rows), int(ds0.Columns))
    for p, ds in items[1:]:
        size = (int(ds.Rows), int(ds.Columns))
        if size != size0:
            raise ValueError(f"unequal slice sizes in series {uid}: {p0.name} is {_rc(*size0)} but "
                             f"{p.name} is {_rc(*size)}; remove the odd slices or split the series")

    # order the slices along the slice normal
    has_geometry = all("ImagePositionPatient" in ds and "ImageOrientationPatient" in ds for _, ds in items)
    directions = None
    positions = None
    if has_geometry:
        iop = np.array([float(v) for v in ds0.ImageOrientationPatient], dtype=np.float64)
        for p, ds in items[1:]:
            if not np.allclose([float(v) for v in ds.ImageOrientationPatient], iop, atol=1e-4):
                raise ValueError(f"slices of series {uid} have different orientations ({p0.name} vs {p.name}); "
                                 "split the series")
        row_dir, col_dir = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
        normal = np.cross(row_dir, col_dir)
        ipp = np.array([[float(v) for v in ds.ImagePositionPatient] for _, ds in items])
        pos = ipp @ normal
        order = np.argsort(pos, kind="stable")
        items = [items[i] for i in order]
        positions = pos[order]
        dup = np.flatnonzero(np.diff(positions) < 1e-3)
        if dup.size:
            a, b = items[dup[0]][0].name, items[dup[0] + 1][0].name
            raise ValueError(f"{a} and {b} lie at the same slice position ({positions[dup[0]]:.3f} mm) in series "
                             f"{uid}: the folder mixes repeated acquisitions; keep one file per position")
        directions = np.stack([normal, col_dir, row_dir], axis=1)
        sorted_by = "ImagePositionPatient"
        # gantry tilt: slice origins drift across the slice plane
        drift = ipp[order] - ipp[order][0]
        along = np.outer(positions - positions[0], normal)
        tilt = float(np.degrees(np.arctan2(np.linalg.norm((drift - along)[-1]), max(1e-9, positions[-1] - positions[0]))))
        dz = float(np.median(np.diff(positions)))
    elif all("InstanceNumber" in ds for _, ds in items):
        items.sort(key=lambda it: int(it[1].InstanceNumber))
        sorted_by = "InstanceNumber"
        tilt = None
        gap = getattr(ds0, "SpacingBetweenSlices", None) or getattr(ds0, "SliceThickness", None)
        if gap is None or float(gap) <= 0:
            raise ValueError(f"series {uid} has no slice positions or slice spacing; pass spacing=(dz, dy, dx) in mm")
        dz = float(gap)
    else:
        raise ValueError(f"cannot order the slices of series {uid}: ImagePositionPatient and InstanceNumber "
                         "are missing; pass a .npy volume with spacing instead")

    ps = getattr(ds0, "PixelSpacing", None)
    if ps is None or len(ps) != 2 or min(float(v) for v in ps) <= 0:
        raise ValueError(f"series {uid} has no valid PixelSpacing; pass spacing=(dz, dy, dx) in mm")

    # pixel data to HU, per slice rescale
    hu = np.empty((len(items),) + size0, dtype=np.float32)
    for i, (p, ds) in enumerate(items):
        arr = _dicom_pixels(ds, p)
        slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0)
        intercept = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
        hu[i] = arr.astype(np.float64) * slope + intercept
    meta = {
        "format": "dicom",
        "path": str(folder),
        "series_uid": uid,
        "modality": str(getattr(ds0, "Modality", "")),
        "patient_position": str(getattr(ds0, "PatientPosition", "")),
        "sorted_by": sorted_by,
        "files": [p.name for p, _ in items],
        "slice_positions_mm": None if positions is None else [float(v) for v in positions],
        "gantry_tilt_deg": tilt,
        "skipped_files": skipped,
        "direction_lps": None if directions is None else directions.tolist(),
    }
    return _Raw(hu, True, (dz, float(ps[0]), float(ps[1])), positions, directions, meta)


# ---------------------------------------------------------------------------
# NIfTI, NumPy, PNG/TIFF
# ---------------------------------------------------------------------------
def _read_nifti(path: Path) -> _Raw:
    import nibabel as nib

    try:
        img = nib.load(str(path))
        data = img.get_fdata(dtype=np.float32)
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read NIfTI file {path} ({msg}); the file is truncated or corrupt") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{path}: NIfTI image has shape {data.shape}; a 3-D CT volume is needed "
                         "(split 4-D series into volumes first)")
    if not np.isfinite(data).all():
        raise ValueError(f"{path} holds {int(np.count_nonzero(~np.isfinite(data)))} NaN/inf voxels; replace them "
                         "(e.g. with -1000 HU) and save again")
    affine = np.asarray(img.affine, dtype=np.float64)
    m = affine[:3, :3]
    zooms = np.linalg.norm(m, axis=0)
    if not np.all(zooms > 0) or abs(np.linalg.det(m)) < 1e-12:
        raise ValueError(f"{path}: the NIfTI affine is singular; fix the header (qform/sform)")
    ras = m / zooms
    lps = np.diag([-1.0, -1.0, 1.0]) @ ras  # NIfTI world is RAS+, DICOM's is LPS+
    # the file's own slice-axis-first order: voxel axes (k, j, i)
    vol = np.ascontiguousarray(np.transpose(data, (2, 1, 0)))
    directions = lps[:, [2, 1, 0]]
    meta = {"format": "nifti", "path": str(path), "affine": affine.tolist(),
            "direction_lps": directions.tolist()}
    return _Raw(vol, True, (float(zooms[2]), float(zooms[1]), float(zooms[0])), None, directions, meta)


def _read_npy(path: Path) -> _Raw:
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read {path} as a NumPy array ({msg}); save it with numpy.save") from None
    if arr.ndim != 3:
        raise ValueError(f"{path}: array has shape {arr.shape}; a volume must be 3-D [n, h, w] (slice, row, column)")
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{path}: dtype {arr.dtype} is not a volume; save uint8 gray or HU numbers")
    if arr.size == 0:
        raise ValueError(f"{path}: array of shape {arr.shape} is empty")
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{path} holds {bad} NaN/inf values; replace them (e.g. numpy.nan_to_num(a, nan=-1000)) "
                         "and save again")
    is_hu = arr.dtype != np.uint8
    data = arr.astype(np.float32) if is_hu else np.ascontiguousarray(arr)
    meta = {"format": "npy", "path": str(path), "values": "HU" if is_hu else "gray"}
    return _Raw(data, is_hu, (1.0, 1.0, 1.0), None, None, meta)


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _read_slices(folder: Path, files: list) -> _Raw:
    from PIL import Image

    files = sorted(files, key=lambda p: _natural_key(p.name))
    if len(files) < 2:
        raise ValueError(f"{folder} holds a single slice image ({files[0].name}); a volume needs at least 2 slices")
    slices = []
    for p in files:
        try:
            with Image.open(p) as im:
                if getattr(im, "n_frames", 1) > 1:
                    raise ValueError(f"{p.name} holds {im.n_frames} frames; pass one slice per file")
                mode = im.mode
                a = np.asarray(im)
        except ValueError:
            raise
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"cannot read slice image {p} ({msg}); the file is truncated or corrupt") from None
        if mode in ("RGB", "RGBA"):
            if not (np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 0], a[..., 2])):
                raise ValueError(f"{p.name} is a colour image; slices must be 8-bit gray")
            a = a[..., 0]
        elif mode != "L":
            raise ValueError(f"{p.name} has image mode {mode}; slices must be 8-bit gray (mode L) "
                             "-- export 8-bit slices, or load the DICOM series instead")
        if slices and a.shape != slices[0].shape:
            raise ValueError(f"unequal slice sizes in {folder}: {files[0].name} is {_rc(*slices[0].shape)} but "
                             f"{p.name} is {_rc(*a.shape)}")
        slices.append(a)
    meta = {"format": "slices", "path": str(folder), "files": [p.name for p in files]}
    return _Raw(np.stack(slices).astype(np.uint8), False, (1.0, 1.0, 1.0), None, None, meta)


def _rc(rows, cols) -> str:
    # "470x512" reads as width x height to many users: spell the axes out
    return f"{int(rows)} rows x {int(cols)} columns"


#: ``phantom`` or ``phantom:N`` names the embedded head phantom (load_ct and the CLI).
PHANTOM_RE = re.compile(r"^phantom(?::(.*))?$")


def parse_phantom(spec) -> int | None:
    """Size ``N`` of a ``"phantom"`` / ``"phantom:N"`` spec (256 for bare ``phantom``); None for other paths.

    Raises ``ValueError`` for a malformed size (``phantom:abc``) or one outside 2..1024.
    """
    m = PHANTOM_RE.match(str(spec))
    if not m:
        return None
    text = m.group(1)
    if text is None:
        return 256
    try:
        size = int(text)
    except ValueError:
        raise ValueError(f"{spec!r}: the phantom size must be an integer number of voxels, e.g. phantom:128") from None
    if not 2 <= size <= 1024:
        raise ValueError(f"{spec!r}: phantom size {size} is out of range; use phantom:N with N in 2..1024")
    return size


def _read_any(path: Path, series) -> _Raw:
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; {_HINT}")
    if path.is_dir():
        files = [p for p in path.iterdir() if p.is_file() and not p.name.startswith(".")]
        images = [p for p in files if p.suffix.lower() in _SLICE_SUFFIXES]
        if images and not any(p.suffix.lower() == ".dcm" for p in files):
            return _read_slices(path, images)
        return _read_dicom_folder(path, series)
    name = path.name.lower()
    if name.endswith(".npy"):
        return _read_npy(path)
    if name.endswith(".nii") or name.endswith(".nii.gz"):
        return _read_nifti(path)
    if name.endswith(_SLICE_SUFFIXES):
        raise ValueError(f"{path} is a single slice image; pass the folder holding all slices")
    import pydicom

    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True)
    except Exception:
        raise ValueError(f"{path} is not a supported input; {_HINT}") from None
    frames = int(getattr(ds, "NumberOfFrames", 1) or 1)
    if frames > 1:
        raise ValueError(f"{path} is a multi-frame DICOM; only series of single-frame slices are read "
                         "(convert it to NIfTI, e.g. with dcm2niix)")
    raise ValueError(f"{path} is a single DICOM image (one slice); pass the folder holding the whole series")


def load_ct(path, *, window=(-1000, 1000), resample="isotropic", insert=None, view="slice", series=None,
            spacing=None) -> Volume:
    """Load a CT volume and prepare it for the projector.

    Parameters
    ----------
    path : str or os.PathLike
        A folder of DICOM slices (one series, or several with ``series``), a
        NIfTI file (``.nii``, ``.nii.gz``), a NumPy ``.npy`` array ``[n, h, w]``
        (``uint8`` = gray values, any other number type = HU), a folder of
        8-bit PNG/TIFF slices (gray used as it is, files in natural name order),
        or ``"phantom"`` / ``"phantom:N"``: :func:`phantom_volume` (as the CLI).
    window : (float, float)
        HU mapped to gray 0 and 255 (SPEC 1): thesis default (-1000, 1000).
    resample : {"isotropic", "none", None}
        ``"isotropic"``: linear interpolation along the slice axis to the
        in-plane spacing (the smaller of row and column spacing), from the
        slice positions (uneven gaps are handled); ``"none"`` or ``None``
        (the same): keep the slices.
    insert : int, optional
        The thesis's interpolation number k: k linearly interpolated slices
        between neighbours, ``n' = (n - 1)(k + 1) + 1``.  Takes the place of
        ``resample`` when given.
    view : {"slice", "ap", "pa", "lateral", "axial"}
        Reorient so that angles (0, 0) give this view (module docstring);
        ``"slice"`` keeps the file's slice axis along the rays (DICOM
        (slice, row, column) as stored; NIfTI voxel axes (k, j, i)).
    series : str, optional
        SeriesInstanceUID to pick from a folder holding several series.
    spacing : (float, float, float), optional
        Voxel spacing in mm along the file's (slice, row, column) axes, for
        inputs without it (``.npy`` and slice images default to 1 mm) or to
        override a file's header.

    Returns
    -------
    Volume
        ``gray`` uint8 ``[n, h, w]``, ``hu`` float32 (None for gray input),
        ``spacing`` in mm along each axis, ``meta``.

    Raises
    ------
    FileNotFoundError
        For a path that does not exist.
    ValueError
        For an empty folder, files that are not a volume
        (non-DICOM, a single slice, mixed series, truncated files, unequal
        slice sizes, NaN values, a missing decoder) and invalid options; the
        message is one line naming the problem and the fix.

    Notes
    -----
    Interpolation runs on HU (float32) when the input has them, then the
    result is windowed; gray stacks are interpolated and rounded half to even.
    Reorientation picks, for each view axis, the closest array axis (oblique
    acquisitions are not resampled; ``meta["obliquity_deg"]`` says how far
    off they are).  Gantry-tilted DICOM series are stacked along the slice
    normal without de-shearing (``meta["gantry_tilt_deg"]``).  DICOM
    padding values are kept as their HU (they window to 0, like air).

    Examples
    --------
    >>> vol = synxray.load_ct(synxray.fetch_example("chest-ct-dicom"), view="ap")  # doctest: +SKIP
    >>> vol.shape, vol.spacing  # doctest: +SKIP
    ((512, 470, 512), (0.703125, 0.703125, 0.703125))
    """
    window = _check_window(window)
    if resample == "none":
        resample = None
    if resample not in ("isotropic", None):
        raise ValueError(f"resample must be 'isotropic' or 'none' (None), got {resample!r}")
    insert = _check_insert(insert)
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")
    spacing = _check_spacing(spacing)
    size = parse_phantom(os.fspath(path)) if isinstance(path, str) else None
    if size is not None:
        if insert is not None or series is not None or spacing is not None:
            raise ValueError(f"{path!r} is the embedded phantom (one isotropic series of 1 mm voxels); "
                             "drop the insert/series/spacing options")
        return phantom_volume(size, view=view, window=window)
    raw = _read_any(Path(os.fspath(path)), series)
    return _finish(raw, window=window, resample=resample, insert=insert, view=view, spacing=spacing)


def phantom_volume(size=256, *, view="slice", window=(-1000, 1000), fov_mm=None) -> Volume:
    """The embedded head phantom as a :class:`Volume`, reorientable like real CT.

    Parameters
    ----------
    size : int or (int, int, int)
        Voxels per axis, see :func:`synxray.head_phantom`.
    view : {"slice", "ap", "pa", "lateral", "axial"}
        ``"slice"`` keeps the phantom's own axes (L, I, P): a lateral view.
    window : (float, float)
        HU window to gray.
    fov_mm : float, optional
        Field of view of the cube in mm (spacing ``fov_mm / size`` per axis).
        Default: 1 mm voxels, the spacing every projector assumes for the
        bare array of :func:`synxray.head_phantom`, so ``phantom:N`` and
        ``head_phantom(N)`` give the same images.
    """
    from synxray.phantom import PHANTOM_AXES, head_phantom

    window = _check_window(window)
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")
    hu = head_phantom(size, hu=True)
    sp = (1.0, 1.0, 1.0) if fov_mm is None else tuple(float(fov_mm) / s for s in hu.shape)
    directions = np.array([_LPS[a] for a in PHANTOM_AXES]).T
    meta = {"format": "phantom", "path": f"phantom:{hu.shape[0]}", "direction_lps": directions.tolist()}
    raw = _Raw(hu, True, sp, None, directions, meta)
    return _finish(raw, window=window, resample=None, insert=None, view=view, spacing=None)


# ---------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------
def check_output_path(path) -> Path:
    """Validate an image output path before any work; returns it as a Path.

    Raises ``ValueError`` for an unknown suffix, an existing folder at the
    path, or a parent that is a file.
    """
    path = Path(os.fspath(path))
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise ValueError(f"output {path} has an unknown image type; end it with one of {', '.join(IMAGE_SUFFIXES)}")
    if path.is_dir():
        raise ValueError(f"output {path} is an existing folder; pass a file path")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"cannot write {path}: {parent} is a file, not a folder; choose another output path")
            break
    return path


def save_image(path, image, *, invert: bool = False, durable: bool = True) -> Path:
    """Write one rendered view atomically (:mod:`synxray.atomic`; the mode follows the umask).

    Parameters
    ----------
    path : str or os.PathLike
        ``.png``: 8-bit ``clip(I, 0, 255)`` (fractions dropped, as the demo);
        ``.tif``/``.tiff``: float32 TIFF; ``.npy``: float32 array.
    image : array_like or torch.Tensor, shape (H, W)
        Bin values ``I`` from the projector.
    invert : bool
        Fluoroscopy look ``255 - clip(I, 0, 255)`` (bone dark); float outputs
        are clipped and inverted the same way, otherwise they keep ``I`` raw.
    durable : bool
        ``fsync`` before the rename (:func:`synxray.atomic.open_atomic`);
        batch writers pass False and call :func:`synxray.atomic.sync_files`.

    Raises
    ------
    ValueError
        For a bad path or a failed write; no partial file is left.
    """
    path = check_output_path(path)
    if type(image).__module__.startswith("torch"):
        image = image.detach().cpu().numpy()
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"image must be 2-D (H, W), got shape {img.shape}")
    if invert:
        img = np.float32(255.0) - np.clip(img, 0.0, 255.0)
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            atomic.write_npy(path, img, durable=durable)
        elif suffix == ".png":
            atomic.write_image(path, np.clip(img, 0, 255).astype(np.uint8), "PNG", durable=durable)
        else:
            atomic.write_image(path, img, "TIFF", durable=durable)
    except OSError as exc:
        raise ValueError(f"cannot write {path}: {exc.strerror or exc}; choose a writable output path") from None
    return path

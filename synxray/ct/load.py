"""CT input: DICOM series, NIfTI, NumPy and PNG/TIFF slice stacks to a :class:`Volume`.

Every loader ends in the same pipeline (SPEC 1 and 3):

1. the file's own voxel array ``[n, h, w]`` with axis 0 its slice axis
   (DICOM: slices sorted along the slice normal; NIfTI: voxel axes (k, j, i)),
   values in Hounsfield units (or 8-bit gray for PNG/TIFF stacks and uint8 ``.npy``);
2. linear interpolation along axis 0, to isotropic voxels or by an insertion count
   (the output's slice count is computed, and checked against the memory limit, first);
3. reorientation to a patient view (a permutation and flips of the axes,
   chosen from the DICOM/NIfTI patient orientation), so that the projector's
   angles (0, 0) -- rays along axis 0 -- give that view;
4. HU windowed to gray ``uint8`` (:func:`synxray.ct.volume.hu_to_gray`).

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

import math
import os
import re
from pathlib import Path

import numpy as np

from synxray._shared.checks import check_window
from synxray._shared.memory import check_memory
from synxray.ct._raw import _HINT, MAX_POSITION_MM, SPACING_RANGE, _num, _nums, _Raw, _rc, _spacing_ok
from synxray.ct.dicom import _read_dicom_folder
from synxray.ct.nifti import _read_nifti
from synxray.ct.npy import _read_npy
from synxray.ct.orient import _LPS, _VIEW_AXES, VIEWS, _apply_plan, _axis_letter, _reorient_plan
from synxray.ct.slices import _SLICE_SUFFIXES, _read_slices
from synxray.ct.volume import Volume, hu_to_gray

__all__ = ["load_ct", "phantom_volume"]


# ---------------------------------------------------------------------------
# option checks
# ---------------------------------------------------------------------------
def _check_window(window) -> tuple[float, float]:
    return check_window(window, "HU, e.g. (-1000, 1000)")


def _check_spacing(spacing):
    """``spacing`` as 3 floats, each a finite number of mm in :data:`SPACING_RANGE` (None passes)."""
    if spacing is None:
        return None
    try:
        sp = tuple(float(v) for v in spacing)
    except (TypeError, ValueError, OverflowError):
        sp = None
    if sp is None or len(sp) != 3 or not all(_spacing_ok(v) for v in sp):
        shown = _nums(sp) if sp is not None else repr(spacing)[:80]
        raise ValueError(
            f"spacing must be 3 positive numbers in {SPACING_RANGE} (slice, row, column; CLI --spacing), got {shown}"
        )
    return sp


def _check_insert(insert):
    if insert is None:
        return None
    # past 2**31 - 1 no output fits the kernels' int32 indexing; below it the memory check decides
    if isinstance(insert, bool) or not isinstance(insert, (int, np.integer)) or not 0 <= insert <= _MAX_INSERT:
        shown = _num(insert) if isinstance(insert, (int, np.integer)) else repr(insert)[:40]
        raise ValueError(
            f"insert must be an int in 0..{_MAX_INSERT} (slices added between neighbours; CLI --insert), got {shown}"
        )
    return int(insert)


_MAX_INSERT = 2**31 - 1


def _interp_slices(data: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 at fractional slice indices ``u`` (float32 out).

    ``a + f * (b - a)`` in float32 per voxel, exactly ``a`` at ``f = 0`` and ``b`` at ``f = 1``.
    Large slices go one at a time (views of the input, no copies); small ones in blocks of
    about 4 M voxels, so a million thin slices take a few NumPy passes, not a Python step each.
    """
    n = data.shape[0]
    out = np.empty((len(u),) + data.shape[1:], dtype=np.float32)
    voxels = max(1, math.prod(data.shape[1:]))
    if voxels >= _SLICE_LOOP_VOXELS:
        tmp = np.empty(data.shape[1:], dtype=np.float32)
        for m, t in enumerate(u):
            i0 = min(int(math.floor(t)), n - 2)
            f = float(t - i0)
            if f == 0.0:
                out[m] = data[i0]
            elif f == 1.0:
                out[m] = data[i0 + 1]
            else:
                np.subtract(data[i0 + 1], data[i0], out=tmp, dtype=np.float32)
                tmp *= np.float32(f)
                np.add(tmp, data[i0], out=out[m], dtype=np.float32)
        return out
    per = max(1, (1 << 22) // voxels)
    for s0 in range(0, len(u), per):
        t = np.asarray(u[s0 : s0 + per], dtype=np.float64)
        i0 = np.minimum(np.floor(t).astype(np.intp), n - 2)
        f = t - i0
        a, b = data[i0], data[i0 + 1]
        blk = out[s0 : s0 + per]
        np.subtract(b, a, out=blk, dtype=np.float32)
        blk *= f.astype(np.float32)[:, None, None]
        np.add(blk, a, out=blk, dtype=np.float32)
        blk[f == 0.0] = a[f == 0.0]
        blk[f == 1.0] = b[f == 1.0]
    return out


#: Voxels per slice from which :func:`_interp_slices` loops over slices (the Python step is then negligible).
_SLICE_LOOP_VOXELS = 1 << 16


def _window_kernel():
    """Compile (once, cached on disk) the fused windowing loop."""
    global _WINDOW_KERNEL
    if _WINDOW_KERNEL is None:
        import numba

        @numba.njit(parallel=True, cache=True)
        def window_into(hu, lo, scale, out):
            # same float64 operations, in the same order, as synxray.ct.volume.hu_to_gray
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


#: Bytes per output voxel the pipeline allocates after interpolation: HU input keeps the float32
#: interpolated volume, its reoriented copy and the uint8 gray; gray input the float32 interpolation,
#: its rounded float32 copy and two uint8 arrays.  Each output slice adds 24 bytes of float64 indices.
_BYTES_PER_VOXEL = {True: 9, False: 10}
_BYTES_PER_SLICE = 24


def _check_raw(raw: _Raw, path) -> None:
    """Refuse a reader's geometry that is not finite and in range (the backstop behind each reader's tag checks).

    With slice positions the slice gap is checked after interpolation (:func:`_finish`): resampling
    replaces it, and the output size it implies is what must fit.
    """
    checked = raw.spacing[1:] if raw.positions is not None else raw.spacing
    if not all(_spacing_ok(v) for v in checked):
        raise ValueError(
            f"{path}: voxel spacing {_nums(raw.spacing)} mm (slice, row, column) is out of range; each must be in "
            f"{SPACING_RANGE}; fix the header or override it with spacing=(dz, dy, dx) (CLI --spacing DZ DY DX)"
        )
    if raw.positions is not None:
        pos = np.asarray(raw.positions, dtype=np.float64)
        if not (np.isfinite(pos).all() and float(np.abs(pos).max()) <= MAX_POSITION_MM):
            bad = pos[~(np.isfinite(pos) & (np.abs(pos) <= MAX_POSITION_MM))][0]
            raise ValueError(
                f"{path}: slice position {_num(bad)} mm is not a finite number of magnitude at most "
                f"{MAX_POSITION_MM:g} mm; fix the header or override it with spacing=(dz, dy, dx) (CLI --spacing)"
            )
    if raw.directions is not None:
        d = np.asarray(raw.directions, dtype=np.float64)
        with np.errstate(all="ignore"):
            unit = d.shape == (3, 3) and np.isfinite(d).all() and np.allclose(np.linalg.norm(d, axis=0), 1, atol=1e-3)
        if not unit:
            raise ValueError(
                f"{path}: the patient directions of the axes are not finite unit vectors; the orientation "
                "in the header is damaged, fix it"
            )


def _check_output_size(count, h: int, w: int, is_hu: bool, nbytes: int, path, how: str, fix: str) -> None:
    """Refuse, before any array of ``count`` slices exists, an output over the memory or voxel limit.

    ``count`` (output slices, possibly a huge float from a header or option) is compared as a float,
    so 1e300 slices are refused, not an overflow.  ``nbytes`` is the input array, kept while interpolating.
    """
    from synxray.ct.volume import MAX_VOXELS

    count = float(count) if count < 1e300 else math.inf  # a Python int of 400 digits overflows float()
    what = f"{path}: the {_num(count)} slices of {_rc(h, w)} that {how} makes"
    check_memory(count * (h * w * _BYTES_PER_VOXEL[is_hu] + _BYTES_PER_SLICE) + nbytes, what, fix)
    if count * h * w > MAX_VOXELS:
        raise ValueError(
            f"{what} hold {_num(count * h * w)} voxels, more than the {MAX_VOXELS} the kernels index: {fix}"
        )


def _finish(raw: _Raw, *, window, resample, insert, view, spacing) -> Volume:
    data, meta = raw.data, dict(raw.meta)
    path = meta.get("path")
    if data.ndim != 3 or min(data.shape) < 1:
        raise ValueError(f"{path}: volume must be 3-D [n, h, w], got shape {data.shape}")
    if data.shape[0] < 2:
        raise ValueError(f"{path}: a single slice is not a volume; pass all slices of the series")
    _check_raw(raw, path)
    sp = list(raw.spacing) if spacing is None else list(spacing)
    positions = raw.positions if spacing is None else None
    n, h, w = data.shape
    if positions is None:
        positions = np.arange(n, dtype=np.float64) * sp[0]
    meta["native_shape"] = tuple(int(s) for s in data.shape)
    meta["native_spacing"] = tuple(float(s) for s in sp)

    # 2. slice interpolation along axis 0 (SPEC 3); every output size is checked before it is allocated
    u = _slice_samples(data, raw.is_hu, sp, positions, insert, resample, meta, path)
    if not _spacing_ok(sp[0]):
        raise ValueError(
            f"{path}: the slice spacing {_num(sp[0])} mm is out of range; it must be in {SPACING_RANGE}: "
            "fix the slice positions, or resample (CLI --resample isotropic, or a smaller --insert)"
        )
    if u is None:  # the reoriented copy and the gray volume
        check_memory(
            float(n) * h * w * 5 + data.nbytes,
            f"{path}: the volume of {n} slices of {_rc(h, w)}",
            "use a smaller volume, or set SYNXRAY_MEMORY_LIMIT if it fits",
        )
    else:
        data = _interp_slices(data, u)
        if not raw.is_hu:
            data = np.clip(np.rint(data), 0, 255).astype(np.uint8)

    # 3. reorientation to the requested view
    data, perm = _to_view(data, raw.directions, view, meta, path)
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


def _slice_samples(data, is_hu, sp, positions, insert, resample, meta, path):
    """Fractional slice indices to interpolate at (``None``: keep the slices), ``sp[0]`` set to their spacing.

    ``insert`` slices between neighbours (even gaps only), ``resample="isotropic"`` (the in-plane
    spacing from the first position to the last), else the slices as they are (even gaps only).
    Each output size is checked against the memory and voxel limits first.
    """
    n, h, w = data.shape
    gaps = np.diff(positions)
    uniform = bool(np.all(np.abs(gaps - np.median(gaps)) <= max(1e-3, 0.01 * abs(np.median(gaps)))))
    if insert is not None:
        if not uniform:
            raise ValueError(
                f"{path}: slice gaps vary ({gaps.min():.4g} to {gaps.max():.4g} mm), so an "
                "insertion count is ambiguous; use resample='isotropic' (CLI --resample isotropic)"
            )
        count = (n - 1) * (insert + 1) + 1
        _check_output_size(
            count,
            h,
            w,
            is_hu,
            data.nbytes,
            path,
            f"insert={insert} (CLI --insert {insert})",
            "insert fewer slices (a smaller --insert)",
        )
        u = np.arange(count, dtype=np.float64) / (insert + 1)
        sp[0] = float(sp[0]) / (insert + 1)
        meta["resample"] = f"insert {insert}"
    elif resample == "isotropic":
        target = min(sp[1], sp[2])
        length = float(positions[-1] - positions[0])
        if uniform and abs(sp[0] - target) <= 1e-6 * target:
            u = None
        else:
            count = length / target + 1.0
            _check_output_size(
                count,
                h,
                w,
                is_hu,
                data.nbytes,
                path,
                f"isotropic resampling of {_num(length)} mm of slices to {_num(target)} mm (the in-plane spacing)",
                "pass resample='none' (CLI --resample none), or a larger in-plane spacing (CLI --spacing DZ DY DX)",
            )
            count = int(math.floor(length / target + 1e-6)) + 1
            u = np.interp(positions[0] + np.arange(count) * target, positions, np.arange(n, dtype=np.float64))
            sp[0] = target
        meta["resample"] = "isotropic"
    else:
        if not uniform:
            raise ValueError(
                f"{path}: slice gaps vary ({gaps.min():.4g} to {gaps.max():.4g} mm); "
                "use resample='isotropic' (CLI --resample isotropic) to interpolate to even spacing"
            )
        u = None
        meta["resample"] = None
    return u


def _to_view(data, directions, view, meta, path):
    """``(data, perm)``: the volume reoriented to ``view`` (axis permutation ``perm``); records the axes in ``meta``."""
    if view == "slice":
        axes = None if directions is None else tuple(_axis_letter(directions[:, a]) for a in range(3))
        perm, flip, oblique = (0, 1, 2), (False, False, False), None
    else:
        if directions is None:
            raise ValueError(
                f"{path}: view {view!r} needs the patient orientation, which "
                f"{meta.get('format')} input lacks; use view='slice' and order the axes yourself"
            )
        perm, flip, oblique = _reorient_plan(directions, _VIEW_AXES[view])
        axes = _VIEW_AXES[view]
    data = _apply_plan(data, perm, flip)
    meta.update(view=view, axes=axes, obliquity_deg=oblique, permutation=perm, flipped=flip)
    return data, perm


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
        raise ValueError(
            f"{path} is a multi-frame DICOM; only series of single-frame slices are read "
            "(convert it to NIfTI, e.g. with dcm2niix)"
        )
    raise ValueError(f"{path} is a single DICOM image (one slice); pass the folder holding the whole series")


def load_ct(
    path, *, window=(-1000, 1000), resample="isotropic", insert=None, view="slice", series=None, spacing=None
) -> Volume:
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
        slice sizes, NaN values, complex or non-numeric voxel types, a missing
        decoder), geometry that is not finite or out of range (voxel spacing
        outside 1e-6..1000 mm, positions past 1e9 mm, orientations that are
        not unit vectors, rescales past float32), invalid options, and an
        interpolated volume whose size (computed before it is allocated)
        exceeds :func:`synxray._shared.memory.memory_limit` or the kernels'
        2**31 - 1 voxels; the message is one line naming the file, tag or
        option, the valid range and the fix.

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
            raise ValueError(
                f"{path!r} is the embedded phantom (one isotropic series of 1 mm voxels); "
                "drop the insert/series/spacing options"
            )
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
    from synxray.ct.phantom import PHANTOM_AXES, head_phantom

    window = _check_window(window)
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {', '.join(VIEWS)}")
    hu = head_phantom(size, hu=True)
    sp = (1.0, 1.0, 1.0) if fov_mm is None else tuple(float(fov_mm) / s for s in hu.shape)
    directions = np.array([_LPS[a] for a in PHANTOM_AXES]).T
    meta = {"format": "phantom", "path": f"phantom:{hu.shape[0]}", "direction_lps": directions.tolist()}
    raw = _Raw(hu, True, sp, None, directions, meta)
    return _finish(raw, window=window, resample=None, insert=None, view=view, spacing=None)

"""DICOM series reader: slices sorted along the slice normal, HU from the rescale tags."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synxray._shared.memory import check_claimed_size, check_memory
from synxray.ct._raw import (
    _HINT,
    MAX_POSITION_MM,
    MAX_SPACING_MM,
    SPACING_RANGE,
    _num,
    _nums,
    _Raw,
    _rc,
    _spacing_ok,
)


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
        raise ValueError(
            f"{path.name}: pydicom cannot decode the transfer syntax {ts.name} ({ts}); "
            "convert the series to an uncompressed syntax (e.g. gdcmconv --raw)"
        ) from None
    if not dec.is_available:
        options = "; ".join(dec.missing_dependencies) or "a pydicom pixel data plugin"
        raise ValueError(
            f"{path.name}: pixel data is compressed as {ts.name} and no decoder for it is installed; "
            f"install one of: {options}"
        )


def _dicom_pixels(ds, path: Path) -> np.ndarray:
    _dicom_decoder_check(ds, path)
    try:
        arr = ds.pixel_array
    except MemoryError:
        raise  # not a damaged file: the CLI reports the memory limit
    except Exception as exc:  # pydicom raises many kinds for broken data
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(
            f"cannot decode the pixel data of {path} ({msg}); the file is truncated or corrupt, replace or remove it"
        ) from None
    if arr.ndim != 2:
        raise ValueError(
            f"{path.name}: pixel data has shape {arr.shape}, expected one 2-D gray slice per file "
            "(multi-frame and colour DICOM are not supported; convert to NIfTI, e.g. with dcm2niix)"
        )
    return arr


def _grid(ds, path: Path) -> tuple[int, int]:
    """``(Rows, Columns)`` of a slice header, each 1..65535 (a missing or zero size is a damaged file)."""
    try:
        rows, cols = int(ds.Rows), int(ds.Columns)
    except (AttributeError, TypeError, ValueError):
        raise ValueError(
            f"{path.name} has no valid Rows/Columns; it is truncated or corrupt, replace or remove it"
        ) from None
    if not (1 <= rows <= 65535 and 1 <= cols <= 65535):
        raise ValueError(f"{path.name} claims {_rc(rows, cols)}; DICOM sizes are 1..65535, the file is corrupt")
    return rows, cols


def _tag_numbers(ds, path: Path, tag: str, count: int, bound: float, what: str) -> np.ndarray:
    """The ``count`` numbers of DICOM ``tag`` as float64, each finite with magnitude at most ``bound``.

    Anything else (text, NaN, inf, 1e300, a wrong count) is one line naming the file, the tag and the range.
    """
    raw = getattr(ds, tag, None)
    try:
        values = [float(v) for v in (raw if isinstance(raw, (list, tuple)) or hasattr(raw, "__len__") else [raw])]
    except (TypeError, ValueError, OverflowError):
        values = None
    if isinstance(raw, (str, bytes)) or values is None or len(values) != count:
        shown = "missing" if raw is None else repr(raw)[:60]
        raise ValueError(f"{path.name}: {tag} is {shown}, not {count} numbers ({what}); fix or remove the file")
    arr = np.array(values, dtype=np.float64)
    if not (np.isfinite(arr).all() and float(np.abs(arr).max()) <= bound):
        raise ValueError(
            f"{path.name}: {tag} {_nums(arr)} is out of range; {what} must be finite with magnitude at most "
            f"{bound:g}; fix or remove the file"
        )
    return arr


def _orientation(ds, path: Path) -> np.ndarray:
    """ImageOrientationPatient as 6 floats: two unit vectors (row, column) at a right angle (within 1e-2)."""
    iop = _tag_numbers(ds, path, "ImageOrientationPatient", 6, 1.01, "two LPS unit vectors")
    r, c = iop[:3], iop[3:]
    nr, nc = float(np.linalg.norm(r)), float(np.linalg.norm(c))
    if not (abs(nr - 1) <= 1e-2 and abs(nc - 1) <= 1e-2 and abs(float(r @ c)) <= 1e-2):
        raise ValueError(
            f"{path.name}: ImageOrientationPatient {_nums(iop)} is not two perpendicular unit vectors "
            f"(lengths {_num(nr)} and {_num(nc)}, cosine {_num(float(r @ c))}); fix or remove the file"
        )
    return iop


def _check_claims(items, size, uid) -> None:
    """Refuse headers that claim more pixel data than their files hold, or a volume over the memory limit.

    Uncompressed slices must hold ``Rows * Columns * BitsAllocated / 8`` bytes
    (a compressed slice may be smaller than its pixels, so only the memory
    limit bounds it).  The volume needs ``4 n h w`` bytes of float32 HU, plus
    one float64 slice while it is rescaled.
    """
    rows, cols = size
    n = len(items)
    check_memory(
        4.0 * n * rows * cols + 16.0 * rows * cols,
        f"series {uid or '<no UID>'} ({n} slices of {_rc(rows, cols)})",
        "the headers claim more than this machine can hold; check the files, or set "
        "SYNXRAY_MEMORY_LIMIT if they are real",
    )
    for p, ds in items:
        ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        if ts is not None and ts.is_compressed:
            continue
        bits = int(getattr(ds, "BitsAllocated", 16) or 16)
        samples = int(getattr(ds, "SamplesPerPixel", 1) or 1)
        need = rows * cols * samples * max(1, bits) // 8
        check_claimed_size(p, need, p.stat().st_size, f"{_rc(rows, cols)} of {bits}-bit pixels")


#: Largest |HU| a rescale may produce (float32's range; real CT spans about -1024..30000).
MAX_HU = float(np.finfo(np.float32).max)


def _rescale(ds, path: Path, tag: str, default: float) -> float:
    """``RescaleSlope`` / ``RescaleIntercept`` of a slice (``default`` when absent or zero-length), finite."""
    raw = getattr(ds, tag, None)
    if raw is None or (isinstance(raw, str) and not raw.strip()):
        return default
    value = float(_tag_numbers(ds, path, tag, 1, MAX_HU, "a rescale")[0])
    return value or default  # a zero slope reads as 1, as before


def _read_dicom_folder(folder: Path, series) -> _Raw:
    groups, skipped = _scan_folder(folder)
    uid, items = _pick_series(folder, groups, series)
    p0, ds0 = items[0]
    size0 = _common_grid(items, uid)
    items, positions, directions, sorted_by, tilt, dz = _order_slices(items, uid)
    ps = _pixel_spacing(ds0, p0, uid)
    # before any pixel is decoded: what the headers claim against the files and the memory limit
    _check_claims(items, size0, uid)
    hu = _hu_volume(items, size0)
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


def _scan_folder(folder: Path):
    """``(groups, skipped)``: the headers of the folder's image files by series UID
    (``[(path, dataset), ...]``) and the names of the files passed over (not images, not DICOM)."""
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
        except MemoryError:
            raise
        except InvalidDicomError:
            if p.suffix.lower() == ".dcm":
                raise ValueError(
                    f"{p} is not a readable DICOM file (truncated or corrupt); replace or remove it"
                ) from None
            skipped.append(p.name)
            continue
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(
                f"cannot read DICOM file {p} ({msg}); it is truncated or corrupt, replace or remove it"
            ) from None
        sop = getattr(ds, "SOPClassUID", None) or getattr(
            getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None
        )
        sop_name = getattr(sop, "name", "") or ""
        if "PixelData" not in ds:
            if "Image Storage" in sop_name:
                raise ValueError(
                    f"{p} is a {sop_name} file without pixel data: it is truncated or corrupt, replace or remove it"
                )
            skipped.append(p.name)  # DICOMDIR, structured reports, ...
            continue
        groups.setdefault(str(getattr(ds, "SeriesInstanceUID", "") or ""), []).append((p, ds))
    if not groups:
        shown = ", ".join(skipped[:3]) + (", ..." if len(skipped) > 3 else "")
        raise ValueError(f"{folder} holds no DICOM image files ({len(files)} files checked: {shown}); {_HINT}")
    return groups, skipped


def _pick_series(folder: Path, groups: dict, series):
    """``(uid, items)``: the series asked for (or the only one), with at least 2 single-frame slices."""

    def describe(uid):
        ds0 = groups[uid][0][1]
        desc = str(getattr(ds0, "SeriesDescription", "") or "").strip()
        return f"{uid or '<no UID>'} ({len(groups[uid])} files, {getattr(ds0, 'Modality', '?')}{', ' + desc if desc else ''})"

    if series is None:
        if len(groups) > 1:
            listing = "; ".join(describe(u) for u in sorted(groups))
            raise ValueError(
                f"{folder} holds {len(groups)} DICOM series: {listing}; pick one with series=UID (CLI --series UID)"
            )
        uid = next(iter(groups))
    else:
        uid = str(series)
        if uid not in groups:
            listing = "; ".join(describe(u) for u in sorted(groups))
            raise ValueError(f"series {uid} is not in {folder}; it holds: {listing}")
    items = groups[uid]
    if len(items) < 2:
        raise ValueError(
            f"{folder}: series {uid or '<no UID>'} has a single image ({items[0][0].name}); "
            "a CT volume needs at least 2 slices, pass the folder of the whole series"
        )
    for p, ds in items:
        if int(getattr(ds, "NumberOfFrames", 1) or 1) > 1:
            raise ValueError(
                f"{p.name} is a multi-frame DICOM; only series of single-frame slices are read "
                "(convert it to NIfTI, e.g. with dcm2niix)"
            )
    return uid, items


def _common_grid(items, uid):
    """The ``(rows, columns)`` every slice of the series has."""
    # one grid for all slices
    p0, ds0 = items[0]
    size0 = _grid(ds0, p0)
    for p, ds in items[1:]:
        size = _grid(ds, p)
        if size != size0:
            raise ValueError(
                f"unequal slice sizes in series {uid}: {p0.name} is {_rc(*size0)} but "
                f"{p.name} is {_rc(*size)}; remove the odd slices or split the series"
            )
    return size0


def _order_slices(items, uid):
    """``(items, positions, directions, sorted_by, tilt, dz)``: the slices ordered along the slice normal.

    By ``ImagePositionPatient`` where every slice has it and ``ImageOrientationPatient``
    (positions in mm along the normal, the LPS directions of the axes, the gantry tilt in
    degrees, ``dz`` the median gap), else by ``InstanceNumber`` with the slice gap from the tags
    (positions, directions and tilt ``None``).
    """
    p0, ds0 = items[0]
    # order the slices along the slice normal
    has_geometry = all("ImagePositionPatient" in ds and "ImageOrientationPatient" in ds for _, ds in items)
    directions = None
    positions = None
    if has_geometry:
        iop = _orientation(ds0, p0)
        for p, ds in items[1:]:
            if not np.allclose(_orientation(ds, p), iop, atol=1e-4):
                raise ValueError(
                    f"slices of series {uid} have different orientations ({p0.name} vs {p.name}); split the series"
                )
        row_dir, col_dir = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
        normal = np.cross(row_dir, col_dir)
        ipp = np.array(
            [_tag_numbers(ds, p, "ImagePositionPatient", 3, MAX_POSITION_MM, "positions in mm") for p, ds in items]
        )
        pos = ipp @ normal
        order = np.argsort(pos, kind="stable")
        items = [items[i] for i in order]
        positions = pos[order]
        dup = np.flatnonzero(np.diff(positions) < 1e-3)
        if dup.size:
            a, b = items[dup[0]][0].name, items[dup[0] + 1][0].name
            raise ValueError(
                f"{a} and {b} lie at the same slice position ({_num(positions[dup[0]])} mm) in series "
                f"{uid}: the folder mixes repeated acquisitions; keep one file per position"
            )
        directions = np.stack([normal, col_dir, row_dir], axis=1)
        sorted_by = "ImagePositionPatient"
        # gantry tilt: slice origins drift across the slice plane
        drift = ipp[order] - ipp[order][0]
        along = np.outer(positions - positions[0], normal)
        tilt = float(
            np.degrees(np.arctan2(np.linalg.norm((drift - along)[-1]), max(1e-9, positions[-1] - positions[0])))
        )
        dz = float(np.median(np.diff(positions)))
    elif all("InstanceNumber" in ds for _, ds in items):
        items.sort(key=lambda it: int(it[1].InstanceNumber))
        sorted_by = "InstanceNumber"
        tilt = None
        tag = "SpacingBetweenSlices" if getattr(ds0, "SpacingBetweenSlices", None) else "SliceThickness"
        if getattr(ds0, tag, None) is None:
            raise ValueError(f"series {uid} has no slice positions or slice spacing; pass spacing=(dz, dy, dx) in mm")
        dz = float(_tag_numbers(ds0, p0, tag, 1, MAX_SPACING_MM, "a slice gap in mm")[0])
        if not _spacing_ok(dz):
            raise ValueError(
                f"{p0.name}: {tag} {_num(dz)} mm is out of range; a slice gap must be in {SPACING_RANGE}; "
                "fix the file or pass spacing=(dz, dy, dx) in mm (CLI --spacing)"
            )
    else:
        raise ValueError(
            f"cannot order the slices of series {uid}: ImagePositionPatient and InstanceNumber "
            "are missing; pass a .npy volume with spacing instead"
        )
    return items, positions, directions, sorted_by, tilt, dz


def _pixel_spacing(ds0, p0, uid):
    """Row and column spacing (mm) from ``PixelSpacing``, each within :data:`SPACING_RANGE`."""
    if getattr(ds0, "PixelSpacing", None) is None:
        raise ValueError(f"series {uid} has no PixelSpacing; pass spacing=(dz, dy, dx) in mm (CLI --spacing)")
    ps = _tag_numbers(ds0, p0, "PixelSpacing", 2, MAX_SPACING_MM, "row and column spacing in mm")
    if not all(_spacing_ok(v) for v in ps):
        raise ValueError(
            f"{p0.name}: PixelSpacing {_nums(ps)} mm is out of range; each must be in {SPACING_RANGE}; fix the "
            "file or pass spacing=(dz, dy, dx) in mm (CLI --spacing)"
        )
    return ps


def _hu_volume(items, size0):
    """HU float32 ``(n, rows, columns)`` of the ordered slices, each with its own rescale."""
    hu = np.empty((len(items),) + size0, dtype=np.float32)
    for i, (p, ds) in enumerate(items):
        arr = _dicom_pixels(ds, p)
        slope = _rescale(ds, p, "RescaleSlope", 1.0)
        intercept = _rescale(ds, p, "RescaleIntercept", 0.0)
        with np.errstate(over="ignore", invalid="ignore"):
            hu[i] = arr.astype(np.float64) * slope + intercept
        if not np.isfinite(hu[i]).all():
            raise ValueError(
                f"{p.name}: RescaleSlope {_num(slope)} and RescaleIntercept {_num(intercept)} take pixels past "
                f"float32 HU (|HU| at most {_num(MAX_HU)}); fix the rescale tags or remove the file"
            )
    return hu

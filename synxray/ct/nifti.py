"""NIfTI-1/2 reader (nibabel): voxel axes (k, j, i) as slice, row, column."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np

from synxray._shared.memory import check_claimed_size, check_memory
from synxray.ct._raw import MAX_POSITION_MM, SPACING_RANGE, _num, _nums, _Raw, _spacing_ok


def _stored_bytes(path: Path, offset: int, need: int) -> int:
    """Bytes of voxel data the file holds past ``offset``, counted up to ``need`` (gzip: decompressed, discarded)."""
    if not path.name.lower().endswith(".gz"):
        return max(0, path.stat().st_size - offset)
    got = 0
    try:
        with gzip.open(path, "rb") as f:
            f.seek(offset)  # decompresses and discards the header
            while got < need:
                block = f.read(min(1 << 22, need - got))
                if not block:
                    break
                got += len(block)
    except (OSError, EOFError, ValueError):
        pass  # a broken stream holds what was read before it broke
    return got


def _check_header(img, path: Path) -> None:
    """Refuse a header whose shape claims more voxels than the file holds or than memory allows.

    Checked before nibabel reads any voxel: the stored bytes (``prod(shape) *
    itemsize`` past ``vox_offset``) against the file, and the float32 copies the
    pipeline makes (``get_fdata`` and the transposed volume: ``8 + itemsize``
    bytes per voxel) against :func:`synxray._shared.memory.memory_limit`.
    """
    hdr = img.header
    shape = tuple(int(s) for s in img.shape)
    voxels = math.prod(shape)
    try:
        dtype = np.dtype(hdr.get_data_dtype())
        itemsize = int(dtype.itemsize)
        offset = int(hdr.get_data_offset())
    except Exception:
        raise ValueError(
            f"cannot read NIfTI file {path} (bad data type or offset in the header); the file is truncated or corrupt"
        ) from None
    if dtype.kind not in "iuf" or dtype.fields is not None:
        # complex voxels would lose their imaginary part, RGB ones their colour: neither is CT
        raise ValueError(
            f"{path}: NIfTI data type {dtype} is not a CT volume; save real numbers (e.g. int16 or float32 HU)"
        )
    dims = "x".join(str(s) for s in shape)
    check_memory(
        float(voxels) * (8 + itemsize),
        f"{path}: the NIfTI volume of {dims} voxels",
        "the header claims more than this machine can hold; check the file, or set SYNXRAY_MEMORY_LIMIT if it is real",
    )
    need = voxels * itemsize
    check_claimed_size(path, need, _stored_bytes(path, offset, need), f"{dims} voxels")


# ---------------------------------------------------------------------------
# NIfTI, NumPy, PNG/TIFF
# ---------------------------------------------------------------------------
def _read_nifti(path: Path) -> _Raw:
    import nibabel as nib

    try:
        img = nib.load(str(path))
    except MemoryError:
        raise
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read NIfTI file {path} ({msg}); the file is truncated or corrupt") from None
    _check_header(img, path)
    try:
        data = img.get_fdata(dtype=np.float32)
    except MemoryError:
        raise  # not a damaged file: the CLI reports the memory limit
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read NIfTI file {path} ({msg}); the file is truncated or corrupt") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(
            f"{path}: NIfTI image has shape {data.shape}; a 3-D CT volume is needed "
            "(split 4-D series into volumes first)"
        )
    if not np.isfinite(data).all():
        raise ValueError(
            f"{path} holds {int(np.count_nonzero(~np.isfinite(data)))} NaN/inf voxels; replace them "
            "(e.g. with -1000 HU) and save again"
        )
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.isfinite(affine).all():
        raise ValueError(
            f"{path}: the NIfTI affine holds NaN/inf ({_nums(affine[:3].ravel())}); fix the header (pixdim, qform/sform)"
        )
    m = affine[:3, :3]
    with np.errstate(over="ignore"):
        zooms = np.linalg.norm(m, axis=0)
    for axis, z in zip("ijk", zooms):
        if not _spacing_ok(z):
            raise ValueError(
                f"{path}: the NIfTI voxel size {_num(z)} mm along axis {axis} (from the affine) is out of range; "
                f"voxel sizes must be in {SPACING_RANGE}: fix the header (pixdim, qform/sform)"
            )
    offset_mm = affine[:3, 3]
    if float(np.abs(offset_mm).max()) > MAX_POSITION_MM:
        raise ValueError(
            f"{path}: the NIfTI origin {_nums(offset_mm)} mm (the affine's offset) is out of range; "
            f"positions must be at most {MAX_POSITION_MM:g} mm in magnitude: fix the header (qoffset, sform)"
        )
    ras = m / zooms
    if abs(np.linalg.det(ras)) < 1e-6:
        raise ValueError(f"{path}: the NIfTI affine is singular; fix the header (qform/sform)")
    lps = np.diag([-1.0, -1.0, 1.0]) @ ras  # NIfTI world is RAS+, DICOM's is LPS+
    # the file's own slice-axis-first order: voxel axes (k, j, i)
    vol = np.ascontiguousarray(np.transpose(data, (2, 1, 0)))
    directions = lps[:, [2, 1, 0]]
    meta = {"format": "nifti", "path": str(path), "affine": affine.tolist(), "direction_lps": directions.tolist()}
    return _Raw(vol, True, (float(zooms[2]), float(zooms[1]), float(zooms[0])), None, directions, meta)

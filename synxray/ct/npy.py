"""NumPy ``.npy`` volume reader: float HU or uint8 gray, ``[n, h, w]``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from synxray._shared.memory import check_claimed_size, check_memory
from synxray.ct._raw import _Raw


def _check_npy_header(path: Path) -> None:
    """Refuse, before reading the data, an array header claiming more than the file or memory holds."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
            offset = f.tell()
    except Exception:
        return  # not a plain .npy header: np.load below gives the one-line reason
    if dtype.hasobject or len(shape) != 3:
        return  # refused below with the reason
    _check_dtype(path, dtype)
    voxels = math.prod(int(s) for s in shape)
    dims = "x".join(str(s) for s in shape)
    # the array itself, then its float32 HU copy and the pipeline's gray and reoriented copies
    check_memory(
        float(voxels) * (dtype.itemsize + 9),
        f"{path}: the array of {dims} values",
        "the header claims more than this machine can hold; check the file, or set SYNXRAY_MEMORY_LIMIT if it is real",
    )
    check_claimed_size(path, voxels * dtype.itemsize, max(0, path.stat().st_size - offset), f"{dims} values")


def _check_dtype(path: Path, dtype: np.dtype) -> None:
    """Refuse a dtype that is not real numbers: bool, complex, timedelta64/datetime64, strings, records."""
    if dtype.kind not in "iuf" or dtype.fields is not None:
        # timedelta64 is a NumPy integer subtype, so the kind (not issubdtype) tells numbers apart
        raise ValueError(f"{path}: dtype {dtype} is not a volume; save uint8 gray or HU numbers (integers or floats)")


def _read_npy(path: Path) -> _Raw:
    _check_npy_header(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except MemoryError:
        raise  # not a damaged file: the CLI reports the memory limit
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"cannot read {path} as a NumPy array ({msg}); save it with numpy.save") from None
    if arr.ndim != 3:
        raise ValueError(f"{path}: array has shape {arr.shape}; a volume must be 3-D [n, h, w] (slice, row, column)")
    _check_dtype(path, arr.dtype)
    if arr.size == 0:
        raise ValueError(f"{path}: array of shape {arr.shape} is empty")
    if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(
            f"{path} holds {bad} NaN/inf values; replace them (e.g. numpy.nan_to_num(a, nan=-1000)) and save again"
        )
    is_hu = arr.dtype != np.uint8
    data = arr.astype(np.float32) if is_hu else np.ascontiguousarray(arr)
    meta = {"format": "npy", "path": str(path), "values": "HU" if is_hu else "gray"}
    return _Raw(data, is_hu, (1.0, 1.0, 1.0), None, None, meta)

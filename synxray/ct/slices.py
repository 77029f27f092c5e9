"""Folders of 8-bit PNG/TIFF slices, sorted by natural file-name order."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from synxray._shared.memory import check_memory
from synxray.ct._raw import _Raw, _rc

_SLICE_SUFFIXES = (".png", ".tif", ".tiff")


def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _check_slice_sizes(files: list) -> None:
    """The stack's size from the first image header (no pixel decoded) against the memory limit."""
    from synxray._shared.images import open_image_header

    h, w = open_image_header(files[0], "slice image")
    # uint8 slices, their stack, and the pipeline's float32 HU-free gray copies
    check_memory(
        3.0 * len(files) * h * w,
        f"{len(files)} slice images of {_rc(h, w)}",
        "use fewer or smaller slices, or set SYNXRAY_MEMORY_LIMIT",
    )


def _read_slices(folder: Path, files: list) -> _Raw:
    from PIL import Image

    files = sorted(files, key=lambda p: _natural_key(p.name))
    if len(files) < 2:
        raise ValueError(f"{folder} holds a single slice image ({files[0].name}); a volume needs at least 2 slices")
    _check_slice_sizes(files)
    slices = []
    for p in files:
        try:
            with Image.open(p) as im:
                if getattr(im, "n_frames", 1) > 1:
                    raise ValueError(f"{p.name} holds {im.n_frames} frames; pass one slice per file")
                mode = im.mode
                a = np.asarray(im)
        except (ValueError, MemoryError):
            raise
        except Exception as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"cannot read slice image {p} ({msg}); the file is truncated or corrupt") from None
        if mode in ("RGB", "RGBA"):
            if not (np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 0], a[..., 2])):
                raise ValueError(f"{p.name} is a colour image; slices must be 8-bit gray")
            a = a[..., 0]
        elif mode != "L":
            raise ValueError(
                f"{p.name} has image mode {mode}; slices must be 8-bit gray (mode L) "
                "-- export 8-bit slices, or load the DICOM series instead"
            )
        if slices and a.shape != slices[0].shape:
            raise ValueError(
                f"unequal slice sizes in {folder}: {files[0].name} is {_rc(*slices[0].shape)} but "
                f"{p.name} is {_rc(*a.shape)}"
            )
        slices.append(a)
    meta = {"format": "slices", "path": str(folder), "files": [p.name for p in files]}
    return _Raw(np.stack(slices).astype(np.uint8), False, (1.0, 1.0, 1.0), None, None, meta)

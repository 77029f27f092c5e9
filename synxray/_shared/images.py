"""Writing 2-D images (PNG, TIFF, NPY) atomically, and checking an output path before a long run."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from synxray._shared import atomic

__all__ = ["save_image", "check_output_path", "IMAGE_SUFFIXES", "open_image_header", "read_image"]

#: Output image formats of :func:`save_image`, by file suffix.
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy")


# ---------------------------------------------------------------------------
# input: the size a header claims is checked before any pixel is decoded
# ---------------------------------------------------------------------------
#: Bytes per pixel :func:`read_image` budgets: the decoded image, its float64 copy and one working copy.
_READ_BYTES_PER_PIXEL = 24


def _pil_open(path, what):
    from PIL import Image

    path = Path(os.fspath(path))
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such file")
    try:
        # PIL refuses more than 2 * Image.MAX_IMAGE_PIXELS (a decompression bomb) with its own error type,
        # turned into one line here; below that, the memory rule of open_image_header decides
        return Image.open(path)
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{what} {path} is not a readable image ({msg}); pass a PNG or TIFF file") from None


def open_image_header(path, what: str = "image") -> tuple[int, int]:
    """``(rows, columns)`` from an image file's header, refusing one over the memory limit; no pixel is decoded."""
    from synxray._shared.memory import check_memory

    with _pil_open(path, what) as im:
        w, h = im.size
        frames = int(getattr(im, "n_frames", 1) or 1)
    check_memory(
        float(_READ_BYTES_PER_PIXEL) * w * h * frames,
        f"{what} {path} ({h} rows x {w} columns{f' x {frames} frames' if frames > 1 else ''})",
        "pass a smaller image (a header that claims this from a small file is a decompression bomb)",
    )
    return h, w


def read_image(path, what: str = "image", *, gray: bool = False) -> np.ndarray:
    """Decode an image file after :func:`open_image_header` checked its claimed size.

    Returns the array as PIL gives it (``gray=True``: converted to 8-bit gray
    ``L``).  Every failure is one ``ValueError`` line naming ``what`` and the path.
    """
    open_image_header(path, what)
    try:
        with _pil_open(path, what) as im:
            return np.asarray(im.convert("L") if gray else im)
    except ValueError:
        raise
    except Exception as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{what} {path} cannot be decoded ({msg}); the file is truncated or corrupt") from None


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
    atomic.check_target(path, "output")  # a device, FIFO or link out of the folder: refused before any work
    return path


def save_image(path, image, *, invert: bool = False, durable: bool = True) -> Path:
    """Write one rendered view atomically (:mod:`synxray._shared.atomic`; the mode follows the umask).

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
        ``fsync`` before the rename (:func:`synxray._shared.atomic.open_atomic`);
        batch writers pass False and call :func:`synxray._shared.atomic.sync_files`.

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

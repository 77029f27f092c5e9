"""The raw volume every CT reader returns before the common pipeline of :mod:`synxray.ct.load`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Voxel spacing range in mm every input and ``spacing`` option must fall in (1 nm to 1 m): outside it a
#: file's header or an option is damaged, and derived sizes (slice counts, ray steps) stop making sense.
MIN_SPACING_MM = 1e-6
MAX_SPACING_MM = 1000.0
#: Largest magnitude of a patient position in mm (DICOM ImagePositionPatient, NIfTI offsets): 1000 km.
MAX_POSITION_MM = 1e9

_HINT = "pass a DICOM series folder, a .nii/.nii.gz or .npy file, or a folder of 8-bit PNG/TIFF slices"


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


def _rc(rows, cols) -> str:
    # "470x512" reads as width x height to many users: spell the axes out
    return f"{int(rows)} rows x {int(cols)} columns"


def _num(v) -> str:
    """A number for a message: at most 6 significant digits (1e+308, not 309 characters)."""
    try:
        return f"{float(v):.6g}"
    except OverflowError:  # an int past float's range: its order of magnitude
        return f"about {'-' if v < 0 else ''}1e+{int(abs(int(v)).bit_length() * math.log10(2))}"
    except (TypeError, ValueError):
        return repr(v)[:40]


def _nums(values) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def _spacing_ok(v) -> bool:
    """True for a finite voxel spacing in ``[MIN_SPACING_MM, MAX_SPACING_MM]`` mm."""
    try:
        v = float(v)
    except (TypeError, ValueError, OverflowError):
        return False
    # the bounds stored as float32 (NIfTI pixdim, affines) are 1e-7 off: they are in range
    return math.isfinite(v) and MIN_SPACING_MM * (1 - 1e-6) <= v <= MAX_SPACING_MM * (1 + 1e-6)


#: The valid spacing range, for messages.
SPACING_RANGE = f"[{MIN_SPACING_MM:g}, {MAX_SPACING_MM:g}] mm"

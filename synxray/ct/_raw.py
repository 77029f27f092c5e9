"""The raw volume every CT reader returns before the common pipeline of :mod:`synxray.ct.load`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

"""An embedded procedural head phantom, so the main job needs no download.

The phantom is laid out like the thesis's sagittal head series: axis 0 runs
from the patient's right to left, axis 1 top (superior) to bottom, axis 2
front (anterior) to back, so angles (0, 0) give a lateral view
(:data:`PHANTOM_AXES`; ``synxray.ct.load.phantom_volume`` reorients it to other
views).  It is left-right symmetric.  Tissue values are typical CT
numbers: air -1000 HU, soft tissue 40, brain 35, CSF 5, fat -90, cortical
bone 1000, cancellous bone 400, teeth 1800.
"""

from __future__ import annotations

import numpy as np

from synxray.ct.volume import hu_to_gray

__all__ = ["head_phantom", "smooth_phantom", "HEAD_ELLIPSOIDS", "PHANTOM_AXES"]

#: Patient direction each array axis points to (increasing index): left,
#: inferior, posterior -- a right-handed frame, like a left lateral radiograph.
PHANTOM_AXES = ("L", "I", "P")

# (name, HU, centre (rl, si, ap), semi-axes (rl, si, ap)) in units of half the
# volume size (rl < 0 is the patient's right); painted in order, later shapes
# overwrite earlier ones.
HEAD_ELLIPSOIDS = (
    ("scalp and face", 40.0, (0.0, 0.05, 0.0), (0.62, 0.86, 0.78)),
    ("subcutaneous fat", -90.0, (0.0, -0.12, 0.02), (0.60, 0.66, 0.73)),
    ("skull", 1000.0, (0.0, -0.12, 0.02), (0.58, 0.63, 0.71)),
    ("diploe", 400.0, (0.0, -0.12, 0.02), (0.555, 0.605, 0.685)),
    ("inner table", 1000.0, (0.0, -0.12, 0.02), (0.54, 0.59, 0.67)),
    ("brain", 35.0, (0.0, -0.12, 0.02), (0.52, 0.57, 0.65)),
    ("right ventricle", 5.0, (-0.1, -0.12, 0.05), (0.06, 0.16, 0.26)),
    ("left ventricle", 5.0, (0.1, -0.12, 0.05), (0.06, 0.16, 0.26)),
    ("skull base", 1000.0, (0.0, 0.42, 0.05), (0.40, 0.05, 0.45)),
    ("mandible", 1000.0, (0.0, 0.70, -0.30), (0.42, 0.10, 0.36)),
    ("oral cavity", 40.0, (0.0, 0.68, -0.30), (0.36, 0.07, 0.30)),
    ("teeth", 1800.0, (0.0, 0.62, -0.58), (0.30, 0.05, 0.06)),
    ("right maxillary sinus", -1000.0, (-0.2, 0.50, -0.45), (0.12, 0.08, 0.14)),
    ("left maxillary sinus", -1000.0, (0.2, 0.50, -0.45), (0.12, 0.08, 0.14)),
    ("frontal sinus", -1000.0, (0.0, -0.30, -0.66), (0.14, 0.07, 0.035)),
    ("nasal cavity", -1000.0, (0.0, 0.40, -0.62), (0.05, 0.12, 0.10)),
    ("right orbit", 10.0, (-0.24, 0.22, -0.58), (0.11, 0.10, 0.10)),
    ("left orbit", 10.0, (0.24, 0.22, -0.58), (0.11, 0.10, 0.10)),
    ("cervical spine", 700.0, (0.0, 0.80, 0.30), (0.10, 0.25, 0.10)),
    ("spinal canal", 5.0, (0.0, 0.80, 0.38), (0.04, 0.25, 0.03)),
)


def head_phantom(size=128, *, hu: bool = False) -> np.ndarray:
    """A deterministic head phantom.

    Parameters
    ----------
    size : int or (int, int, int)
        Volume shape ``(n, h, w)``; an int gives a cube.  Each axis at least 2.
    hu : bool
        Return float32 Hounsfield units instead of windowed gray values.

    Returns
    -------
    numpy.ndarray, shape (n, h, w)
        ``uint8`` gray (thesis window -1000..1000 HU), or float32 HU.
    """
    shape = (size,) * 3 if isinstance(size, (int, np.integer)) else tuple(int(s) for s in size)
    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"head_phantom size must be an int or 3 ints, each at least 2, got {size!r}")
    axes = [((np.arange(s, dtype=np.float32) + 0.5) / s) * 2.0 - 1.0 for s in shape]

    # windowing is elementwise, so gray output paints windowed values directly
    def paint(v):
        return np.float32(v) if hu else hu_to_gray(np.float32(v))

    out = np.full(shape, paint(-1000.0), dtype=np.float32 if hu else np.uint8)
    for _, value, centre, semi in HEAD_ELLIPSOIDS:
        value = paint(value)
        t = [((a - c) / r) ** 2 for a, c, r in zip(axes, centre, semi)]
        # a voxel inside has every per-axis term <= 1: paint only that bounding box
        box = []
        for ti in t:
            idx = np.flatnonzero(ti <= 1.0)
            box.append(slice(idx[0], idx[-1] + 1) if idx.size else slice(0, 0))
        t0, t1, t2 = (ti[b] for ti, b in zip(t, box))
        inside = (t0[:, None, None] + t1[None, :, None]) + t2[None, None, :] <= 1.0
        out[tuple(box)][inside] = value
    return out


#: Largest side of the fine phantom that :func:`smooth_phantom` averages from (512^3 uint8: 134 MB).
SMOOTH_FINE_MAX = 512


def smooth_phantom(size: int) -> np.ndarray:
    """The head phantom with partial-volume edges, uint8 ``[size, size, size]``.

    Each voxel is the mean of the ``f^3`` voxels of ``head_phantom(f * size)`` it covers
    (``f = 512 // size``, at most 4, at least 1), so an ellipsoid edge takes in-between gray
    values instead of a one-voxel staircase.  The staircase's integer chord lengths are what
    draws the concentric moire rings in every view of the binary phantom.
    """
    f = max(1, min(4, SMOOTH_FINE_MAX // size))
    if f == 1:
        return head_phantom(size)
    fine = head_phantom(size * f)
    acc = fine.reshape(size, f, size, f, size, f).sum(axis=(1, 3, 5), dtype=np.uint32)
    return ((acc + f**3 // 2) // f**3).astype(np.uint8)  # rounded mean

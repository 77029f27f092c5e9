"""Patient orientation: LPS direction letters, the named views and the axis permutation/flips that reach them."""

from __future__ import annotations

import itertools
import math

import numpy as np

__all__ = ["VIEWS"]

#: Accepted values of ``view``.
VIEWS = ("slice", "ap", "pa", "lateral", "axial")

# patient direction letters as LPS unit vectors
_LPS = {
    "L": (1.0, 0.0, 0.0),
    "R": (-1.0, 0.0, 0.0),
    "P": (0.0, 1.0, 0.0),
    "A": (0.0, -1.0, 0.0),
    "S": (0.0, 0.0, 1.0),
    "I": (0.0, 0.0, -1.0),
}
_VIEW_AXES = {
    "ap": ("A", "I", "L"),
    "pa": ("P", "I", "R"),
    "lateral": ("L", "I", "P"),
    "axial": ("I", "P", "L"),
}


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

"""Latent bugs in the dataset sources: ``fitted_shape`` never returned for a detector of 1 or 3 pixels.

The diagonal fit grows the pitch by 1 % until ``sqrt(sum((s - 1)^2)) <= S - 2``,
but every axis keeps at least 2 voxels, so for ``S < 4`` (``sqrt(3) > S - 2``)
the loop ran for ever (``S = 2`` divided by zero).  The recipes refuse such
sizes, but ``fitted_shape``, ``fit_volume`` and ``prepare_volumes`` are public.
"""

import math
import subprocess
import sys

import numpy as np
import pytest

from synxray.datasets.sources import fit_volume, fitted_shape


def test_tiny_diagonal_detector_is_refused_not_a_hang():
    # in a child process, so that a regression fails after 60 s instead of hanging the suite
    code = (
        "from synxray.datasets.sources import fitted_shape\n"
        "for s in (1, 2, 3):\n"
        "    try:\n"
        "        fitted_shape((4, 4, 4), (1.0, 1.0, 1.0), s)\n"
        "    except ValueError as e:\n"
        "        print('refused', s, e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    lines = out.stdout.splitlines()
    assert out.returncode == 0, out.stderr[-400:]
    assert [ln.split()[:2] for ln in lines] == [["refused", "1"], ["refused", "2"], ["refused", "3"]]
    assert "image_size must be an integer >= 4 for fit='diagonal'" in lines[0]


@pytest.mark.parametrize("bad", [0, -8, 64.0, True])
def test_bad_image_size_is_one_clear_error(bad):
    with pytest.raises(ValueError, match="image_size must be an integer"):
        fit_volume(np.zeros((4, 4, 4), np.uint8), (1, 1, 1), bad, "axis")


@pytest.mark.parametrize("size", [4, 5, 6, 9, 16, 64])
@pytest.mark.parametrize(
    "shape, spacing", [((4, 4, 4), (1, 1, 1)), ((133, 512, 512), (2.5, 0.703, 0.703)), ((2, 300, 7), (1, 1, 1))]
)
def test_smallest_diagonal_fits_obey_the_bound(size, shape, spacing):
    # the documented contract, checked directly: every view fits (diagonal of the voxel centres <= S - 2)
    out = fitted_shape(shape, spacing, size)
    assert min(out) >= 2 and math.sqrt(sum((s - 1) ** 2 for s in out)) <= size - 2


def test_diagonal_fit_of_a_cube_by_hand():
    # 100 mm cube, S = 64: pitch = sqrt(3) * 100 / 62 = 2.7936 mm, 100 / pitch = 35.80 -> 36 voxels per axis,
    # whose centre diagonal sqrt(3) * 35 = 60.6 <= 62
    assert fitted_shape((100, 100, 100), (1.0, 1.0, 1.0), 64) == (36, 36, 36)
    assert fitted_shape((4, 4, 4), (1.0, 1.0, 1.0), 4) == (2, 2, 2)  # the smallest size that has a fit

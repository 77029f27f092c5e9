"""Latent bug: ``PhysicsProjector.sweep`` reshaped every view's rays with the first view's detector.

Views of (4, 6) and (6, 4) pixels hold the same number of rays, so the
reshape passed and the second view came back as a (4, 6) image of scrambled
pixels without an error; other mixed shapes failed with a bare reshape error,
and an empty list with an IndexError.  (:class:`synxray.CarmProjector` checks
the shapes itself; the dataset builder and direct users call this class.)
"""

import numpy as np
import pytest

from synxray.carm.geometry import Geometry
from synxray.carm.physics import PhysicsProjector
from synxray.physics import Spectrum


@pytest.fixture(scope="module")
def proj():
    hu = np.random.default_rng(0).uniform(-1000, 1000, (6, 6, 6)).astype(np.float32)
    return PhysicsProjector(hu, (1.0, 1.0, 1.0), spectrum=Spectrum.monochromatic(60.0))


def _g(shape, primary):
    return Geometry(detector_shape=shape, pixel_pitch=(1.0, 1.0), projection="parallel", primary=primary)


@pytest.mark.parametrize("shapes", [[(4, 6), (6, 4)], [(4, 6), (5, 5)]])
def test_mixed_detector_shapes_are_refused(proj, shapes):
    # before the fix: (4, 6) + (6, 4) returned a (2, 4, 6) stack, its second view scrambled
    with pytest.raises(ValueError, match=r"same detector_shape, got \[\(4, 6\), \((6, 4|5, 5)\)\]"):
        proj.sweep([_g(s, 10.0 * i) for i, s in enumerate(shapes)])


def test_empty_and_wrong_types_are_refused(proj):
    with pytest.raises(ValueError, match="at least one geometry"):
        proj.sweep([])
    with pytest.raises(TypeError, match="synxray.carm.Geometry objects, got tuple"):
        proj.sweep([_g((4, 6), 0.0), (0.0, 0.0)])


def test_views_of_a_sweep_equal_the_views_alone(proj):
    # one shape, two poses: each view of the stack is the same view rendered on its own
    a, b = _g((6, 4), -30.0), _g((6, 4), 25.0)
    img, integ, L, names = proj.sweep([a, b])
    assert img.shape == (2, 6, 4) and L.shape == (2, len(names), 6, 4)
    for v, g in enumerate((a, b)):
        one = proj.sweep([g])
        assert np.array_equal(integ[v].numpy(), one[1][0].numpy())
        assert np.array_equal(L[v].numpy(), one[2][0].numpy())


def test_a_sweep_takes_an_iterator_of_geometries(proj):
    # path_lengths used to turn the iterator into a list of its own, so sweep's loop over the views
    # met a spent iterator
    a, b = _g((6, 4), -30.0), _g((6, 4), 25.0)
    ref = proj.sweep([a, b])
    got = proj.sweep(iter([a, b]))
    assert got[0].shape == (2, 6, 4)
    for x, y in zip(got[:3], ref[:3]):
        assert np.array_equal(x.numpy(), y.numpy())

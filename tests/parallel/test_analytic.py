"""Analytic phantoms and their exact reference, against closed forms and brute-force integration;
then the render modes (SPEC 5) against that reference."""

import math

import numpy as np
import pytest

import synxray
from synxray.parallel import analytic as an
from synxray.parallel.lut import LUT

LAM = 3.6
W_TAB = LUT().weights()


def _sphere(radius_vox, n, value, centre=(0.0, 0.0, 0.0)):
    """A sphere of ``radius_vox`` voxels on an n^3 cube (centre in voxels)."""
    half = n / 2.0
    return an.single_ellipsoid((radius_vox / half,) * 3, value, tuple(c / half for c in centre))


# -- closed forms ------------------------------------------------------------------


@pytest.mark.parametrize("n", [32, 33])
def test_sphere_chord_along_axis0(n):
    R, g = 11.3, 200
    img = an.reference_image(_sphere(R, n, g), (n, n, n), (0.0, 0.0), lam=LAM)
    x = np.arange(n) - (n - 1) / 2.0
    d2 = x[:, None] ** 2 + x[None, :] ** 2
    expect = LAM * W_TAB[g] * 2.0 * np.sqrt(np.maximum(R * R - d2, 0.0)) / n
    np.testing.assert_allclose(img, expect, rtol=1e-12, atol=1e-12)


def test_sphere_and_box_chord_on_the_45_degree_diagonal():
    # at (45, 0) the ray of bin (x', y' = 0) runs from edge to edge of the y-z square: chord n * sqrt(2)
    n, R, g = 40, 15.0, 230
    det = (n, 2 * n + 1)
    img, chord = an.reference_image(_sphere(R, n, g), (n, n, n), (45.0, 0.0), det, lam=LAM, return_chords=True)
    c0 = n  # y' = 0
    xp = np.arange(n) - (n - 1) / 2.0
    np.testing.assert_allclose(chord[:, c0], n * math.sqrt(2.0), rtol=1e-12)
    expect = LAM * W_TAB[g] * 2.0 * np.sqrt(np.maximum(R * R - xp**2, 0.0)) / (n * math.sqrt(2.0))
    np.testing.assert_allclose(img[:, c0], expect, rtol=1e-12, atol=1e-12)
    # a sphere centred in the box is rotation-invariant: the ellipsoid integral depends only on distance
    yp = np.arange(det[1]) - (det[1] - 1) / 2.0
    d2 = xp[:, None] ** 2 + yp[None, :] ** 2
    hit = chord > 0
    np.testing.assert_allclose(
        (img * chord)[hit], (LAM * W_TAB[g] * 2 * np.sqrt(np.maximum(R * R - d2, 0)))[hit], rtol=1e-10, atol=1e-9
    )


@pytest.mark.parametrize("angles", [(0.0, 0.0), (0.0, 90.0), (90.0, 0.0)])
def test_axis_aligned_ellipsoid_on_a_non_cubic_box(angles):
    # semi-axes in voxels a_z, a_x, a_y on shape (n, h, w); the ray direction and the two image axes
    # follow SPEC 2: (0, 0) rays along z (image rows x, cols y); (0, 90) rays along -x (rows z, cols y);
    # (90, 0) rays along y (rows x, cols -z)
    shape = (30, 44, 52)
    semi_vox = np.array([11.0, 17.5, 20.0])
    ph = an.single_ellipsoid(tuple(semi_vox / (np.array(shape) / 2.0)), 150)
    n, h, w = shape
    img, chord = an.reference_image(ph, shape, angles, (64, 64), lam=LAM, return_chords=True)
    u = np.arange(64) - 31.5
    r, c = np.meshgrid(u, u, indexing="ij")
    az, ax, ay = semi_vox
    if angles == (0.0, 0.0):
        t2, L, box = (
            (r / ax) ** 2 + (c / ay) ** 2,
            az,
            (np.abs(r) <= h / 2) & (np.abs(c) <= w / 2),
        )
        depth = n
    elif angles == (0.0, 90.0):
        t2, L, box = (r / az) ** 2 + (c / ay) ** 2, ax, (np.abs(r) <= n / 2) & (np.abs(c) <= w / 2)
        depth = h
    else:
        t2, L, box = (r / ax) ** 2 + (c / az) ** 2, ay, (np.abs(r) <= h / 2) & (np.abs(c) <= n / 2)
        depth = w
    np.testing.assert_array_equal(chord, np.where(box, depth, 0.0))
    expect = np.where(box, LAM * W_TAB[150] * 2 * L * np.sqrt(np.maximum(1 - t2, 0)) / depth, 0.0)
    np.testing.assert_allclose(img, expect, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("angles", [(20.0, 0.0), (33.3, -71.2), (45.0, 45.0)])
def test_box_chords_integrate_to_the_box_volume(angles):
    # Cavalieri: the chord integrated over the detector plane is the box volume; one bin is 1 voxel^2
    shape = (24, 30, 36)
    _, chord = an.reference_image(_sphere(3, 24, 10), shape, angles, (96, 96), return_chords=True)
    assert chord.min() == 0.0 and chord[0, 0] == 0.0
    assert abs(chord.sum() - np.prod(shape)) / np.prod(shape) < 0.01


# -- brute force -------------------------------------------------------------------


def _brute_force(phantom, shape, angles, det, bins, samples=300_000):
    """Midpoint-rule line integrals of w(g) and of the box indicator, with an error bound per ray.

    The bound counts the discontinuities the sampling sees (changes of g, the two box faces):
    each costs at most ``dt * max(w)`` in the numerator and ``dt`` in the chord.
    """
    origins, d = an.ray_origins(shape, angles, det)
    half = np.asarray(shape, float) / 2.0
    T = float(np.linalg.norm(half)) + 1.0
    dt = 2 * T / samples
    t = -T + (np.arange(samples) + 0.5) * dt
    out = []
    for r, c in bins:
        P = origins[r * det[1] + c][None, :] + t[:, None] * d[None, :]
        inside = np.all(np.abs(P) <= half, axis=1)
        if not inside.any():
            out.append((0.0, 0.0))
            continue
        g = an.gray_at(phantom, P[inside], shape)
        den = inside.sum() * dt
        num = W_TAB[g].sum() * dt
        jumps = int(np.count_nonzero(np.diff(g))) + 2
        tol = LAM * (jumps * dt * W_TAB.max() / den + 2 * dt * num / den**2) * 1.5
        out.append((LAM * num / den, tol))
    return out


@pytest.mark.parametrize("phantom", [an.shepp_logan_head(), an.embedded_head()], ids=["shepp-logan", "embedded-head"])
@pytest.mark.parametrize("angles", [(20.0, -10.0), (45.0, 0.0), (-63.0, 117.5)])
def test_reference_matches_brute_force_integration(phantom, angles):
    shape, det = (48, 56, 40), (80, 80)
    ref = an.reference_image(phantom, shape, angles, det, lam=LAM)
    rng = np.random.default_rng(7)
    rows = np.flatnonzero(ref.max(axis=1) > 0)
    bins = [(int(r), int(c)) for r in rng.choice(rows, 4) for c in [int(rng.choice(np.flatnonzero(ref[r] > 0)))]]
    bins.append((0, 0))  # a corner bin: misses the box, exactly 0
    for (r, c), (value, tol) in zip(bins, _brute_force(phantom, shape, angles, det, bins)):
        assert abs(ref[r, c] - value) <= tol, (r, c, ref[r, c], value, tol)
    assert ref[0, 0] == 0.0


def test_uniform_box_gives_lam_w_everywhere_at_any_angle():
    # an ellipsoid that contains the whole box makes g constant along every ray: I* = lam * w(g) exactly,
    # and the nearest-mode render of its voxelisation too (S / D is a mean of equal values)
    shape = (20, 24, 28)
    ph = an.single_ellipsoid((2.0, 2.0, 2.0), 190)
    vol = an.voxelize(ph, shape)
    assert (vol == 190).all()
    for angles in [(0.0, 0.0), (20.0, 0.0), (37.0, -52.0)]:
        ref, chord = an.reference_image(ph, shape, angles, (48, 48), lam=LAM, return_chords=True)
        np.testing.assert_allclose(ref[chord > 0], LAM * W_TAB[190], rtol=1e-14)
        assert (ref[chord == 0] == 0).all()
        img = synxray.render(vol, angles, backend="numba", detector_shape=(48, 48), lam=LAM).numpy()
        # the render's footprint is the box's shadow (up to its one-bin rim) and every bin in it is lam * w
        hit = img != 0
        inner = chord > 1.0
        assert hit[inner].mean() > 0.97 and not hit[chord == 0].any()
        np.testing.assert_allclose(img[hit], LAM * W_TAB[190], rtol=1e-6)


# -- voxelisation --------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(64, 64, 64), (40, 56, 48)])
def test_embedded_head_voxelizes_to_head_phantom(shape):
    vol = an.voxelize(an.embedded_head(), shape)
    ref = synxray.head_phantom(shape)
    # head_phantom tests membership in float32: a handful of surface voxels may round the other way
    assert np.count_nonzero(vol != ref) <= 1e-4 * vol.size


def test_voxelize_matches_point_test_at_voxel_centres():
    shape = (26, 31, 29)
    ph = an.shepp_logan_head()
    vol = an.voxelize(ph, shape)
    centres = np.stack(np.meshgrid(*[np.arange(s) - (s - 1) / 2.0 for s in shape], indexing="ij"), axis=-1)
    g = an.gray_at(ph, centres, shape)
    assert np.count_nonzero(vol != g) <= 2
    assert vol.dtype == np.uint8 and set(np.unique(vol)) <= {0, 50, 80, 90, 120, 160, 180, 210, 220, 255}


def test_voxelize_sphere_volume_and_subsamples():
    n, R = 48, 13.7
    ph = _sphere(R, n, 200)
    exact = 4.0 / 3.0 * math.pi * R**3
    centre = an.voxelize(ph, (n, n, n))
    assert abs(np.count_nonzero(centre) - exact) / exact < 0.01
    np.testing.assert_array_equal(an.voxelize(ph, (n, n, n), subsamples=1), centre)
    # partial-volume voxelisation: the mean gray is the volume fraction times 200, closer to exact
    pv = an.voxelize(ph, (n, n, n), subsamples=4)
    assert pv.max() == 200 and len(np.unique(pv)) > 10
    assert abs(pv.sum(dtype=np.int64) / 200.0 - exact) / exact < 0.002


def test_invalid_inputs_raise():
    with pytest.raises(ValueError):
        an.Ellipsoid((0, 0, 0), (1, 0, 1), 10)
    with pytest.raises(ValueError):
        an.Ellipsoid((0, 0, 0), (1, 1, 1), 10.5)
    with pytest.raises(ValueError):
        an.Phantom((an.Ellipsoid((0, 0, 0), (1, 1, 1), -10),), rule="paint")
    with pytest.raises(ValueError):
        an.Phantom((an.Ellipsoid((0, 0, 0), (1, 1, 1), 10),), rule="max")
    with pytest.raises(ValueError):
        an.voxelize(an.shepp_logan_head(), (8, 8, 8), subsamples=0)


# -- the projector against the reference ---------------------------------------------


def _lopsided():
    """Off-centre ellipsoids on every axis, no mirror symmetry: a wrong sign shows."""
    E = an.Ellipsoid
    return an.Phantom(
        (
            E((0.1, -0.05, 0.08), (0.7, 0.6, 0.75), 130, 20.0, 0),
            E((0.35, 0.2, -0.3), (0.25, 0.15, 0.2), 100, 35.0, 2),
            E((-0.3, -0.35, 0.25), (0.12, 0.3, 0.1), 120, 0.0, 0),
            E((0.0, 0.3, 0.4), (0.5, 0.08, 0.12), -80, -15.0, 1),
        ),
        rule="add",
    )


N = 64
SHAPE = (N, N, N)
DET = (96, 96)  # keeps oblique views of the 64^3 box uncropped


@pytest.fixture(scope="module")
def sl_volume():
    return an.voxelize(an.shepp_logan_head(), SHAPE)


def _rmse(img, ref, chord):
    e = np.clip(np.asarray(img, np.float64), 0, 255) - np.clip(ref, 0, 255)
    return float(np.sqrt(np.mean(e[chord > 0] ** 2)))


@pytest.mark.parametrize("angles", [(20.0, -10.0), (0.0, 90.0), (90.0, 0.0), (45.0, 30.0)])
def test_nearest_render_agrees_with_reference_and_not_with_confusable_angles(angles):
    # a wrong sign or a swapped axis in either convention would make the reference of some other
    # angle pair fit the render better than the reference of the same angles
    ph = _lopsided()
    vol = an.voxelize(ph, SHAPE)
    img = synxray.render(vol, angles, backend="numba", detector_shape=DET, lam=LAM).numpy()
    ref, chord = an.reference_image(ph, SHAPE, angles, DET, lam=LAM, return_chords=True)
    own = _rmse(img, ref, chord)
    assert own < 5.0
    tx, ty = angles
    for other in {(-tx, ty), (tx, -ty), (ty, tx), (tx + 180.0, ty)} - {(tx, ty)}:
        ref2, chord2 = an.reference_image(ph, SHAPE, other, DET, lam=LAM, return_chords=True)
        assert own < 0.5 * _rmse(img, ref2, chord2), other


OBLIQUE = [(20.0, 0.0), (45.0, 0.0)]


def _mode_rmse(vol, angles, backend="numba", **mode):
    ref, chord = an.reference_image(an.shepp_logan_head(), SHAPE, angles, DET, lam=LAM, return_chords=True)
    img = synxray.render(vol, angles, backend=backend, detector_shape=DET, lam=LAM, **mode)
    return _rmse(img.cpu().numpy(), ref, chord)


@pytest.mark.parametrize("backend", ["numba", "warp"])
@pytest.mark.parametrize("angles", OBLIQUE + [(30.0, 15.0)])
def test_bilinear_beats_nearest_at_oblique_angles(sl_volume, angles, backend):
    # measured on this phantom: about 9.4 -> 7.4 at 20 degrees, 7.8 -> 7.1 at 45 (gray levels)
    nearest = _mode_rmse(sl_volume, angles, backend, splat="nearest")
    bilinear = _mode_rmse(sl_volume, angles, backend, splat="bilinear")
    assert bilinear < 0.97 * nearest, (nearest, bilinear)


def test_bilinear_equals_nearest_on_axis_aligned_views(sl_volume):
    # at multiples of 90 degrees with H = h, W = w every voxel centre sits on a bin centre
    for angles in [(0.0, 0.0), (90.0, 0.0), (0.0, 90.0)]:
        a = synxray.render(sl_volume, angles, backend="numba", splat="nearest").numpy()
        b = synxray.render(sl_volume, angles, backend="numba", splat="bilinear").numpy()
        np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("backend", ["numba", "warp"])
def test_error_shrinks_as_supersampling_grows(sl_volume, backend):
    # the voxelisation error (centre-sampled 64^3 volume) is a floor no projector removes, so the
    # gains are modest: measured mean RMSE over the views about 9.3, 7.7, 7.5 gray levels
    views = OBLIQUE + [(30.0, 15.0)]
    errs = {s: [_mode_rmse(sl_volume, a, backend, supersample=s) for a in views] for s in (1, 2, 3)}
    means = {s: float(np.mean(e)) for s, e in errs.items()}
    assert means[1] > means[2] > means[3], means
    assert all(e3 < e1 for e1, e3 in zip(errs[1], errs[3])), errs

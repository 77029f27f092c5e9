"""Numba ray kernel (issue 11) against the Warp kernel and the float64 NumPy reference, and ``backend="numba"``."""

import numpy as np
import pytest
import torch

from synxray.carm.geometry import Geometry
from synxray.carm.rays import RayProjector, geometry_rays, raycast
from synxray.kernels import ray_numba, ray_numpy, ray_warp

SPACING = (1.1, 0.8, 1.3)
SHAPE = (9, 11, 10)


def _rel(a, b):
    return float(np.abs(np.asarray(a, np.float64) - b).max() / np.abs(b).max())


def _warp(mu, o, d, method, step, box, fast=False, device="cpu"):
    from synxray._shared import devices

    wp = devices._wp()
    out = wp.empty(len(o), dtype=wp.float64, device=device)
    ray_warp.integrate(
        wp.array(mu, device=device),
        SPACING,
        wp.array(o, dtype=wp.vec3d, device=device),
        wp.array(d, dtype=wp.vec3d, device=device),
        method,
        step,
        box,
        out,
        fast=fast,
    )
    return out.numpy()


def _numba(mu, o, d, method, step, box, fast=False, threads=None):
    out = np.full(len(o), np.nan)
    ray_numba.integrate(mu, SPACING, o, d, method, step, box, out, threads=threads, fast=fast)
    return out


def _poses():
    ext = np.asarray(SHAPE) * np.asarray(SPACING)
    pitch = float(ext.max()) * 1.6 / 12
    return {
        "cone oblique": Geometry(
            detector_shape=(12, 14),
            pixel_pitch=(pitch, pitch),
            sid=80.0,
            sdd=130.0,
            primary=33.0,
            secondary=-17.0,
            inplane=8.0,
            principal_point=(1.5, -2.0),
        ),
        "cone lateral": Geometry(
            detector_shape=(10, 12), pixel_pitch=(pitch, pitch), sid=60.0, sdd=110.0, primary=90.0
        ),
        "parallel oblique": Geometry(
            detector_shape=(12, 14),
            pixel_pitch=(pitch * 0.45, pitch * 0.45),
            primary=-61.0,
            secondary=22.0,
            projection="parallel",
            isocenter=(5.0, 4.5, 7.0),
        ),
        # rays along axis 0, at pixel positions that are not voxel planes
        "parallel along axis": Geometry(detector_shape=(12, 14), pixel_pitch=(0.93, 1.17), projection="parallel"),
        # a wide detector: the outer rays miss the volume box
        "cone missing": Geometry(
            detector_shape=(14, 16), pixel_pitch=(pitch, pitch), sid=70.0, sdd=120.0, primary=20.0, secondary=5.0
        ),
    }


def _volumes(rng):
    full = rng.uniform(0.0, 0.05, size=SHAPE).astype(np.float32)
    cropped = np.zeros(SHAPE, np.float32)  # non-zero only in a sub-box: the march box is smaller
    cropped[2:7, 3:9, 1:6] = rng.uniform(0.01, 0.05, size=(5, 6, 5))
    return {"random": full, "cropped": cropped}


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_numba_matches_warp_and_reference(method):
    """Every pose and volume: Numba = float64 NumPy reference = Warp to float64 rounding; support box = full box."""
    rng = np.random.default_rng(11)
    full_box = (np.zeros(3), np.asarray(SHAPE, np.float64))
    for vname, mu in _volumes(rng).items():
        box = ray_warp.support_box(mu, method)
        if vname == "cropped":
            assert (box[1] - box[0] < np.asarray(SHAPE)).all()
        for pname, g in _poses().items():
            o, d = (x.numpy() for x in geometry_rays(g, SHAPE, SPACING))
            ref = ray_numpy.integrate(mu, SPACING, o, d, method, 0.3)
            t0, t1 = ray_numpy.box_chord(o, d, -0.5 * np.asarray(SPACING), (np.asarray(SHAPE) - 0.5) * SPACING)
            inbox = t1 > t0
            assert (ref > 0).mean() > 0.05 and (ref > 0).sum() > 10, (vname, pname, "geometry misses the volume")
            assert inbox.mean() < (0.8 if pname == "cone missing" else 1.01), pname
            got = _numba(mu, o, d, method, 0.3, box)
            assert _rel(got, ref) < 1e-12, (vname, pname, _rel(got, ref))
            assert np.all(got[~inbox] == 0.0), (vname, pname)  # rays that miss the box give exactly 0
            # the march box only skips zeros: trilinear keeps its sample positions (identical), Siddon
            # starts its plane walk elsewhere (rounding)
            whole = _numba(mu, o, d, method, 0.3, full_box)
            if method == "trilinear":
                np.testing.assert_array_equal(whole, got)
            else:
                np.testing.assert_allclose(whole, got, rtol=1e-13, atol=1e-16)
            assert _rel(got, _warp(mu, o, d, method, 0.3, box)) < 1e-12, (vname, pname)


def test_fast_trilinear_matches_warp_fast():
    """float32 positions and interpolation: the same arithmetic as Warp's trilinear-fast, within 1e-6 of float64."""
    rng = np.random.default_rng(12)
    for mu in _volumes(rng).values():
        box = ray_warp.support_box(mu, "trilinear")
        for pname, g in _poses().items():
            o, d = (x.numpy() for x in geometry_rays(g, SHAPE, SPACING))
            ref = ray_numpy.integrate(mu, SPACING, o, d, "trilinear", 0.3)
            got = _numba(mu, o, d, "trilinear", 0.3, box, fast=True)
            assert 1e-12 < _rel(got, ref) < 1e-6, pname  # float32: close, and not the float64 path
            assert _rel(got, _warp(mu, o, d, "trilinear", 0.3, box, fast=True)) < 1e-6, pname


def test_rays_inside_voxel_planes_and_one_voxel_axes():
    """Rays along axis 2 lying in voxel planes, on a volume one voxel thick: Numba = NumPy reference = the sums."""
    rng = np.random.default_rng(13)
    mu = rng.uniform(0.0, 0.05, size=(1, 6, 7)).astype(np.float32)
    sp = SPACING
    full = (np.zeros(3), np.asarray(mu.shape, np.float64))
    # voxel-edge rows u = 2 and 3 (interior planes), 4.5 (a voxel centre) and 6 (the far face of the box)
    u = np.array([2.0, 3.0, 4.5, 6.0])
    o = np.stack([np.zeros(4), (u - 0.5) * sp[1], np.full(4, -5.0)], axis=1)
    d = np.tile([0.0, 0.0, 1.0], (4, 1))
    for method in ("siddon", "trilinear"):
        ref = ray_numpy.integrate(mu, sp, o, d, method, 0.2)
        np.testing.assert_allclose(_numba(mu, o, d, method, 0.2, full), ref, rtol=1e-12, atol=0)
    # half-open voxels: a ray in plane u = 2 takes row 2, the far face none; trilinear holds the last row
    row = mu[0].astype(np.float64).sum(axis=1) * sp[2]
    np.testing.assert_allclose(_numba(mu, o, d, "siddon", 0.2, full), [row[2], row[3], row[4], 0.0], rtol=1e-12)
    # (the midpoint rule of the piecewise-linear profile, exact integral row * s2, converges as step^2)
    np.testing.assert_allclose(_numba(mu, o, d, "trilinear", 0.01, full)[3], row[5], rtol=1e-5)


def test_threads_bit_identical_and_chunks():
    """1, 2 and 3 threads give bit-identical rays (each ray is one loop iteration)."""
    rng = np.random.default_rng(14)
    mu = rng.uniform(0, 0.05, (12, 13, 14)).astype(np.float32)
    g = Geometry(detector_shape=(40, 37), pixel_pitch=(0.6, 0.6), sid=60.0, sdd=100.0, primary=40.0)
    o, d = (x.numpy() for x in geometry_rays(g, mu.shape, SPACING))
    for method in ("siddon", "trilinear"):
        box = ray_warp.support_box(mu, method)
        one = _numba(mu, o, d, method, 0.4, box, threads=1)
        for t in (2, 3):
            assert np.array_equal(one, _numba(mu, o, d, method, 0.4, box, threads=t))


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_backend_numba_projector_matches_warp(method):
    """RayProjector(backend="numba"): the same images as Warp (sweep, pixel samples, HU input), and gradients work."""
    from synxray.carm.pose import Pose, render

    rng = np.random.default_rng(15)
    hu = rng.uniform(-1000.0, 1500.0, size=SHAPE).astype(np.float32)
    geoms = [g for g in _poses().values() if g.detector_shape == (12, 14)]
    nb_ = RayProjector(hu, spacing=SPACING, method=method, pixel_samples=2, backend="numba")
    wp_ = RayProjector(hu, spacing=SPACING, method=method, pixel_samples=2, backend="warp", device="cpu")
    assert (nb_.backend, nb_.device) == ("numba", "cpu")
    a, b = nb_.sweep(geoms).numpy(), wp_.sweep(geoms).numpy()
    assert a.max() > 0
    np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-7)
    one = raycast(hu, geoms[0], spacing=SPACING, method=method, backend="numba").numpy()
    np.testing.assert_allclose(
        one,
        RayProjector(hu, spacing=SPACING, method=method, device="cpu").integral(geoms[0]).numpy(),
        rtol=2e-6,
        atol=1e-7,
    )
    # the differentiable path runs the Warp kernels for a Numba projector too
    pose = Pose.from_geometry(geoms[0], nb_.shape, nb_.spacing, requires_grad=True)
    render(nb_, pose).sum().backward()
    g_nb = pose.primary.grad.clone()
    pose = Pose.from_geometry(geoms[0], wp_.shape, wp_.spacing, requires_grad=True)
    render(wp_, pose).sum().backward()
    assert torch.isfinite(g_nb) and float(g_nb) != 0.0
    assert float(g_nb) == float(pose.primary.grad)


def test_bad_inputs_rejected():
    mu = np.ones((3, 3, 3), np.float32)
    o = np.zeros((2, 3))
    d = np.tile([1.0, 0.0, 0.0], (2, 1))
    box = (np.zeros(3), np.full(3, 3.0))
    out = np.empty(2)
    for kw, match in [
        (dict(method="cone"), "unknown method"),
        (dict(step=0.0), "step must be"),
        (dict(mu=mu.astype(np.int16)), "mu must be"),
        (dict(origins=o.astype(np.float32)), "origins"),
        (dict(directions=d[:1]), "directions has 1 rays"),
        (dict(out=np.empty(3)), "out must be"),
        (dict(spacing=(1.0, 0.0, 1.0)), "spacing must be"),
    ]:
        args = (
            dict(
                mu=mu, spacing=(1.0, 1.0, 1.0), origins=o, directions=d, method="trilinear", step=0.5, box=box, out=out
            )
            | kw
        )
        with pytest.raises(ValueError, match=match):
            ray_numba.integrate(**args)
    with pytest.raises(ValueError, match="unknown backend"):
        RayProjector(mu=mu, backend="cuda")
    with pytest.raises(ValueError, match="runs on device 'cpu' only"):
        RayProjector(mu=mu, backend="numba", device="cuda:0")

"""Where voxels land and what they integrate to: the pinhole formula, magnification, the parallel limit, a
uniform box and exact chords of a ball, an in-plane turn.  Every test taking ``backend_device`` runs on Warp
(each device present) and on Numba."""

import math

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.projector import render_carm
from tests.carm.carm_reference import ball, centroid, pinhole, point_volume


@pytest.mark.parametrize("pose", ["ap", "primary90"])
def test_point_voxel_lands_where_the_pinhole_model_predicts(backend_device, pose):
    backend, device = backend_device
    shape, spacing = (9, 11, 13), (2.0, 1.0, 1.5)
    ijk = (7, 2, 10)
    vol = point_volume(shape, [ijk])
    det, pitch, pp, sid, sdd = (64, 72), (0.7, 0.9), (1.3, -2.1), 400.0, 1000.0
    primary, rot = (0.0, None) if pose == "ap" else (90.0, lambda x, y, z: (x, -z, y))  # Rx(90) written out
    g = Geometry(detector_shape=det, pixel_pitch=pitch, sid=sid, sdd=sdd, principal_point=pp, primary=primary)
    iso = [(n - 1) / 2 * s for n, s in zip(shape, spacing)]
    c = [i * s for i, s in zip(ijk, spacing)]
    want = pinhole(c, iso, sid, sdd, pitch, pp, det, rot)
    # bilinear splatting keeps the centroid exactly at the projected centre
    img = (
        render_carm(
            vol,
            g,
            model="attenuation",
            spacing=spacing,
            splat="bilinear",
            supersample=1,
            device=device,
            backend=backend,
        )
        .integral.cpu()
        .numpy()
    )
    np.testing.assert_allclose(centroid(img), want, atol=1e-4)
    # nearest splatting: the one pixel floor(row + 0.5), floor(col + 0.5)
    img = (
        render_carm(
            vol, g, model="attenuation", spacing=spacing, splat="nearest", supersample=1, device=device, backend=backend
        )
        .integral.cpu()
        .numpy()
    )
    assert np.count_nonzero(img) == 1
    assert np.unravel_index(np.argmax(img), img.shape) == tuple(int(math.floor(w + 0.5)) for w in want)


def test_magnification_is_sdd_over_sid_at_the_isocentre(backend_device):
    backend, device = backend_device
    # two voxels 10 mm apart along the rows, in the isocentre plane (slice 5 of 11)
    shape = (11, 21, 21)
    vol = point_volume(shape, [(5, 5, 10), (5, 15, 10)])
    sid, sdd, pitch = 500.0, 1250.0, 0.25
    g = Geometry(detector_shape=(128, 32), pixel_pitch=(pitch, pitch), sid=sid, sdd=sdd)
    img = render_carm(
        vol, g, model="attenuation", spacing=(1.0, 1.0, 1.0), supersample=1, device=device, backend=backend
    ).integral
    img = img.cpu().numpy()
    top, bottom = centroid(img[:64]), centroid(img[64:])
    sep_px = bottom[0] + 64 - top[0]
    assert sep_px * pitch == pytest.approx(10.0 * sdd / sid, rel=1e-6)


def test_large_source_distance_converges_to_the_parallel_projector(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom(40)
    angles = (20.0, -10.0)
    ref = synxray.render(vol, angles=angles, device=device, backend=backend).cpu().numpy()

    def cone(sid):
        g = Geometry(
            detector_shape=(40, 40), pixel_pitch=(1.0, 1.0), sid=sid, sdd=sid, primary=angles[0], secondary=angles[1]
        )
        return render_carm(vol, g, splat="nearest", device=device, backend=backend).image.cpu().numpy()

    # the thesis's nearest splat on both sides; perspective shift at sid = 1e8 is below 20 * 20 / 1e8 voxel: bins equal the parallel ones
    # (a bin flip needs a voxel within 4e-6 of a bin edge); tolerance = float32 summation order
    far = cone(1e8)
    np.testing.assert_allclose(far, ref, rtol=1e-5, atol=1e-4)
    errs = [np.abs(cone(s) - ref).mean() for s in (200.0, 2000.0, 20000.0)]
    assert errs[0] > errs[1] > errs[2] > np.abs(far - ref).mean()


def test_parallel_attenuation_of_a_uniform_box_is_mu_times_thickness(backend_device):
    backend, device = backend_device
    hu = np.full((10, 6, 7), 500.0, np.float32)  # mu = 0.02 * 1.5
    g = Geometry(detector_shape=(6, 7), pixel_pitch=(0.8, 1.2), projection="parallel")
    # voxel centres project onto pixel centres (pitch = spacing), so every bilinear weight is 1
    out = render_carm(
        hu, g, model="attenuation", spacing=(1.5, 0.8, 1.2), supersample=1, device=device, backend=backend
    )
    integral = out.integral.cpu().numpy()
    np.testing.assert_allclose(integral, 0.03 * 10 * 1.5, rtol=1e-5)  # 10 slices of 1.5 mm
    np.testing.assert_allclose(out.image.cpu().numpy(), np.exp(-integral), rtol=1e-6)


@pytest.mark.parametrize("shift", [-120.0, 0.0, 120.0])
def test_cone_line_integral_of_a_ball_matches_exact_chords_anywhere_along_the_beam(backend_device, shift):
    backend, device = backend_device
    n, R = 64, 28.0  # voxels of 1 mm, ball of radius 28 mm of water
    vol = ball(n, R)
    centre = np.full(3, (n - 1) / 2)
    # the ball moved toward the source (-) or the detector (+): magnification 2.9 .. 1.5
    sid, sdd = 300.0, 600.0
    iso = centre.copy()
    iso[0] -= shift  # the isocentre moves, so the ball sits at depth sid + shift
    g = Geometry(detector_shape=(96, 96), pixel_pitch=(1.6, 1.6), sid=sid, sdd=sdd, isocenter=tuple(iso))
    out = render_carm(vol, g, model="attenuation", supersample=3, device=device, backend=backend)
    got = out.integral.cpu().numpy().astype(np.float64)
    o, d = pixel_rays(g, vol.shape, (1.0, 1.0, 1.0))
    w = centre - o
    t = np.einsum("ijk,ijk->ij", w, d)
    dist2 = np.einsum("ijk,ijk->ij", w, w) - t * t
    chord = 2 * np.sqrt(np.clip(R * R - dist2, 0, None))
    want = 0.02 * chord
    core = dist2 < (0.8 * R) ** 2
    assert core.sum() > 200
    rel = np.abs(got[core] - want[core]) / want[core]
    # no bias with depth (mean ratio), small staircase error of the voxelised ball (median, max)
    assert abs(np.mean(got[core] / want[core]) - 1) < 0.005
    assert np.median(rel) < 0.01 and rel.max() < 0.06
    # far outside the ball nothing
    assert np.abs(got[dist2 > (R + 3) ** 2]).max() < 1e-6


def test_inplane_rotation_turns_the_image_about_the_principal_point(backend_device):
    backend, device = backend_device
    vol = point_volume((9, 21, 21), [(4, 4, 10)])  # 6 mm above the isocentre along the rows
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(0.5, 0.5), sid=300.0, sdd=600.0, inplane=90.0)
    img = render_carm(vol, g, model="attenuation", supersample=1, device=device, backend=backend).integral.cpu().numpy()
    # x'' = -y' = 0, y'' = x' = -6 mm; magnification 2 -> col 31.5 - 24
    np.testing.assert_allclose(centroid(img), (31.5, 31.5 - 24.0), atol=1e-4)

"""C-arm geometry and rendering, checked against independent references.

References: the pinhole formula written out here, exact chord lengths of
spheres and of the needle (closed form, or dense sampling), the parallel
projector of SPEC 2 (``synxray.render``), and a uniform box (mu times its
thickness).  Every test taking ``backend_device`` runs on Warp (each device
present) and on Numba.
"""

import json
import math

import numpy as np
import pytest

import synxray
from synxray.carm import Geometry, Needle, needle_chord, pixel_rays
from synxray.carm_render import CarmProjector, render_carm

AIR = -1000.0


def _point_volume(shape, voxels, hu=0.0):
    vol = np.full(shape, AIR, np.float32)
    for v in voxels:
        vol[v] = hu
    return vol


def _pinhole(c, iso, sid, sdd, pitch, pp, det, rot=None):
    """Continuous pixel (row, col) of CT-frame point ``c`` (mm), written from the module's stated conventions."""
    x, y, z = c[1] - iso[1], c[2] - iso[2], c[0] - iso[0]
    if rot is not None:
        x, y, z = rot(x, y, z)
    d = z + sid
    u, v = sdd * x / d, sdd * y / d
    return (u + pp[0]) / pitch[0] + (det[0] - 1) / 2, (v + pp[1]) / pitch[1] + (det[1] - 1) / 2


def _centroid(img):
    img = np.asarray(img, dtype=np.float64)
    r, c = np.indices(img.shape)
    s = img.sum()
    return (r * img).sum() / s, (c * img).sum() / s


@pytest.mark.parametrize("pose", ["ap", "primary90"])
def test_point_voxel_lands_where_the_pinhole_model_predicts(backend_device, pose):
    backend, device = backend_device
    shape, spacing = (9, 11, 13), (2.0, 1.0, 1.5)
    ijk = (7, 2, 10)
    vol = _point_volume(shape, [ijk])
    det, pitch, pp, sid, sdd = (64, 72), (0.7, 0.9), (1.3, -2.1), 400.0, 1000.0
    primary, rot = (0.0, None) if pose == "ap" else (90.0, lambda x, y, z: (x, -z, y))  # Rx(90) written out
    g = Geometry(detector_shape=det, pixel_pitch=pitch, sid=sid, sdd=sdd, principal_point=pp, primary=primary)
    iso = [(n - 1) / 2 * s for n, s in zip(shape, spacing)]
    c = [i * s for i, s in zip(ijk, spacing)]
    want = _pinhole(c, iso, sid, sdd, pitch, pp, det, rot)
    # bilinear splatting keeps the centroid exactly at the projected centre
    img = render_carm(vol, g, model="attenuation", spacing=spacing, splat="bilinear", supersample=1, device=device,
                      backend=backend).integral.cpu().numpy()
    np.testing.assert_allclose(_centroid(img), want, atol=1e-4)
    # nearest splatting: the one pixel floor(row + 0.5), floor(col + 0.5)
    img = render_carm(vol, g, model="attenuation", spacing=spacing, splat="nearest", supersample=1, device=device,
                      backend=backend).integral.cpu().numpy()
    assert np.count_nonzero(img) == 1
    assert np.unravel_index(np.argmax(img), img.shape) == tuple(int(math.floor(w + 0.5)) for w in want)


def test_magnification_is_sdd_over_sid_at_the_isocentre(backend_device):
    backend, device = backend_device
    # two voxels 10 mm apart along the rows, in the isocentre plane (slice 5 of 11)
    shape = (11, 21, 21)
    vol = _point_volume(shape, [(5, 5, 10), (5, 15, 10)])
    sid, sdd, pitch = 500.0, 1250.0, 0.25
    g = Geometry(detector_shape=(128, 32), pixel_pitch=(pitch, pitch), sid=sid, sdd=sdd)
    img = render_carm(vol, g, model="attenuation", spacing=(1.0, 1.0, 1.0), supersample=1, device=device,
                      backend=backend).integral
    img = img.cpu().numpy()
    top, bottom = _centroid(img[:64]), _centroid(img[64:])
    sep_px = bottom[0] + 64 - top[0]
    assert sep_px * pitch == pytest.approx(10.0 * sdd / sid, rel=1e-6)


def test_large_source_distance_converges_to_the_parallel_projector(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom(40)
    angles = (20.0, -10.0)
    ref = synxray.render(vol, angles=angles, device=device, backend=backend).cpu().numpy()

    def cone(sid):
        g = Geometry(detector_shape=(40, 40), pixel_pitch=(1.0, 1.0), sid=sid, sdd=sid, primary=angles[0],
                     secondary=angles[1])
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
    out = render_carm(hu, g, model="attenuation", spacing=(1.5, 0.8, 1.2), supersample=1, device=device,
                      backend=backend)
    integral = out.integral.cpu().numpy()
    np.testing.assert_allclose(integral, 0.03 * 10 * 1.5, rtol=1e-5)  # 10 slices of 1.5 mm
    np.testing.assert_allclose(out.image.cpu().numpy(), np.exp(-integral), rtol=1e-6)


def _ball(n, radius_vox, hu=0.0):
    c = (n - 1) / 2
    i, j, k = np.ogrid[:n, :n, :n]
    inside = (i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2 <= radius_vox**2
    return np.where(inside, np.float32(hu), np.float32(AIR))


@pytest.mark.parametrize("shift", [-120.0, 0.0, 120.0])
def test_cone_line_integral_of_a_ball_matches_exact_chords_anywhere_along_the_beam(backend_device, shift):
    backend, device = backend_device
    n, R = 64, 28.0  # voxels of 1 mm, ball of radius 28 mm of water
    vol = _ball(n, R)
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


def _needle_inside(p, hub, tip, r, tip_len):
    a = tip - hub
    L = np.linalg.norm(a)
    a = a / L
    s = (p - hub) @ a
    rad = np.linalg.norm((p - hub) - np.outer(s, a), axis=1)
    shaft = (s >= 0) & (s <= L - tip_len) & (rad <= r)
    cone = (s > L - tip_len) & (s <= L) & (rad <= r * (L - s) / max(tip_len, 1e-12))
    return shaft | cone


def test_needle_chord_matches_dense_sampling():
    rng = np.random.default_rng(5)
    hub, tip = np.array([3.0, -2.0, 1.0]), np.array([14.0, 6.0, -3.0])
    ndl = Needle(tuple(hub), tuple(tip), radius=1.5, tip_length=4.0)
    # rays aimed at random points near the needle, from random far origins
    targets = hub + rng.uniform(0, 1, (300, 1)) * (tip - hub) + rng.normal(0, 1.2, (300, 3))
    origins = targets + rng.normal(0, 1, (300, 3)) * 40
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    got = needle_chord(ndl, origins, dirs)
    step = 0.002
    ts = np.arange(-60, 60, step)  # about each target, which lies on its ray within ~30 mm of the needle
    want = np.array([_needle_inside(x + ts[:, None] * d, hub, tip, 1.5, 4.0).sum() * step
                     for x, d in zip(targets, dirs)])
    assert (want > 0).sum() > 150
    np.testing.assert_allclose(got, want, atol=3 * step)


def test_needle_appears_at_the_predicted_pixels(backend_device):
    backend, device = backend_device
    shape = (32, 32, 32)
    vol = np.full(shape, AIR, np.float32)
    sid, sdd, pitch = 400.0, 800.0, 0.5
    g = Geometry(detector_shape=(64, 96), pixel_pitch=(pitch, pitch), sid=sid, sdd=sdd)
    iso = np.full(3, 15.5)
    # a needle along the columns (axis 2) in the isocentre plane, 4.125 mm off along the rows
    hub = (15.5, 19.625, 4.0)
    tip = (15.5, 19.625, 24.0)
    ndl = Needle(hub, tip, radius=0.6, mu=0.25, tip_length=3.0)
    out = render_carm(vol, g, model="attenuation", needle=ndl, device=device, backend=backend)
    li = out.integral.cpu().numpy()
    row = _pinhole(hub, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[0]  # 8.25 mm at magnification 2: row 48
    c_hub = _pinhole(hub, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[1]
    c_tip = _pinhole(tip, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[1]
    rows = np.nonzero(li.max(axis=1) > 0)[0]
    # the shadow is the shaft's 1.2 mm width magnified to 2.4 mm = 4.8 pixels, centred on the predicted row
    assert abs(rows.mean() - row) < 0.1 and 4 <= len(rows) <= 6
    cols = np.nonzero(li.max(axis=0) > 0)[0]
    assert cols.min() == math.ceil(c_hub) and cols.max() == math.floor(c_tip)
    # central-ray-like pixel through the shaft: chord = 2 r (the ray crosses the axis)
    mid = int(round((c_hub + c_tip) / 2))
    assert row == 48.0 and li[48, mid] == pytest.approx(0.25 * 1.2, rel=1e-4)
    np.testing.assert_allclose(out.image.cpu().numpy(), np.exp(-li), rtol=1e-6)


def test_needle_composites_into_the_lut_image(backend_device):
    backend, device = backend_device
    vol = synxray.head_phantom(32)
    g = Geometry(detector_shape=(32, 32), pixel_pitch=(2.0, 2.0), sid=300.0, sdd=600.0)
    ndl = Needle((15.5, 2.0, 15.5), (15.5, 30.0, 15.5), radius=1.0, mu=0.5, tip_length=0.0)
    base = render_carm(vol, g, device=device, backend=backend).image.cpu().numpy()
    both = render_carm(vol, g, needle=ndl, device=device, backend=backend).image.cpu().numpy()
    o, d = pixel_rays(g, vol.shape, (1.0, 1.0, 1.0))
    t = np.exp(-0.5 * needle_chord(ndl, o, d))
    np.testing.assert_allclose(both, t * base + (1 - t) * 255.0, rtol=1e-5, atol=1e-3)
    assert (t < 0.9).sum() > 10


@pytest.mark.parametrize("projection", ["cone", "parallel"])
def test_geometry_json_round_trips(tmp_path, projection):
    g = Geometry(detector_shape=(300, 200), pixel_pitch=(0.31, 0.29), sid=812.5, sdd=1234.0, primary=-33.3,
                 secondary=17.0, inplane=5.5, principal_point=(1.25, -0.5), isocenter=(10.0, 20.5, 30.25),
                 projection=projection)
    path = tmp_path / "g.json"
    g.save(path)
    assert Geometry.load(path) == g
    d = json.loads(path.read_text())
    assert d["sid"] == 812.5 and d["detector_shape"] == [300, 200] and d["projection"] == projection
    assert Geometry.from_json(Geometry().to_json()) == Geometry()


def test_inplane_rotation_turns_the_image_about_the_principal_point(backend_device):
    backend, device = backend_device
    vol = _point_volume((9, 21, 21), [(4, 4, 10)])  # 6 mm above the isocentre along the rows
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(0.5, 0.5), sid=300.0, sdd=600.0, inplane=90.0)
    img = render_carm(vol, g, model="attenuation", supersample=1, device=device,
                      backend=backend).integral.cpu().numpy()
    # x'' = -y' = 0, y'' = x' = -6 mm; magnification 2 -> col 31.5 - 24
    np.testing.assert_allclose(_centroid(img), (31.5, 31.5 - 24.0), atol=1e-4)


def test_warp_and_numba_agree(device):
    hu = synxray.head_phantom(48, hu=True)
    g = Geometry(detector_shape=(50, 44), pixel_pitch=(1.7, 1.9), sid=200.0, sdd=380.0, primary=35.0,
                 secondary=-12.0, inplane=7.0, principal_point=(2.0, -3.0))
    for kw in (dict(model="lut"), dict(model="lut", splat="bilinear"),
               dict(model="attenuation", supersample=(1, 2, 1))):
        a = render_carm(hu, g, spacing=(1.0, 0.9, 1.1), device=device, backend="warp", **kw)
        b = render_carm(hu, g, spacing=(1.0, 0.9, 1.1), backend="numba", **kw)
        np.testing.assert_allclose(a.image.cpu().numpy(), b.image.numpy(), rtol=2e-5, atol=2e-4)
        if a.integral is not None:
            np.testing.assert_allclose(a.integral.cpu().numpy(), b.integral.numpy(), rtol=2e-5, atol=1e-6)


def test_resident_projector_sweep_matches_single_renders():
    hu = synxray.head_phantom(32, hu=True)
    g = Geometry(detector_shape=(40, 40), pixel_pitch=(1.5, 1.5), sid=250.0, sdd=500.0)
    geoms = [g.with_pose(a, 10.0) for a in (-30.0, 0.0, 45.0)]
    proj = CarmProjector(hu, model="attenuation", supersample="auto", backend="numba")
    stack = proj.sweep(geoms)
    assert tuple(stack.integral.shape) == (3, 40, 40)
    for v, gv in enumerate(geoms):
        np.testing.assert_array_equal(stack.integral[v].numpy(), proj.render(gv).integral.numpy())


@pytest.mark.parametrize("kwargs, match", [
    (dict(sid=0.0), "sid must be > 0"),
    (dict(sdd=-1.0), "sdd must be > 0"),
    (dict(detector_shape=(0, 10)), "detector_shape entries must be >= 1"),
    (dict(pixel_pitch=(1.0, float("nan"))), "pixel_pitch must be finite"),
    (dict(projection="fan"), "unknown projection 'fan'"),
    (dict(isocenter=(1.0, 2.0)), "isocenter must have 3 coordinates"),
])
def test_bad_geometry_raises_clear_value_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Geometry(**kwargs)


def test_bad_inputs_raise_clear_errors(tmp_path):
    hu = np.zeros((4, 4, 4), np.float32)
    g = Geometry(detector_shape=(4, 4))
    with pytest.raises(ValueError, match="unknown model 'xray'"):
        render_carm(hu, g, model="xray")
    with pytest.raises(ValueError, match="unknown splat 'cubic'"):
        render_carm(hu, g, splat="cubic")
    with pytest.raises(ValueError, match="spacing must be 3 positive numbers"):
        render_carm(hu, g, spacing=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="supersample must be"):
        render_carm(hu, g, supersample=0)
    with pytest.raises(ValueError, match="unknown backend"):
        render_carm(hu, g, backend="cuda")
    with pytest.raises(ValueError, match="NaN"):
        render_carm(np.full((2, 2, 2), np.nan, np.float32), g, model="attenuation")
    with pytest.raises(ValueError, match="3-D"):
        render_carm(np.zeros((4, 4), np.float32), g, model="attenuation")
    with pytest.raises(TypeError, match="geometry must be"):
        render_carm(hu, {"sid": 1})
    with pytest.raises(ValueError, match="hub and tip must differ"):
        Needle((1, 2, 3), (1, 2, 3))
    with pytest.raises(ValueError, match="tip_length"):
        Needle((0, 0, 0), (0, 0, 1), tip_length=2.0)
    with pytest.raises(ValueError, match="same detector_shape"):
        CarmProjector(hu, backend="numba").sweep([g, Geometry(detector_shape=(5, 4))])
    with pytest.raises(ValueError, match="unknown geometry keys"):
        Geometry.from_dict({"sid": 1.0, "focal": 2.0})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Geometry.load(tmp_path / "bad.json")


def test_volume_input_uses_its_hu_gray_and_spacing():
    from synxray.io import Volume

    hu = np.full((6, 5, 4), 1000.0, np.float32)  # mu = 0.04 /mm
    vol = Volume(gray=synxray.volume.hu_to_gray(hu), hu=hu, spacing=(2.0, 1.0, 1.0))
    g = Geometry(detector_shape=(5, 4), pixel_pitch=(1.0, 1.0), projection="parallel")
    li = render_carm(vol, g, model="attenuation", backend="numba").integral.numpy()
    np.testing.assert_allclose(li, 0.04 * 6 * 2.0, rtol=1e-5)  # 6 slices of 2 mm
    # the lut model reads the gray values: a uniform volume gives lam * w(g)
    img = render_carm(vol, g, backend="numba").image.numpy()
    np.testing.assert_allclose(img, 3.6 * synxray.LUT().weights()[255], rtol=1e-5)


def test_cone_lut_is_the_path_length_mean_along_the_ray(backend_device):
    backend, device = backend_device
    # front half (toward the source) bright, back half air: along the central rays half the
    # path is bright, so SPEC 5's I* = lam * w(255) / 2; a plain voxel count would weight the
    # back half by depth**2 and give lam * w(255) * 0.395 at this strong perspective
    vol = np.zeros((64, 32, 32), np.uint8)
    vol[:32] = 255
    g = Geometry(detector_shape=(9, 9), pixel_pitch=(1.5, 1.5), sid=150.0, sdd=150.0)
    img = render_carm(vol, g, splat="bilinear", supersample=2, device=device, backend=backend).image.cpu().numpy()
    want = 3.6 * synxray.LUT().weights()[255] / 2
    np.testing.assert_allclose(img[3:6, 3:6], want, rtol=0.01)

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
from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.needle import Needle, needle_chord
from synxray.carm.projector import CarmProjector, render_carm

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
    np.testing.assert_allclose(_centroid(img), want, atol=1e-4)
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
    vol = _point_volume(shape, [(5, 5, 10), (5, 15, 10)])
    sid, sdd, pitch = 500.0, 1250.0, 0.25
    g = Geometry(detector_shape=(128, 32), pixel_pitch=(pitch, pitch), sid=sid, sdd=sdd)
    img = render_carm(
        vol, g, model="attenuation", spacing=(1.0, 1.0, 1.0), supersample=1, device=device, backend=backend
    ).integral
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
    want = np.array(
        [_needle_inside(x + ts[:, None] * d, hub, tip, 1.5, 4.0).sum() * step for x, d in zip(targets, dirs)]
    )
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
    g = Geometry(
        detector_shape=(300, 200),
        pixel_pitch=(0.31, 0.29),
        sid=812.5,
        sdd=1234.0,
        primary=-33.3,
        secondary=17.0,
        inplane=5.5,
        principal_point=(1.25, -0.5),
        isocenter=(10.0, 20.5, 30.25),
        projection=projection,
    )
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
    img = render_carm(vol, g, model="attenuation", supersample=1, device=device, backend=backend).integral.cpu().numpy()
    # x'' = -y' = 0, y'' = x' = -6 mm; magnification 2 -> col 31.5 - 24
    np.testing.assert_allclose(_centroid(img), (31.5, 31.5 - 24.0), atol=1e-4)


def test_warp_and_numba_agree(device):
    hu = synxray.head_phantom(48, hu=True)
    g = Geometry(
        detector_shape=(50, 44),
        pixel_pitch=(1.7, 1.9),
        sid=200.0,
        sdd=380.0,
        primary=35.0,
        secondary=-12.0,
        inplane=7.0,
        principal_point=(2.0, -3.0),
    )
    for kw in (
        dict(model="lut"),
        dict(model="lut", splat="bilinear"),
        dict(model="attenuation", supersample=(1, 2, 1)),
    ):
        a = render_carm(hu, g, spacing=(1.0, 0.9, 1.1), device=device, backend="warp", **kw)
        b = render_carm(hu, g, spacing=(1.0, 0.9, 1.1), backend="numba", **kw)
        np.testing.assert_allclose(a.image.cpu().numpy(), b.image.numpy(), rtol=2e-5, atol=2e-4)
        if a.integral is not None:
            np.testing.assert_allclose(a.integral.cpu().numpy(), b.integral.numpy(), rtol=2e-5, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(sid=0.0), "sid must be > 0"),
        (dict(sdd=-1.0), "sdd must be > 0"),
        (dict(detector_shape=(0, 10)), "detector_shape entries must be >= 1"),
        (dict(pixel_pitch=(1.0, float("nan"))), "pixel_pitch must be finite"),
        (dict(projection="fan"), "unknown projection 'fan'"),
        (dict(isocenter=(1.0, 2.0)), "isocenter must have 3 coordinates"),
    ],
)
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
    from synxray.ct.volume import Volume

    hu = np.full((6, 5, 4), 1000.0, np.float32)  # mu = 0.04 /mm
    vol = Volume(gray=synxray.ct.volume.hu_to_gray(hu), hu=hu, spacing=(2.0, 1.0, 1.0))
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


# -- independent float64 reference of the voxel-driven cone beam (issue 15.8) ------------------------
# Written from the conventions in the synxray.carm and synxray.carm.projector docstrings only: no
# Geometry.matrix, no axis_tables, no kernel code.  Per (sub-)voxel centre in CT-frame mm: centre on
# the isocentre, rotate (Ry, then Rx, then the in-plane turn, each written out), pinhole divide,
# then splat in float64 with np.add.at.


def _rotate(x, y, z, primary, secondary, inplane):
    a, b, g = (math.radians(v) for v in (secondary, primary, inplane))
    x, z = x * math.cos(a) + z * math.sin(a), -x * math.sin(a) + z * math.cos(a)  # Ry(secondary)
    y, z = y * math.cos(b) - z * math.sin(b), y * math.sin(b) + z * math.cos(b)  # Rx(primary)
    x, y = x * math.cos(g) - y * math.sin(g), x * math.sin(g) + y * math.cos(g)  # in-plane
    return x, y, z


def _edge_on_detector(g, edge):
    """Root sum of squares of the sub-voxel edges projected on the detector row and column directions (mm)."""
    out = np.zeros(2)
    for ax in range(3):
        e = [0.0, 0.0, 0.0]
        e[ax] = edge[ax]
        x, y, _ = _rotate(e[1], e[2], e[0], g.primary, g.secondary, g.inplane)  # CT axis 1 -> x, 2 -> y, 0 -> z
        out += np.array([x, y]) ** 2
    return np.sqrt(out)


def _weights_1d(x, width, mode, n):
    """Pixels and weights of one axis for positions ``x`` (float64), or None where the splat drops them."""
    if mode == "nearest":
        return [(np.floor(x + 0.5), np.ones_like(x))]
    if mode == "bilinear":
        f = np.floor(x)
        return [(f, 1.0 - (x - f)), (f + 1, x - f)]
    # area: overlap of [x - width/2, x + width/2] with pixel [p - 1/2, p + 1/2], over the width
    lo, hi = x - width / 2, x + width / 2
    q = np.floor(x + 0.5)
    return [
        (q + o, np.clip(np.minimum(hi, q + o + 0.5) - np.maximum(lo, q + o - 0.5), 0, None) / width)
        for o in range(-3, 4)
    ]


def cone_reference(values, geometry, spacing, supersample=(1, 1, 1), splat="nearest", model="lut", lam=3.6):
    """Float64 cone-beam image: ``lut`` (``values`` = gray uint8) or ``attenuation`` (``values`` = mu 1/mm).

    lut: ``I = lam * sum w(g) f / sum f`` with ``f = (sid / d)**2`` (0 where the sum of ``f`` is 0);
    attenuation: ``sum mu V / d**2 / (pr pc cos(theta) / sdd**2)``.  Returns (H, W) float64.
    """
    g = geometry
    n, h, w = values.shape
    s = [int(v) for v in supersample]
    idx = [(np.arange(N * S) + 0.5) / S - 0.5 for N, S in zip((n, h, w), s)]
    I, J, K = np.meshgrid(*idx, indexing="ij")
    src = values[np.floor(I + 0.5).astype(int), np.floor(J + 0.5).astype(int), np.floor(K + 0.5).astype(int)]
    c0, c1, c2 = I * spacing[0], J * spacing[1], K * spacing[2]
    iso = g.isocenter or tuple((N - 1) / 2 * sp for N, sp in zip((n, h, w), spacing))
    x, y, z = _rotate(c1 - iso[1], c2 - iso[2], c0 - iso[0], g.primary, g.secondary, g.inplane)
    d = z + g.sid
    H, W = g.detector_shape
    pr, pc = g.pixel_pitch
    row = (g.sdd * x / d + g.principal_point[0]) / pr + (H - 1) / 2
    col = (g.sdd * y / d + g.principal_point[1]) / pc + (W - 1) / 2
    ext = _edge_on_detector(g, [sp / S for sp, S in zip(spacing, s)])
    wr, wc = (np.minimum(e * g.sdd / (d * p), 4.0) for e, p in zip(ext, (pr, pc)))  # clipped at 4 pixels
    if model == "lut":
        f = (g.sid / d) ** 2
        fields = [synxray.LUT().weights()[src] * f, f]
    else:
        fields = [src / d**2]
    out = [np.zeros((H, W)) for _ in fields]
    for rr, ar in _weights_1d(row.ravel(), wr.ravel(), splat, H):
        for cc, ac in _weights_1d(col.ravel(), wc.ravel(), splat, W):
            ok = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W) & (d.ravel() > 0)
            for o, v in zip(out, fields):
                np.add.at(o, (rr[ok].astype(int), cc[ok].astype(int)), (v.ravel() * ar * ac)[ok])
    if model == "lut":
        S, D = out
        return np.where(D > 0, lam * S / np.where(D > 0, D, 1.0), 0.0)
    u = (np.arange(H) - (H - 1) / 2) * pr - g.principal_point[0]
    v = (np.arange(W) - (W - 1) / 2) * pc - g.principal_point[1]
    cos = g.sdd / np.sqrt(g.sdd**2 + u[:, None] ** 2 + v[None, :] ** 2)
    return out[0] * (np.prod(spacing) / np.prod(s)) / (pr * pc * cos / g.sdd**2)


_REF_GEOM = Geometry(
    detector_shape=(30, 26),
    pixel_pitch=(1.2, 1.4),
    sid=160.0,
    sdd=290.0,
    primary=27.0,
    secondary=-14.0,
    inplane=8.0,
    principal_point=(1.7, -2.6),
)


def _ref_volume(seed=3, shape=(14, 17, 15)):
    rng = np.random.default_rng(seed)
    gray = rng.integers(0, 256, shape).astype(np.uint8)
    gray[rng.random(shape) < 0.3] = 0  # air runs: the kernels skip them, the reference does not
    return gray


@pytest.mark.parametrize(
    "splat, supersample",
    [("nearest", (1, 1, 1)), ("bilinear", (1, 2, 1)), ("area", (1, 1, 1)), ("area", (2, 1, 3)), ("area", "wide")],
)
@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_cone_kernels_match_the_float64_reference(backend_device, model, splat, supersample):
    backend, device = backend_device
    gray = _ref_volume()
    spacing = (1.3, 0.9, 1.1)
    if supersample == "wide":  # voxels of 2.4 to 3.3 pixels: the area splat spreads each over up to 4 x 4 pixels
        spacing, supersample = (2.0, 1.9, 2.1), (1, 1, 1)
    vol = gray if model == "lut" else gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000)
    mu = np.maximum(0.02 * (1 + vol.astype(np.float64) / 1000), 0) if model == "attenuation" else gray
    want = cone_reference(mu, _REF_GEOM, spacing, supersample, splat, model)
    out = render_carm(
        vol,
        _REF_GEOM,
        model=model,
        spacing=spacing,
        splat=splat,
        supersample=supersample,
        air_hu=None,
        device=device,
        backend=backend,
    )
    got = (out.image if model == "lut" else out.integral).cpu().numpy()
    assert np.count_nonzero(want) > 0.5 * want.size  # the volume covers most of the detector
    # float32 accumulation against float64: relative 1e-5 of the image scale
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_resident_sweep_matches_the_reference_with_cold_and_warm_counts(backend_device):
    backend, device = backend_device
    gray = _ref_volume(seed=8)
    spacing = (1.3, 0.9, 1.1)
    geoms = [_REF_GEOM.with_pose(a, 10.0) for a in (-30.0, 0.0, 45.0)]
    proj = CarmProjector(gray, spacing=spacing, supersample=(1, 2, 1), air_hu=None, device=device, backend=backend)
    want = np.stack([cone_reference(gray, gv, spacing, (1, 2, 1), "area") for gv in geoms])
    assert np.abs(want[0] - want[2]).max() > 1.0  # the views differ
    for _ in range(2):  # counts computed, then taken from the cache
        got = proj.sweep(geoms).image.cpu().numpy()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * want.max())
    # a single render is the sweep's view, through the same cache
    np.testing.assert_allclose(proj.render(geoms[1]).image.cpu().numpy(), want[1], rtol=1e-5, atol=1e-5 * want.max())


def _scene(seed=4):
    """A textured body block, a couch slab apart from it, and faint air noise (gray 1..12) around both."""
    rng = np.random.default_rng(seed)
    gray = rng.integers(1, 13, (16, 18, 20)).astype(np.uint8)  # air noise, just above -1000 HU
    gray[rng.random(gray.shape) < 0.5] = 0
    gray[3:12, 4:13, 5:16] = rng.integers(60, 240, (9, 9, 11))  # body
    gray[6:8, 7:9, 8:10] = 0  # enclosed air
    gray[3:12, 15:17, 2:18] = 150  # couch: a slab two rows below the body
    body = np.zeros(gray.shape, bool)
    body[3:12, 4:13, 5:16] = True
    return gray, body


@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_air_threshold_body_mask_and_crop_match_the_reference(backend_device, model):
    backend, device = backend_device
    gray, body = _scene()
    spacing = (1.3, 0.9, 1.1)
    hu = gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000)
    # -900 HU is gray 12.75 (SPEC 1): gray 1..12 is air, the couch is not body
    kept = np.where(body & (gray >= 13), gray, 0).astype(np.uint8)
    mu = np.maximum(0.02 * (1 + hu.astype(np.float64) / 1000), 0) * (body & (gray >= 13))
    want = cone_reference(kept if model == "lut" else mu, _REF_GEOM, spacing, (1, 1, 1), "area", model)
    src = gray if model == "lut" else hu
    # the splat's area reference: attenuation would default to the ray-driven kernel
    proj = CarmProjector(
        src, model=model, spacing=spacing, air_hu=-900.0, body=True, device=device, backend=backend, method="splat"
    )
    out = proj.render(_REF_GEOM)
    got = (out.image if model == "lut" else out.integral).cpu().numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert proj.crop_shape == (9, 9, 11) and proj.voxels_kept == int(np.count_nonzero(kept))
    # without the mask the couch and the noise are there (lut: D counts the whole box in both)
    full = CarmProjector(src, model=model, spacing=spacing, air_hu=None, device=device, backend=backend).render(
        _REF_GEOM
    )
    full = (full.image if model == "lut" else full.integral).cpu().numpy()
    assert np.abs(full - got).max() > 0.05 * np.abs(want).max()


def test_auto_air_threshold_follows_the_model_and_splat():
    gray, _ = _scene()
    assert CarmProjector(gray, backend="numba").air_hu == -900.0  # lut, area
    assert CarmProjector(gray, splat="nearest", backend="numba").air_hu is None  # the thesis stays exact
    assert CarmProjector(gray, model="attenuation", backend="numba").air_hu is None
    with pytest.raises(ValueError, match="body=True needs air_hu"):
        CarmProjector(gray, air_hu=None, body=True, backend="numba")
    with pytest.raises(ValueError, match="air_hu must be None, 'auto' or a finite HU value"):
        CarmProjector(gray, air_hu="skip", backend="numba")


def _depth_ramp(n=40):
    # gray rises along the beam (axis 0) only: the exact view is smooth, so any cross or banding is the splat's
    return np.broadcast_to(np.round(np.linspace(30, 250, n))[:, None, None], (n, n, n)).astype(np.uint8).copy()


def _grid_artefact(img):
    """Largest mean second difference of a row (or column) across the image, relative to its mean."""
    img = np.asarray(img, np.float64)[5:-5, 5:-5]  # inside the box's shadow at every depth
    rows = (img[1:-1] - 0.5 * (img[:-2] + img[2:])).mean(axis=1)
    cols = (img[:, 1:-1] - 0.5 * (img[:, :-2] + img[:, 2:])).mean(axis=0)
    return max(np.abs(rows).max(), np.abs(cols).max()) / img.mean()


# depth 120..280 mm from the source: a 1 mm voxel covers 1.25 pixels nearest the source, 0.54 at the back
_RAMP_GEOM = Geometry(detector_shape=(24, 24), pixel_pitch=(2.0, 2.0), sid=200.0, sdd=300.0)
_RAMP_SPACING = (4.0, 1.0, 1.0)


@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_default_view_has_no_cross_or_banding(backend_device, model):
    backend, device = backend_device
    gray = _depth_ramp()
    vol = gray if model == "lut" else gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000)

    def artefact(**kw):
        out = render_carm(vol, _RAMP_GEOM, model=model, spacing=_RAMP_SPACING, device=device, backend=backend, **kw)
        return _grid_artefact((out.image if model == "lut" else out.integral).cpu().numpy())

    # the probe sees the cross of the thesis's nearest splat and of the earlier defaults (issue 16.3)
    assert artefact(splat="nearest", supersample=1) > 0.02
    assert artefact(splat="bilinear", supersample=(3, 1, 1)) > 2e-3  # lut 0.8 %, attenuation 0.24 %
    assert artefact() < 1e-4


def test_auto_supersample_bounds_the_footprint_at_the_depth_nearest_the_source():
    from synxray.carm.splat import auto_supersample, max_magnification

    shape = (40, 40, 40)
    # nearest corner: depth sid - 40 * 4 / 2 = 120 mm, magnification 300 / 120 = 2.5
    assert max_magnification(_RAMP_GEOM, shape, _RAMP_SPACING) == pytest.approx(2.5)
    # edge * 2.5 / (2 mm * limit): area limit 4 px -> 4 mm: 1.25 -> 2, 1 mm: 0.31 -> 1; bilinear limit 1 px
    assert auto_supersample(_RAMP_GEOM, _RAMP_SPACING, shape, "area") == (2, 1, 1)
    assert auto_supersample(_RAMP_GEOM, _RAMP_SPACING, shape, "bilinear") == (5, 2, 2)
    # the isocentre's magnification 1.5 alone (the old rule) would allow (3, 1, 1) for bilinear
    assert auto_supersample(_RAMP_GEOM, _RAMP_SPACING, None, "bilinear") == (3, 1, 1)


def test_geometry_save_is_atomic(tmp_path, monkeypatch):
    import os

    path = tmp_path / "g.json"
    old = Geometry(sid=500.0)
    old.save(path)
    before = path.read_bytes()

    class Killed(Exception):
        pass

    def killed(*args, **kwargs):  # the writer dies after writing its bytes, before they replace the file
        raise Killed

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(Killed):
        Geometry(sid=900.0).save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before and Geometry.load(path) == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.json"]  # no temporary left behind
    Geometry(sid=900.0).save(path)
    assert Geometry.load(path).sid == 900.0


def test_warp_cpu_threads_are_deterministic_and_match_the_reference():
    if "cpu" not in synxray.warp_devices():
        pytest.skip("no Warp CPU device")
    gray = _ref_volume(seed=11, shape=(23, 17, 15))  # 23 slices: parts of unequal length
    spacing = (1.3, 0.9, 1.1)
    want = cone_reference(gray, _REF_GEOM, spacing, (1, 1, 1), "area")
    imgs = {}
    for t in (1, 3, 3, 4):
        proj = CarmProjector(gray, spacing=spacing, air_hu=None, threads=t, device="cpu", backend="warp")
        assert len(proj.renderer.scratch(_REF_GEOM.detector_shape)[0]) == t  # one private accumulator per thread
        img = proj.render(_REF_GEOM).image.numpy()
        np.testing.assert_allclose(img, want, rtol=1e-5, atol=1e-5 * want.max())
        if t in imgs:
            np.testing.assert_array_equal(img, imgs[t])  # the same partition gives the same bits
        imgs[t] = img

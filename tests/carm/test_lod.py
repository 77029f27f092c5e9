"""Level of detail (synxray.carm.levels): each level against a float64 reduction computed here, the frame of a
level (a constant volume renders the same at every level), the auto rule, previews, bad lod refused."""

import subprocess
import sys

import numpy as np
import pytest

from synxray.carm import levels as lv
from synxray.carm.geometry import Geometry
from synxray.carm.projector import CarmProjector, render_carm


def _ref_mean(a, L):
    """Level L by repeated pair means in float64, an odd axis repeating its last index (index clamp)."""
    a = np.asarray(a, dtype=np.float64)
    for _ in range(L):
        out = np.zeros(tuple((n + 1) // 2 for n in a.shape))
        for I, J, K in np.ndindex(out.shape):
            vals = [
                a[min(2 * I + i, a.shape[0] - 1), min(2 * J + j, a.shape[1] - 1), min(2 * K + k, a.shape[2] - 1)]
                for i in (0, 1)
                for j in (0, 1)
                for k in (0, 1)
            ]
            out[I, J, K] = sum(vals) / 8.0
        a = out
    return a


def _ref_sum(a, L):
    """Level L as block sums over the fine voxels [2^L I, 2^L (I + 1)) that exist, from level 0 directly."""
    b = 2**L
    a = np.asarray(a, dtype=np.float64)
    out = np.zeros(tuple(-(-n // b) for n in a.shape))
    for I, J, K in np.ndindex(out.shape):
        out[I, J, K] = a[b * I : b * I + b, b * J : b * J + b, b * K : b * K + b].sum()
    return out


def test_reductions_against_float64():
    rng = np.random.default_rng(3)
    a = rng.random((13, 10, 7)).astype(np.float32)
    cur = a
    for L in (1, 2, 3):
        cur = lv.reduce_mean(cur)
        np.testing.assert_allclose(cur, _ref_mean(a, L), rtol=2e-6)
    g = rng.integers(0, 256, (11, 9, 6)).astype(np.uint8)
    wtab = rng.random(256)
    S, C = lv.reduce_sum_count(g, wtab=wtab)
    for L in (1, 2, 3):
        if L > 1:
            S, C = lv.reduce_sum_count(S, C)
        np.testing.assert_allclose(S, _ref_sum(wtab[g], L), rtol=2e-6)
        np.testing.assert_array_equal(C, _ref_sum(np.ones(g.shape), L))


def test_projector_levels_against_float64():
    """The levels a projector builds from its cropped volume equal the reduction of the whole native volume."""
    rng = np.random.default_rng(5)
    hu = np.full((37, 34, 35), -1000.0, np.float32)
    hu[5:30, 7:31, 3:33] = rng.uniform(-500, 1500, (25, 24, 30))  # an off-centre body: the crop is not aligned
    att = CarmProjector(hu, model="attenuation", device="cpu")
    lut = CarmProjector(hu, model="lut", device="cpu")
    mu = att.renderer.projector(0).mu_host
    for L in (1, 2):
        np.testing.assert_allclose(att.field.full_level(L), _ref_mean(mu, L), rtol=2e-6, atol=1e-9)
        st = lut.field.level(L)
        S = np.zeros(st.shape, np.float32)
        lo = st.lo
        d = st.data
        S[lo[0] : lo[0] + d.shape[0], lo[1] : lo[1] + d.shape[1], lo[2] : lo[2] + d.shape[2]] = d
        gray = lut.field.level(0).crop
        full = np.zeros(lut.shape, np.uint8)
        o, c = lut.field.level(0).offset, lut.crop_shape
        full[o[0] : o[0] + c[0], o[1] : o[1] + c[1], o[2] : o[2] + c[2]] = gray
        np.testing.assert_allclose(S, _ref_sum(lut.lut.weights().astype(np.float64)[full], L), rtol=2e-6, atol=1e-6)
        np.testing.assert_array_equal(st.counts, _ref_sum(np.ones(lut.shape), L))


def _geom(**kw):
    base = dict(
        detector_shape=(40, 44),
        pixel_pitch=(6.0, 6.0),
        sid=400.0,
        sdd=700.0,
        primary=25.0,
        secondary=-10.0,
        inplane=5.0,
        isocenter=(31.0, 27.0, 36.0),
    )
    base.update(kw)
    return Geometry(**base)


@pytest.mark.parametrize("method", ["ray", "splat"])
def test_constant_volume_same_line_integral_at_every_level(device, method):
    """mu constant over an even box: every level has the same box and the same mu, so the same line integral;
    a level frame off by half a voxel would move the box edges by a sub-pixel amount."""
    hu = np.zeros((64, 48, 56), np.float32)  # water, 1.5 mm voxels
    kw = {"splat": "area"} if method == "splat" else {}
    p = CarmProjector(hu, model="attenuation", spacing=(1.5, 1.5, 1.5), device=device, **kw)
    g = _geom()
    ref = p.render(g, lod=0).integral.cpu().numpy().astype(np.float64)
    assert ref.max() > 1.0
    assert p.max_level == 2
    for L in (1, 2):
        got = p.render(g, lod=L).integral.cpu().numpy()
        if method == "ray":  # the splat's footprint ripples by a few % where the chord changes fast
            np.testing.assert_allclose(got[ref > 0.3], ref[ref > 0.3], rtol=2e-3)
        rel = np.linalg.norm(got - ref) / np.linalg.norm(ref)
        assert rel < (0.03 if method == "splat" else 0.01)


def _level_field_ref(data, L, spacing, points):
    """float64 trilinear of a level's cells (edge held) at CT-frame points (P, 3) mm: cell I sits at
    offset_L + I * spacing_L (levels module)."""
    from scipy.ndimage import map_coordinates

    idx = (points - lv.level_offset(spacing, L)) / np.asarray(lv.level_spacing(spacing, L))
    return map_coordinates(np.asarray(data, np.float64), idx.T, order=1, mode="nearest")


def test_ray_levels_integrate_over_the_native_box_only(backend_device):
    """An odd axis (69 rows: levels 1..3 are 70, 72, 72 rows long) with tissue on its face: a level must see
    the native box only.  Rays along axis 0 at rows just past the native face (inside the level's padded box)
    see no tissue; rays inside see the level's own mu times the chord.  mu does not vary along axis 0, so the
    reference is exact: the float64 trilinear of the level's cells times 64 mm, 0 outside the native box."""
    backend, device = backend_device
    rng = np.random.default_rng(7)
    hu = np.full((64, 69, 64), -1000.0, np.float32)
    hu[:, 55:, 8:56] = rng.uniform(0.0, 1500.0, (14, 48))[None]  # tissue up to the face, constant along axis 0
    p = CarmProjector(hu, model="attenuation", device=device, backend=backend)
    assert p.max_level >= 3
    # parallel AP view: rays along axis 0, detector rows along axis 1 (0.5 mm: several rows past the face)
    g = Geometry(detector_shape=(24, 12), pixel_pitch=(0.5, 2.0), projection="parallel", isocenter=(31.5, 65.5, 31.5))
    rows = 65.5 + (np.arange(24) - 11.5) * 0.5  # axis-1 mm of each detector row
    cols = 31.5 + (np.arange(12) - 5.5) * 2.0
    c1, c2 = np.meshgrid(rows, cols, indexing="ij")
    outside = c1 > 68.5  # past the native face (voxel 68's outer edge), within every level's box
    assert outside.sum() >= 4 * 12 and (c1 < 71.5).all()
    for L in (1, 2, 3):
        got = p.render(g, lod=L).integral.cpu().numpy().astype(np.float64)
        np.testing.assert_array_equal(got[outside], 0.0)  # before the fix: the tissue's full 64 mm chord
        data = p.field.full_level(L)
        pts = np.stack([np.full(c1.size, 31.5), c1.ravel(), c2.ravel()], axis=1)
        ref = (_level_field_ref(data, L, (1.0, 1.0, 1.0), pts) * 64.0).reshape(c1.shape)
        assert ref[~outside].max() > 1.0
        np.testing.assert_allclose(got[~outside], ref[~outside], rtol=2e-5, atol=1e-6)


def test_splat_levels_keep_the_native_mass_on_odd_axes(device):
    """Area splat of a parallel view that sees the whole volume: the sum of p over the detector (the mass
    sum of mu * V per pixel area as this splat weighs it) is the same at every level (a padded cell holds
    the mean of the voxels it has: before the fix it carried a whole cell's volume of it)."""
    rng = np.random.default_rng(11)
    hu = np.full((32, 37, 35), -1000.0, np.float32)
    hu[4:28, 20:, 5:] = rng.uniform(0.0, 1500.0, (24, 17, 30))  # tissue on the two odd faces
    p = CarmProjector(hu, model="attenuation", splat="area", device=device)
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(1.0, 1.0), projection="parallel")
    mass = [float(p.render(g, lod=L).integral.cpu().numpy().astype(np.float64).sum()) for L in (0, 1, 2)]
    assert mass[1] == pytest.approx(mass[0], rel=2e-3) and mass[2] == pytest.approx(mass[0], rel=2e-3)


def test_lut_constant_gray_same_at_every_level_odd_sizes(device):
    """A constant gray volume of odd size: S / D = w(g) at every level, partial cells included."""
    gray = np.full((33, 29, 31), 150, np.uint8)
    p = CarmProjector(gray, model="lut", device=device, air_hu=None)
    g = _geom(isocenter=None, pixel_pitch=(4.0, 4.0))
    ref = p.render(g, lod=0).image.cpu().numpy()
    expect = p.lam * float(p.lut.weights()[150])
    for L in (1, 2):
        got = p.render(g, lod=L).image.cpu().numpy()
        covered = got > 0
        assert covered.sum() > 200
        np.testing.assert_allclose(got[covered], expect, rtol=1e-4)
        np.testing.assert_allclose(ref[ref > 0], expect, rtol=1e-4)


def test_smooth_volume_levels_converge(device):
    """On a smooth volume a level's line integral is close to native's, and closer at finer levels."""
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float32) for n in (48, 48, 48)), indexing="ij")
    hu = 800.0 * np.exp(-((z - 24) ** 2 + (y - 20) ** 2 + (x - 26) ** 2) / (2 * 9.0**2)) - 200.0
    p = CarmProjector(hu.astype(np.float32), model="attenuation", device=device)
    g = _geom(isocenter=None, pixel_pitch=(3.0, 3.0), detector_shape=(32, 32))
    ref = p.render(g, lod=0).integral.cpu().numpy().astype(np.float64)
    errs = [np.linalg.norm(p.render(g, lod=L).integral.cpu().numpy() - ref) / np.linalg.norm(ref) for L in (1, 2)]
    assert errs[0] < 0.01 and errs[0] < errs[1] < 0.05


def test_physics_level_renders(device):
    pytest.importorskip("spekpy")
    hu = np.zeros((32, 32, 32), np.float32)
    p = CarmProjector(hu, model="physics", device=device)
    g = _geom(isocenter=None, pixel_pitch=(3.0, 3.0), detector_shape=(24, 24))
    a = p.render(g, lod=0).integral.cpu().numpy()
    b = p.render(g, lod=1).integral.cpu().numpy()
    np.testing.assert_allclose(b[8:16, 8:16], a[8:16, 8:16], rtol=5e-3)


def test_auto_level_rule():
    sp = (0.5, 0.5, 0.5)
    # footprint at the isocentre: 4 mm * 750 / 1200 = 2.5 mm; half of it 1.25 mm: 0.5 * 2**1 = 1 <= 1.25 < 2
    g = Geometry(detector_shape=(64, 64), pixel_pitch=(4.0, 4.0), sid=750.0, sdd=1200.0)
    assert lv.footprint_mm(g) == pytest.approx(2.5)
    assert lv.auto_level(g, (256, 256, 256), sp) == 1
    assert (
        lv.auto_level(
            Geometry(detector_shape=(64, 64), pixel_pitch=(16.0, 16.0), projection="parallel"), (256, 256, 256), sp
        )
        == 4
    )
    assert lv.auto_level(g, (12, 256, 256), sp) == 0  # max_level: 8 cells per axis
    assert lv.max_level((512, 479, 512)) == 6  # 8 x 8 x 8 cells
    assert lv.auto_level(Geometry(), (256, 256, 256), (1.0, 1.0, 1.0)) == 0  # the default geometry: native


@pytest.mark.parametrize(
    "bad, msg",
    [
        ("fast", "lod must be 'auto' or an int level"),
        (-1, "lod must be"),
        (1.5, "lod must be"),
        (True, "lod must be"),
        (9, "lod 9 is too coarse"),
    ],
)
def test_bad_lod_refused(bad, msg):
    hu = np.zeros((16, 16, 16), np.float32)
    with pytest.raises(ValueError, match=msg):
        CarmProjector(hu, model="attenuation", device="cpu", lod=bad)
    p = CarmProjector(hu, model="attenuation", device="cpu")
    with pytest.raises(ValueError, match=msg):
        p.render(Geometry(detector_shape=(8, 8)), lod=bad)


def test_cli_bad_lod_exit_2(tmp_path):
    for arg, msg in (("x", "--lod must be 'auto' or a level"), ("7", "--lod: lod 7 is too coarse")):
        r = subprocess.run(
            [sys.executable, "-m", "synxray.cli", "carm", "phantom:32", "-o", str(tmp_path / "v.png"), "--lod", arg],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2, r.stderr
        errors = [line for line in r.stderr.splitlines() if "error" in line]  # (a slow start prints 'working')
        assert len(errors) == 1 and msg in errors[0] and "Traceback" not in r.stderr


def test_preview_within_budget_and_final(device):
    hu = np.zeros((64, 64, 64), np.float32)
    hu[16:48, 16:48, 16:48] = 300.0
    p = CarmProjector(hu, model="lut", device=device)
    g = Geometry(detector_shape=(48, 48), pixel_pitch=(2.0, 2.0), primary=15.0)
    for _ in range(12):
        pv = p.preview(g, budget_s=1e-6)  # nothing fits: the fastest option, the coarsest level
    # a request under 2 * PREVIEW_MIN_SIZE keeps its detector size
    assert (pv.level, pv.geometry.detector_shape, pv.final) == (p.max_level, (48, 48), False)
    np.testing.assert_array_equal(pv.image.image.cpu().numpy(), p.render(pv.geometry, lod=pv.level).image.cpu().numpy())
    for _ in range(12):
        pv = p.preview(g, budget_s=100.0)  # everything fits: it climbs to level 1 (level 0 is the final frame's)
    assert not pv.final and pv.level == 1 and pv.geometry == g
    np.testing.assert_array_equal(pv.image.image.cpu().numpy(), p.render(g, lod=1).image.cpu().numpy())
    with pytest.raises(ValueError, match="budget_s must be a positive number"):
        p.preview(g, budget_s=0)


def test_preview_rule_finest_level_then_largest_size():
    """Options (level, divisor) for a 256^2 request: 256^2 and 128^2 only (PREVIEW_MIN_SIZE); with timings
    known, the finest level that fits wins, at its largest size that fits, a finer level at 128^2 before a
    coarser one at 256^2."""
    from synxray.carm.projector import PREVIEW_MIN_SIZE

    assert PREVIEW_MIN_SIZE == 128
    hu = np.zeros((64, 64, 64), np.float32)
    hu[16:48, 16:48, 16:48] = 300.0
    p = CarmProjector(hu, model="attenuation", device="cpu")
    g = Geometry(detector_shape=(256, 256), pixel_pitch=(0.5, 0.5))
    assert p.preview_options(g) == [(L, f) for L in range(1, p.max_level + 1) for f in (1, 2)]  # never level 0
    det = g.detector_shape
    times = {(0, 1): 9.0, (0, 2): 5.0, (1, 1): 3.0, (1, 2): 0.9, (2, 1): 0.5, (2, 2): 0.2, (3, 1): 0.1, (3, 2): 0.1}
    p.preview_policy.timing = {(det, o): t for o, t in times.items()}
    pv = p.preview(g, budget_s=1.0)
    assert (pv.level, pv.geometry.detector_shape, pv.final) == (1, (128, 128), False)  # not (2, 256^2)
    assert pv.geometry.pixel_pitch == (1.0, 1.0)  # the same field of view
    p.preview_policy.timing = {(det, o): t for o, t in times.items()}
    pv = p.preview(g, budget_s=4.0)
    assert (pv.level, pv.geometry.detector_shape) == (1, (256, 256))
    # an untried better option is tried when the fitting one predicts it fits (x4 pixels, x2 per level on the
    # time above the coarsest level's)
    p.preview_policy.timing = {(det, o): t for o, t in times.items() if o != (1, 2)}
    pv = p.preview(g, budget_s=2.0)  # (2, 1) fits at 0.5 s; (1, 2) predicted 1/4 * (0.1 + 0.4 * 2) = 0.225 s
    assert (pv.level, pv.geometry.detector_shape) == (1, (128, 128))


def test_render_carm_default_is_native():
    """The default is level 0 even where "auto" would pick a coarser level (large pixels): the default
    matches the float64 line integral of the native volume, ``lod="auto"`` (a block-mean level) does not."""
    from synxray.carm.geometry import pixel_rays
    from synxray.kernels import ray_numpy

    hu = np.zeros((32, 32, 32), np.float32)
    hu[8:24, 8:24, 8:24] = 500.0
    g = Geometry(detector_shape=(16, 16), pixel_pitch=(8.0, 8.0))
    assert lv.auto_level(g, hu.shape, (1.0, 1.0, 1.0)) >= 1
    mu = np.maximum(0.02 * (1.0 + hu.astype(np.float64) / 1000.0), 0.0)  # the documented HU -> mu
    o, d = pixel_rays(g, hu.shape, (1.0, 1.0, 1.0))
    ref = ray_numpy.integrate(mu, (1.0, 1.0, 1.0), o.reshape(-1, 3), d.reshape(-1, 3), "trilinear", 0.1)
    ref = ref.reshape(g.detector_shape)
    assert ref.max() > 0.5  # the rays cross the volume

    def rel(img):
        return float(np.linalg.norm(img.numpy() - ref) / np.linalg.norm(ref))

    assert rel(render_carm(hu, g, model="attenuation", device="cpu").integral) < 2e-4
    assert rel(render_carm(hu, g, model="attenuation", device="cpu", lod=0).integral) < 2e-4
    assert rel(render_carm(hu, g, model="attenuation", device="cpu", lod="auto").integral) > 1e-2
    assert CarmProjector(hu, model="lut", device="cpu").lod == 0

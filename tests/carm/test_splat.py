"""The voxel-driven splat against the float64 cone-beam reference: every splat, split, model and backend,
resident sweeps with cold and warm counts, Warp CPU threads, the default view free of the grid artefacts."""

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry
from synxray.carm.projector import CarmProjector, render_carm
from tests.carm.carm_reference import REF_GEOM, cone_reference, ref_volume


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


@pytest.mark.parametrize(
    "splat, supersample",
    [("nearest", (1, 1, 1)), ("bilinear", (1, 2, 1)), ("area", (1, 1, 1)), ("area", (2, 1, 3)), ("area", "wide")],
)
@pytest.mark.parametrize("model", ["lut", "attenuation"])
def test_cone_kernels_match_the_float64_reference(backend_device, model, splat, supersample):
    backend, device = backend_device
    gray = ref_volume()
    spacing = (1.3, 0.9, 1.1)
    if supersample == "wide":  # voxels of 2.4 to 3.3 pixels: the area splat spreads each over up to 4 x 4 pixels
        spacing, supersample = (2.0, 1.9, 2.1), (1, 1, 1)
    vol = gray if model == "lut" else gray.astype(np.float32) * np.float32(2000 / 255) - np.float32(1000)
    mu = np.maximum(0.02 * (1 + vol.astype(np.float64) / 1000), 0) if model == "attenuation" else gray
    want = cone_reference(mu, REF_GEOM, spacing, supersample, splat, model)
    out = render_carm(
        vol,
        REF_GEOM,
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
    gray = ref_volume(seed=8)
    spacing = (1.3, 0.9, 1.1)
    geoms = [REF_GEOM.with_pose(a, 10.0) for a in (-30.0, 0.0, 45.0)]
    proj = CarmProjector(gray, spacing=spacing, supersample=(1, 2, 1), air_hu=None, device=device, backend=backend)
    want = np.stack([cone_reference(gray, gv, spacing, (1, 2, 1), "area") for gv in geoms])
    assert np.abs(want[0] - want[2]).max() > 1.0  # the views differ
    for _ in range(2):  # counts computed, then taken from the cache
        got = proj.sweep(geoms).image.cpu().numpy()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * want.max())
    # a single render is the sweep's view, through the same cache
    np.testing.assert_allclose(proj.render(geoms[1]).image.cpu().numpy(), want[1], rtol=1e-5, atol=1e-5 * want.max())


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


def test_warp_cpu_threads_are_deterministic_and_match_the_reference():
    if "cpu" not in synxray.warp_devices():
        pytest.skip("no Warp CPU device")
    gray = ref_volume(seed=11, shape=(23, 17, 15))  # 23 slices: parts of unequal length
    spacing = (1.3, 0.9, 1.1)
    want = cone_reference(gray, REF_GEOM, spacing, (1, 1, 1), "area")
    imgs = {}
    for t in (1, 3, 3, 4):
        proj = CarmProjector(gray, spacing=spacing, air_hu=None, threads=t, device="cpu", backend="warp")
        assert len(proj.renderer.scratch(REF_GEOM.detector_shape)[0]) == t  # one private accumulator per thread
        img = proj.render(REF_GEOM).image.numpy()
        np.testing.assert_allclose(img, want, rtol=1e-5, atol=1e-5 * want.max())
        if t in imgs:
            np.testing.assert_array_equal(img, imgs[t])  # the same partition gives the same bits
        imgs[t] = img


@pytest.mark.parametrize("sid, pitch, det", [(400.0, 3.0, 16), (100.0, 2.0, 24)])
def test_fast_weights_pass_equals_the_exact_splat(backend_device, sid, pitch, det):
    # counts="box" (the default) sums S with the float32 four-tap pass, counts="exact" with the float64 splat;
    # S = image * D / lam from each.  Without a split (asserted), sid 400 keeps every footprint under a pixel;
    # at sid 100 the voxels are wider than a pixel (the general splat inside the fast pass)
    backend, device = backend_device
    gray = ref_volume()
    g = Geometry(detector_shape=(det, det), pixel_pitch=(pitch, pitch), sid=sid, sdd=2 * sid, primary=20, secondary=-15)
    s = []
    for counts in ("box", "exact"):
        proj = CarmProjector(gray, spacing=(1.3, 0.9, 1.1), counts=counts, air_hu=None, device=device, backend=backend)
        assert proj.supersample_for(g) == (1, 1, 1)
        img = proj.render(g).image.cpu().numpy().astype(np.float64)
        D = np.asarray(proj.lut_counts(g), dtype=np.float64).reshape(img.shape)
        s.append(img * D / proj.lam)
    fast, exact = s
    assert np.count_nonzero(exact) > 0.5 * exact.size
    np.testing.assert_allclose(fast, exact, rtol=1e-4, atol=1e-4 * exact.max())

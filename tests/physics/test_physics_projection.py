"""Per-material path-length kernel (issue 14) against its float64 NumPy reference and closed forms."""

import numpy as np
import pytest

from synxray.carm.geometry import Geometry
from synxray.carm.rays import geometry_rays
from synxray.kernels import material_numpy, material_warp
from synxray.kernels.material_warp import MaterialVolume, path_lengths, support_box
from synxray.physics.materials import MaterialModel

SPACING = (1.1, 0.8, 1.3)
SHAPE = (9, 11, 10)


def _rays(g, shape=SHAPE, spacing=SPACING):
    o, d = geometry_rays(g, shape, spacing)
    return o.numpy(), d.numpy()


def _geoms(shape=SHAPE, spacing=SPACING):
    ext = np.asarray(shape) * np.asarray(spacing)
    pitch = float(ext.max()) * 1.6 / 12
    cone = Geometry(
        detector_shape=(12, 14),
        pixel_pitch=(pitch, pitch),
        sid=80.0,
        sdd=130.0,
        primary=33.0,
        secondary=-17.0,
        inplane=8.0,
        principal_point=(1.5, -2.0),
    )
    par = Geometry(
        detector_shape=(12, 14),
        pixel_pitch=(pitch * 0.45, pitch * 0.45),
        primary=-61.0,
        secondary=22.0,
        projection="parallel",
        isocenter=(5.0, 4.5, 7.0),
    )
    axis = Geometry(detector_shape=(12, 14), pixel_pitch=(pitch * 0.45, pitch * 0.45), projection="parallel")
    return [cone, par, axis]


def _ct(rng, shape=SHAPE, pad=0, fill=-1024.0):
    """Random HU spanning air, lung, soft tissue and bone, optionally inside a border of ``fill``."""
    hu = np.full(shape, fill, np.float32)
    inner = tuple(slice(pad, n - pad) for n in shape)
    hu[inner] = rng.choice(
        [-1000.0, -800.0, -450.0, -50.0, 0.0, 60.0, 400.0, 1200.0, 2500.0], size=[n - 2 * pad for n in shape]
    ) + rng.uniform(-40, 40, [n - 2 * pad for n in shape])
    return hu


def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


class LinearWater:
    """One material, ``rho = max(0, 1 + HU / 1000)`` g/cm^3: the attenuation model's HU mapping."""

    names = ("water",)
    is_label_model = False

    def partial_density(self, hu, labels=None):
        return np.maximum(0.0, 1.0 + np.asarray(hu, np.float64) / 1000.0)[None]

    def density_table(self, hu_min=-1024.0, hu_max=3071.0, step=1.0):
        from synxray.physics.materials import DensityTable

        h = hu_min + step * np.arange(int((hu_max - hu_min) / step) + 1)
        return DensityTable(self.partial_density(h).astype(np.float32), hu_min, step)


def _tabulated(model):
    """The model's density table as a callable (float64 linear interpolation, HU clamped into the table)."""
    tab = model.density_table()
    grid = tab.hu_min + tab.step * np.arange(tab.table.shape[1])
    return lambda h: np.stack([np.interp(h, grid, row.astype(np.float64)) for row in tab.table])


@pytest.mark.parametrize("fast", [True, False])
def test_default_model_matches_reference(device, fast):
    """Four materials (air, lung, soft tissue, bone) for a cone, an oblique parallel and an axis-aligned view."""
    model = MaterialModel.default()
    hu = _ct(np.random.default_rng(3))
    vol = MaterialVolume.from_model(hu, model, device=device)
    step = 0.37
    for g in _geoms():
        o, d = _rays(g)
        got = path_lengths(vol, SPACING, o, d, step, fast=fast)
        assert got.shape == (12 * 14, 4)
        # the kernel's table read the NumPy way: only float32 sampling (fast) separates them
        ref = material_numpy.path_lengths(hu, SPACING, o, d, _tabulated(model), step)
        assert ref.max(axis=0).min() > 1e-4  # every channel is exercised
        for m in range(4):
            assert _rel(got[:, m], ref[:, m]) < (2e-5 if fast else 1e-9), (g.projection, m)
        # against the model's own formula: rho * fraction is quadratic in a transition band, so the 1-HU
        # table's linear interpolation is off by at most h^2/8 |f''| = 2.8e-6 g/cm^3 in the air|lung band
        # (f'' = 2 * 0.001 / 90 per HU^2), 1e-4 of the air channel here; elsewhere 2e-6
        exact = material_numpy.path_lengths(hu, SPACING, o, d, model.partial_density, step, hu_range=(-1024, 3071))
        for m in range(4):
            assert _rel(got[:, m], exact[:, m]) < (2e-4 if m == 0 else 5e-6), (g.projection, m)


def test_march_box_skips_empty_border_without_changing_result(device):
    """A zero-density border (HU at or below the table's last zero entry) shrinks the march box; sums stay."""
    model = LinearWater()
    hu = _ct(np.random.default_rng(5), pad=2, fill=-1024.0)
    tab = model.density_table()
    lo, hi = support_box(hu, tab.table, tab.hu_min, tab.step)
    # the non-empty voxels 2..n-3 on every axis, grown by the trilinear stencil's half voxel
    np.testing.assert_array_equal(lo, [1.5, 1.5, 1.5])
    np.testing.assert_array_equal(hi, np.asarray(SHAPE) - 1.5)
    vol = MaterialVolume(hu, tab.table, tab.hu_min, tab.step, device=device)
    for g in _geoms():
        o, d = _rays(g)
        full = path_lengths(vol, SPACING, o, d, 0.41, box=(np.zeros(3), np.asarray(SHAPE, float)), fast=False)
        boxed = path_lengths(vol, SPACING, o, d, 0.41, fast=False)
        ref = material_numpy.path_lengths(hu, SPACING, o, d, model.partial_density, 0.41)
        np.testing.assert_allclose(boxed, full, rtol=1e-12, atol=1e-15)
        assert _rel(boxed, ref) < 1e-7


def test_cropped_anisotropic_volume_from_a_larger_ct(device):
    """A crop of odd shape and a thin axis (2 voxels) behaves as the reference; fast falls back to float64 at 1."""
    model = MaterialModel.default()
    big = _ct(np.random.default_rng(11), shape=(14, 15, 16))
    for crop in [big[3:5, 2:13, 1:16], big[5:6, 4:9, 2:14]]:
        sp = (2.5, 0.7, 0.9)
        vol = MaterialVolume.from_model(crop, model, device=device)
        g = Geometry(detector_shape=(10, 11), pixel_pitch=(1.1, 1.1), sid=60.0, sdd=100.0, primary=20.0, secondary=70.0)
        o, d = _rays(g, crop.shape, sp)
        ref = material_numpy.path_lengths(crop, sp, o, d, _tabulated(model), 0.3)
        got = path_lengths(vol, sp, o, d, 0.3)
        assert np.abs(ref).sum() > 0
        assert _rel(got, ref) < 2e-5


def test_batched_views_equal_single_views_and_reference(device):
    model = MaterialModel.default()
    hu = _ct(np.random.default_rng(8))
    vol = MaterialVolume.from_model(hu, model, device=device)
    geoms = _geoms()
    rays = [_rays(g) for g in geoms]
    o = np.concatenate([r[0] for r in rays])
    d = np.concatenate([r[1] for r in rays])
    batch = path_lengths(vol, SPACING, o, d, 0.5, threads=2).reshape(3, 12 * 14, 4)
    for v, (ov, dv) in enumerate(rays):
        one = path_lengths(vol, SPACING, ov, dv, 0.5, threads=1)
        np.testing.assert_array_equal(batch[v], one)  # each ray writes only its own output
        ref = material_numpy.path_lengths(hu, SPACING, ov, dv, _tabulated(model), 0.5)
        assert _rel(batch[v], ref) < 2e-5


def test_uniform_water_cube_gives_density_times_length(device):
    """Closed form: 0 HU is all soft tissue at 1.000 g/cm^3 (the calibration's water point), so a ray
    along an axis of an 8-voxel cube of 1.25 mm voxels carries 1.0 g/cm^2 in soft tissue, 0 elsewhere."""
    model = MaterialModel.default()
    hu = np.zeros((8, 8, 8), np.float32)
    vol = MaterialVolume.from_model(hu, model, device=device)
    g = Geometry(detector_shape=(4, 4), pixel_pitch=(1.0, 1.0), projection="parallel")
    o, d = _rays(g, hu.shape, (1.25, 1.25, 1.25))
    for fast in (True, False):
        got = path_lengths(vol, (1.25, 1.25, 1.25), o, d, 0.3, fast=fast)
        np.testing.assert_allclose(got[:, model.names.index("soft_tissue")], 1.0, rtol=1e-6)
        others = [m for m in range(4) if model.names[m] != "soft_tissue"]
        np.testing.assert_allclose(got[:, others], 0.0, atol=1e-9)


@pytest.mark.parametrize("fast", [True, False])
def test_label_map_matches_reference(device, fast):
    """Label model: the nearest voxel's label picks the channel, density from the trilinear HU."""
    names = ("air", "soft_tissue", "bone", "titanium")
    model = MaterialModel.from_labels(names)
    rng = np.random.default_rng(21)
    hu = _ct(rng)
    labels = rng.integers(0, 4, SHAPE).astype(np.uint8)
    vol = MaterialVolume.from_model(hu, model, labels=labels, device=device)
    for g in _geoms()[:2]:
        o, d = _rays(g)
        got = path_lengths(vol, SPACING, o, d, 0.33, fast=fast)
        ref = material_numpy.path_lengths(
            hu, SPACING, o, d, model.partial_density, 0.33, labels=labels, hu_range=(-1024, 3071)
        )
        assert ref.min(axis=0).max() >= 0 and (ref.max(axis=0) > 1e-3).all()
        # a sample within float32 rounding of a voxel boundary may take the neighbour's label (fast)
        assert _rel(got, ref) < (1e-4 if fast else 5e-6)


def test_thread_count_does_not_change_result():
    model = MaterialModel.default()
    hu = _ct(np.random.default_rng(2), shape=(12, 12, 12))
    vol = MaterialVolume.from_model(hu, model)
    g = Geometry(detector_shape=(40, 40), pixel_pitch=(0.5, 0.5), sid=60.0, sdd=100.0, primary=10.0)
    o, d = _rays(g, hu.shape, (1.0, 1.0, 1.0))
    a = path_lengths(vol, (1.0, 1.0, 1.0), o, d, 0.5, threads=1)
    b = path_lengths(vol, (1.0, 1.0, 1.0), o, d, 0.5, threads=2)
    c = path_lengths(vol, (1.0, 1.0, 1.0), o, d, 0.5, threads=5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)


def test_bad_inputs_rejected():
    hu = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(ValueError, match=r"\(M, N\)"):
        MaterialVolume(hu, np.ones(5, np.float32), -1024, 1.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        MaterialVolume(hu, -np.ones((2, 5), np.float32), -1024, 1.0)
    with pytest.raises(ValueError, match="at most 64"):
        MaterialVolume(hu, np.ones((65, 5), np.float32), -1024, 1.0)
    with pytest.raises(ValueError, match="positive HU increment"):
        MaterialVolume(hu, np.ones((2, 5), np.float32), -1024, 0.0)
    with pytest.raises(ValueError, match="labels must be integers in 0..1"):
        MaterialVolume(hu, np.ones((2, 5), np.float32), -1024, 1.0, labels=np.full((4, 4, 4), 2))
    with pytest.raises(ValueError, match="labels shape"):
        MaterialVolume(hu, np.ones((2, 5), np.float32), -1024, 1.0, labels=np.zeros((4, 4, 3), int))
    with pytest.raises(ValueError, match="needs labels"):
        MaterialVolume.from_model(hu, MaterialModel.from_labels(("air", "bone")))
    with pytest.raises(ValueError, match="3-D"):
        MaterialVolume(np.zeros((4, 4)), np.ones((2, 5), np.float32), -1024, 1.0)
    assert material_warp.MAX_MATERIALS == 64

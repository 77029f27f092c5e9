"""The lut counts D in closed form (synxray.carm.counts) against the exact splat of every voxel (the kernels)."""

from __future__ import annotations

import numpy as np
import pytest

from synxray.carm import Geometry
from synxray.carm.counts import box_chords, box_counts, shell_tiles, silhouette_band
from synxray.carm.geometry import pixel_rays
from synxray.carm.projector import CarmProjector

SHAPE = (40, 36, 44)
SPACING = (1.2, 1.0, 0.8)
# (primary, secondary, pitch mm, projection): face-on, oblique, lateral, parallel; the box's silhouette inside
# the detector in each, so the band matters
VIEWS = [(0, 0, 1.6, "cone"), (30, 15, 1.6, "cone"), (90, 0, 2.0, "cone"), (20, 10, 1.6, "parallel")]


def _volume(seed=0):
    # tissue up to every face of the box: the worst case for the silhouette (a real CT has air at its sides)
    return np.random.default_rng(seed).integers(100, 255, SHAPE).astype(np.uint8)


def _geometry(prim, sec, pitch, proj, det=(64, 64)):
    return Geometry(detector_shape=det, pixel_pitch=(pitch, pitch), primary=prim, secondary=sec, projection=proj)


@pytest.mark.parametrize("view", VIEWS)
def test_box_chords_match_dense_sampling_of_the_box(view):
    g = _geometry(*view, det=(24, 24))
    chord = box_chords(g, SHAPE, SPACING)
    o, d = pixel_rays(g, SHAPE, SPACING)
    lo = -0.5 * np.asarray(SPACING)
    hi = (np.asarray(SHAPE) - 0.5) * np.asarray(SPACING)
    # midpoint rule over t in [0, 4000] mm: the part of each ray inside the box
    step = 0.02
    t = (np.arange(int(4000 / step)) + 0.5) * step
    for r, c in [(3, 5), (12, 12), (20, 2), (0, 23), (17, 19)]:
        p = o[r, c][None, :] + t[:, None] * d[r, c][None, :]
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        assert chord[r, c] == pytest.approx(inside.sum() * step, abs=2 * step)


def _exact_and_box(proj_kwargs, g):
    vol = _volume()
    out = {}
    for counts in ("exact", "box"):
        P = CarmProjector(vol, model="lut", spacing=SPACING, air_hu=None, counts=counts, **proj_kwargs)
        out[counts] = P.render(g).image.numpy()
    return out["exact"], out["box"], P


def test_box_counts_sum_to_the_exact_sum_of_every_voxel():
    # the box inside the detector: every voxel's weight lands on it, so sum(D) is sum(wscale / d**2) over voxels
    g = _geometry(30, 15, 2.0, "cone", det=(96, 96))
    D = box_counts(g, SHAPE, SPACING, (1, 1, 1), g.sid**2)
    P = g.matrix(SHAPE, SPACING)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in SHAPE], indexing="ij"), -1).reshape(-1, 3)
    d = idx @ P[2, :3] + P[2, 3]
    assert box_chords(g, SHAPE, SPACING)[[0, -1], :].max() == 0  # the silhouette is inside the detector
    assert D.sum() == pytest.approx(float((g.sid**2 / d**2).sum()), rel=2e-4)


def test_shell_tiles_cover_the_shell_once():
    shape, t = (23, 17, 30), (3, 2, 4)
    seen = np.zeros(shape, dtype=np.int32)
    for off, size in shell_tiles(shape, t, tile=7):
        seen[tuple(slice(o, o + n) for o, n in zip(off, size))] += 1
    core = np.zeros(shape, dtype=bool)
    core[3:-3, 2:-2, 4:-4] = True
    assert (seen[~core] == 1).all() and (seen[core] == 0).all()


def test_silhouette_band_grows_the_missing_rays_and_adds_short_chords():
    chord = np.full((8, 8), 10.0)
    chord[:, 0] = 0.0
    chord[5, 5] = 0.5
    band = silhouette_band(chord, radius=1, min_chord=1.0)
    assert band[:, :2].all() and not band[:, 2:5].any() and band[5, 5]


@pytest.mark.parametrize("view", VIEWS)
def test_hybrid_counts_are_exact_on_the_band_and_close_inside(backend_device, view):
    backend, device = backend_device
    g = _geometry(*view)
    vol = _volume()
    kw = dict(model="lut", spacing=SPACING, air_hu=None, backend=backend, device=device)
    E = CarmProjector(vol, counts="exact", **kw)
    P = CarmProjector(vol, counts="box", **kw)
    D_exact = E.lut_counts(g).astype(np.float64)
    D = P.lut_counts(g).astype(np.float64)
    tiles, voxels = P.last_count_tiles
    assert tiles > 0 and voxels < np.prod(SHAPE)  # the shell only, not the box
    sub = P.supersample_for(g)
    wscale = g.sid**2 if g.projection == "cone" else 1.0
    chord = box_chords(g, SHAPE, SPACING)
    box = box_counts(g, SHAPE, SPACING, sub, wscale, chord=chord)
    # the band is where the hybrid differs from the closed form; it covers the silhouette's two pixels
    band = (D != box.astype(np.float32)) | silhouette_band(chord, 2)
    assert (band >= silhouette_band(chord, 2)).all() and band.any() and not band.all()
    # on the band: the exact splat (the shell's sum, to float32 rounding of a different summation order)
    np.testing.assert_allclose(D[band], D_exact[band], rtol=2e-4, atol=1e-3 * D_exact.max())
    # inside: the closed form, off the exact sums by the lattice's beat only
    # (random voxels up to every face at 1.2 px footprints, the worst case: measured medians 0.06-0.42 %, maxima
    # 6.2 %; the chest CT's lut image is 0.01-0.09 gray levels RMSE off, bench/RESULTS.md)
    band &= chord > 0
    inner = ~band & (chord > 0)
    rel = np.abs(D[inner] - D_exact[inner]) / D_exact[inner]
    assert np.median(rel) < 0.005 and rel.max() < 0.10
    if view[:2] == (30, 15):
        # without the band the oblique silhouette is wrong by any factor (this is what the band is for)
        assert (np.abs(box[band] - D_exact[band]) > 0.5 * D_exact[band]).any()


@pytest.mark.parametrize("view", VIEWS)
def test_lut_image_with_box_counts_matches_exact_counts(backend_device, view):
    backend, device = backend_device
    g = _geometry(*view)
    a, b, P = _exact_and_box({"backend": backend, "device": device}, g)
    assert P.last_count_tiles is not None  # the closed form ran (footprint under the limit)
    m = a > 0
    rel = np.abs(b[m] - a[m]) / a[m]
    # tissue up to the box's faces, random voxels (the lattice's beat does not average out): measured medians up
    # to 0.29 % and maxima up to 8.5 % (oblique); a missing band gave factors of 2 to 100
    assert np.median(rel) < 0.005 and rel.max() < 0.10
    assert np.array_equal(b == 0, a == 0)


def test_levels_and_large_footprints_count_exactly():
    # a level's cell projects to 1.25 px or more: its counts are the exact splat (the closed form would not beat
    # with the lattice as the weights do)
    g = _geometry(30, 15, 0.5, "cone")
    vol = _volume()
    P = CarmProjector(vol, model="lut", spacing=SPACING, air_hu=None, counts="box", backend="numba")
    E = CarmProjector(vol, model="lut", spacing=SPACING, air_hu=None, counts="exact", backend="numba")
    a = E.render(g, lod=2).image.numpy()
    b = P.render(g, lod=2).image.numpy()
    assert P.last_count_tiles is None
    np.testing.assert_array_equal(a, b)


def test_bad_counts_are_refused_in_one_line():
    vol = _volume()
    with pytest.raises(ValueError, match="unknown counts 'fast'; choose one of auto, exact, box"):
        CarmProjector(vol, model="lut", counts="fast")
    with pytest.raises(ValueError, match="counts='box' is the area splat's closed form"):
        CarmProjector(vol, model="lut", splat="nearest", counts="box")
    assert CarmProjector(vol, model="lut", splat="nearest").counts == "exact"
    assert CarmProjector(vol, model="lut").counts == "box"


def test_gpu_branch_merges_the_band_on_the_device_with_the_same_image(monkeypatch):
    # off the CPU the band is not cut to S > 0 (S is not read back) and the tiles are summed and merged by torch
    # on the device; emulated on the CPU device as tests/_shared/test_device_resident.py does
    from synxray._shared import devices

    g = _geometry(30, 15, 1.6, "cone")
    vol = _volume()
    host = CarmProjector(vol, model="lut", spacing=SPACING, air_hu=None, backend="warp", device="cpu")
    a = host.render(g).image.numpy()
    monkeypatch.setattr(devices, "is_cpu", lambda device: False)
    gpu = CarmProjector(vol, model="lut", spacing=SPACING, air_hu=None, backend="warp", device="cpu")
    assert gpu.renderer.backend.is_cpu is False
    monkeypatch.setattr(gpu.renderer.backend.wp, "synchronize_device", lambda device=None: None)
    monkeypatch.setattr("torch.cuda.synchronize", lambda device=None: None)
    b = gpu.render(g).image.numpy()
    assert gpu.last_count_tiles[0] >= host.last_count_tiles[0] > 0
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-4)

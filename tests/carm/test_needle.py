"""The needle: its chord against dense sampling, where it appears, how it composites into each model."""

import math

import numpy as np
import pytest

import synxray
from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.needle import Needle, needle_chord
from synxray.carm.projector import render_carm
from tests.carm.carm_reference import AIR, pinhole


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
    row = pinhole(hub, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[0]  # 8.25 mm at magnification 2: row 48
    c_hub = pinhole(hub, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[1]
    c_tip = pinhole(tip, iso, sid, sdd, (pitch, pitch), (0, 0), (64, 96))[1]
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

"""2D/3D registration (issue 11): recover a known pose of the head phantom; the CLI end to end."""

import dataclasses

import numpy as np
import pytest
import torch

import synxray
from synxray.carm.geometry import Geometry
from synxray.carm.rays import RayProjector
from synxray.carm.registration import gradient_ncc, ncc, pose_error, register
from synxray.cli import main

SHAPE = (40, 40, 40)
SPACING = (2.0, 2.0, 2.0)


@pytest.fixture(scope="module")
def phantom():
    return synxray.head_phantom(SHAPE, hu=True)


def _truth():
    iso = (np.asarray(SHAPE) - 1) / 2 * np.asarray(SPACING)
    return Geometry(
        detector_shape=(48, 48),
        pixel_pitch=(3.0, 3.0),
        sid=500.0,
        sdd=800.0,
        primary=20.0,
        secondary=-10.0,
        inplane=5.0,
        isocenter=tuple(iso + [3.0, -2.0, 4.0]),
    )


def _start(true):
    return dataclasses.replace(
        true,
        primary=true.primary + 6.0,
        secondary=true.secondary - 5.0,
        inplane=true.inplane + 4.0,
        isocenter=tuple(np.asarray(true.isocenter) + [6.0, -8.0, 5.0]),
    )


def test_ncc_against_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 9, 11))
    ref = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert abs(float(ncc(torch.from_numpy(a), torch.from_numpy(b))) - ref) < 1e-12
    ga = np.corrcoef(np.diff(a, axis=0).ravel(), np.diff(b, axis=0).ravel())[0, 1]
    gb = np.corrcoef(np.diff(a, axis=1).ravel(), np.diff(b, axis=1).ravel())[0, 1]
    assert abs(float(gradient_ncc(torch.from_numpy(a), torch.from_numpy(b))) - 0.5 * (ga + gb)) < 1e-12
    # scale and offset do not matter
    assert abs(float(ncc(torch.from_numpy(3 * a + 2), torch.from_numpy(a))) - 1.0) < 1e-12


@pytest.mark.parametrize("similarity", ["ncc", "ncc+gncc"])
def test_register_recovers_known_pose(phantom, similarity):
    true = _truth()
    proj = RayProjector(phantom, spacing=SPACING, device="cpu")
    target = proj.integral(true)
    g0 = _start(true)
    rot0, dist0 = pose_error(true, g0)
    assert rot0 > 5 and dist0 > 10
    res = register(None, target, g0, projector=proj, similarity=similarity, scales=(4, 2, 1))
    rot, dist = pose_error(true, res.geometry)
    assert rot < 0.5 and dist < 1.0, (rot, dist)
    assert res.losses[-1] < res.losses[0] / 20
    assert res.geometry.detector_shape == g0.detector_shape and res.geometry.sid == g0.sid
    assert res.seconds > 0 and res.iterations == len(res.losses) == sum(n for _, n in res.levels)


def test_register_image_kind(phantom):
    true = _truth()
    proj = RayProjector(phantom, spacing=SPACING, device="cpu")
    image = torch.exp(-proj.integral(true).double())
    res = register(phantom, image.numpy(), _start(true), kind="image", spacing=SPACING, device="cpu")
    rot, dist = pose_error(true, res.geometry)
    assert rot < 0.5 and dist < 1.0, (rot, dist)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(target=np.zeros((48, 48))), "constant"),
        (dict(target=np.ones((10, 48))), "does not match geometry0.detector_shape"),
        (dict(target=np.full((48, 48), np.nan)), "NaN"),
        (dict(similarity="mi"), "unknown similarity"),
        (dict(kind="image"), "transmission image in"),
        (dict(scales=(16,)), "no level"),
    ],
)
def test_register_rejects_bad_input(phantom, kw, match):
    true = _truth()
    args = dict(target=np.random.default_rng(0).normal(size=(48, 48)) + 5)
    args.update(kw)
    target = args.pop("target")
    with pytest.raises(ValueError, match=match):
        register(phantom, target, true, spacing=SPACING, device="cpu", **args)


def test_cli_register(tmp_path, phantom, capsys):
    true = _truth()
    vol = tmp_path / "ct.npy"
    np.save(vol, phantom)
    proj = RayProjector(phantom, device="cpu", spacing=(1.0, 1.0, 1.0))  # .npy input: 1 mm voxels
    iso = (np.asarray(SHAPE) - 1) / 2
    true = dataclasses.replace(true, isocenter=tuple(iso + [1.5, -1.0, 2.0]), pixel_pitch=(1.5, 1.5))
    xray = tmp_path / "xray.npy"
    np.save(xray, proj.integral(true).numpy())
    g0 = dataclasses.replace(true, primary=true.primary + 5.0, isocenter=tuple(np.asarray(true.isocenter) + 4.0))
    g0.save(tmp_path / "g0.json")
    out = tmp_path / "g.json"
    rc = main(
        ["register", str(vol), str(xray), "--geometry", str(tmp_path / "g0.json"), "-o", str(out), "--device", "cpu"]
    )
    assert rc == 0, capsys.readouterr().err
    fitted = Geometry.load(out)
    rot, dist = pose_error(true, fitted)
    # a 40 mm phantom: the depth offset only changes the magnification, by 0.2% per mm
    assert rot < 1.0 and dist < 2.0, (rot, dist)
    assert pose_error(true, g0)[1] > 6
    assert "wrote" in capsys.readouterr().out


def test_cli_register_errors(tmp_path, phantom, capsys):
    vol = tmp_path / "ct.npy"
    np.save(vol, phantom)
    _truth().save(tmp_path / "g0.json")
    np.save(tmp_path / "small.npy", np.ones((5, 5)))
    cases = [
        (
            ["--geometry", str(tmp_path / "missing.json"), "-o", str(tmp_path / "g.json")],
            str(tmp_path / "small.npy"),
            "no such file",
        ),
        (
            ["--geometry", str(tmp_path / "g0.json"), "-o", str(tmp_path / "g.json")],
            str(tmp_path / "small.npy"),
            "does not match the detector_shape",
        ),
        (
            ["--geometry", str(tmp_path / "g0.json"), "-o", str(tmp_path / "g.txt")],
            str(tmp_path / "small.npy"),
            "must end in .json",
        ),
        (
            ["--geometry", str(tmp_path / "g0.json"), "-o", str(tmp_path / "g.json")],
            str(tmp_path / "x.bmp"),
            "unknown type",
        ),
    ]
    for extra, xray, msg in cases:
        rc = main(["register", str(vol), xray, *extra])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and "Traceback" not in err, err
        assert not (tmp_path / "g.json").exists()


def _fine_case():
    # an 80^3 phantom at 1 mm under 48^2 pixels of 3.5 mm (2.2 mm at the isocentre): volume levels 1 (2 mm)
    # and 2 (4 mm) fit the coarser pyramid levels
    shape, spacing = (80, 80, 80), (1.0, 1.0, 1.0)
    iso = (np.asarray(shape) - 1) / 2 * np.asarray(spacing)
    true = dataclasses.replace(_truth(), pixel_pitch=(3.5, 3.5), isocenter=tuple(iso + [3.0, -2.0, 4.0]))
    proj = RayProjector(synxray.head_phantom(shape, hu=True), spacing=spacing, device="cpu")
    return true, proj, proj.integral(true)


@pytest.mark.slow
def test_register_auto_level_renders_coarse_volume_levels_and_recovers_the_pose():
    true, proj, target = _fine_case()
    res = register(None, target, _start(true), projector=proj, scales=(4, 2, 1))
    assert sorted(proj._register_levels) == [0, 1, 2]  # made once, kept for the next registration
    rot, dist = pose_error(true, res.geometry)
    assert rot < 1.0 and dist < 1.0, (rot, dist)
    with pytest.raises(ValueError, match="lod"):
        register(None, target, _start(true), projector=proj, lod=9)


@pytest.mark.parametrize("lod", [1, 2])
def test_register_on_a_volume_level_keeps_the_ct_frame(lod):
    # started at the true pose, a fit on level L stays there: the level's frame is shifted by (2**L - 1) / 2
    # voxels (0.87 or 2.6 mm), which, left in, would move the fitted isocentre by about that much
    from synxray.carm.levels import level_offset

    true, proj, target = _fine_case()
    res = register(None, target, true, projector=proj, scales=(1,), lod=lod)
    rot, dist = pose_error(true, res.geometry)
    assert rot < 0.5 and dist < 0.5 * np.linalg.norm(level_offset((1.0, 1.0, 1.0), lod)), (rot, dist)

"""The ``carm`` recipe on a 32^3 phantom: plan, files, independent renders, verify, resume, torch dataset.

Images are checked against :func:`synxray.render_carm` of the stored pose, masks against a direct
render of the material's HU fraction, landmarks against the cone-beam formula written out here.
"""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from synxray.carm import Geometry, render_carm
from synxray.cli import main
from synxray.datasets.carm_plan import MATERIALS, plan_carm, transmission_u16
from synxray.datasets.sources import load_ct_source
from synxray.physics.materials import MaterialModel

CT = "phantom:32"
CENTRE = [15.5, 15.5, 15.5]
LANDMARKS = [CENTRE, [2.0, 30.0, 5.0]]
ARGS = [CT, "--views", "5", "--seed", "4", "--size", "32", "--block", "2", "--quiet", "--workers", "1"]


def _tree(root):
    root = Path(root)
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _records(root):
    return [json.loads(line) for line in (Path(root) / "manifest.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def hu():
    _, spacing, _, vol = load_ct_source(CT, hu=True)
    return np.asarray(vol, np.float32), tuple(spacing)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("carm")
    (d / "lm.json").write_text(json.dumps(LANDMARKS))
    out = d / "ds"
    assert main(["dataset", "carm", *ARGS, "--landmarks", str(d / "lm.json"), "-o", str(out)]) == 0
    return out


def test_plan_is_deterministic_per_seed():
    a = plan_carm([CT], 6, 11, detector_shape=(16, 16))
    b = plan_carm([CT], 6, 11, detector_shape=(16, 16))
    c = plan_carm([CT], 6, 12, detector_shape=(16, 16))
    short = plan_carm([CT], 3, 11, detector_shape=(16, 16))
    poses = [p for t in a.tasks for p in t["poses"]]
    assert poses == [p for t in b.tasks for p in t["poses"]]
    other = [p for t in c.tasks for p in t["poses"]]
    assert all(p["primary"] != q["primary"] and p["isocenter"] != q["isocenter"] for p, q in zip(poses, other))
    assert [p for t in short.tasks for p in t["poses"]] == poses[:3]  # a view's pose is its index's draw
    for p in poses:
        assert -40 <= p["primary"] <= 40 and -20 <= p["secondary"] <= 20
        assert 700 <= p["sid"] <= 800 and 1100 <= p["sdd"] <= 1300
        assert np.all(np.abs(np.asarray(p["isocenter"]) - 15.5) <= 10.0)
    assert len({(p["primary"], p["secondary"]) for p in poses}) == 6


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"n_views": 0}, "n_views must be an integer"),
        ({"n_views": 1_000_001}, "n_views must be an integer of at least 1 and at most 1000000"),
        ({"primary": (10, -10)}, "primary has min 10 > max -10"),
        ({"sid": (700, 1200)}, "sdd min 1100 mm is less than sid max 1200"),
        ({"iso_jitter_mm": -1.0}, "iso_jitter_mm"),
        ({"detector_shape": (4, 4)}, "detector_shape"),
        ({"model": "xyz"}, "unknown model"),
        ({"landmarks": [[1.0, 2.0]]}, r"\(K, 3\)"),
        ({"landmarks": [[40.0, 1.0, 1.0]]}, "lies outside CT 0"),
        ({"image_format": "jpeg"}, "unknown image_format 'jpeg'"),
        ({"physics": {"noise": True}}, "physics options noise need model='physics'"),
        ({"model": "physics", "physics": {"energy_kev": 60, "kvp": 80}}, "not both"),
        ({"model": "physics", "physics": {"mas": -1}}, "physics mas must be a positive number"),
        ({"needle": {"hub": (1, 1, 1), "tip": (1, 1, 1)}}, "needle hub and tip must differ"),
        ({"labels": ["a.npy", "b.npy"]}, "2 label maps for 1 CTs"),
    ],
)
def test_bad_input_one_line(kw, match):
    args = {"cts": [CT], "n_views": 2, "seed": 0, **kw}
    with pytest.raises(ValueError, match=match) as e:
        plan_carm(args.pop("cts"), args.pop("n_views"), args.pop("seed"), **args)
    assert "\n" not in str(e.value)


def test_cli_bad_input_exit_2_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["dataset", "carm", CT, "--views", "3", "--sdd", "900", "800", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sdd has min 900 > max 800" in err[0]
    assert not out.exists()


def test_files_poses_and_images(built, hu):
    vol, spacing = hu
    plan = plan_carm([CT], 5, 4, detector_shape=(32, 32), block=2, landmarks=LANDMARKS)
    recs = _records(built)
    assert [r["index"] for r in recs] == list(range(5))
    planned = {i: Geometry.from_dict(p) for t in plan.tasks for i, p in zip(t["views"], t["poses"])}
    for r in recs:
        g = Geometry.load(built / r["files"]["pose"])
        assert g == planned[r["index"]]
        img = np.asarray(Image.open(built / r["files"]["image"]))
        assert img.dtype == np.uint16 and img.shape == (32, 32)
        ref = render_carm(vol, g, model="attenuation", spacing=spacing, device="cpu")
        assert np.array_equal(img, transmission_u16(ref.image.cpu().numpy()))  # bit for bit
        want = transmission_u16(np.exp(-ref.integral.cpu().numpy().astype(np.float64)))
        assert np.abs(img.astype(np.int64) - want).max() <= 1  # the image is exp(-integral), float32 rounding
        assert img.min() < 60000 and img.max() == 65535  # the phantom absorbs, air around it does not


def test_lut_model_images(tmp_path, hu):
    vol, spacing = hu
    out = tmp_path / "lut"
    assert (
        main(["dataset", "carm", CT, "--views", "2", "--size", "32", "--model", "lut", "--quiet", "-o", str(out)]) == 0
    )
    for r in _records(out):
        g = Geometry.load(out / r["files"]["pose"])
        ref = render_carm(vol, g, model="lut", spacing=spacing, device="cpu").image.cpu().numpy()
        img = np.asarray(Image.open(out / r["files"]["image"]))
        assert np.array_equal(img, transmission_u16(ref.astype(np.float64) / 255.0))
        assert img.max() > 30000 and img.min() == 0  # body bright, air dark


def test_landmarks_project_by_the_cone_formula(built, hu):
    vol, spacing = hu
    for r in _records(built):
        g = Geometry.load(built / r["files"]["pose"])
        pts = json.loads((built / r["files"]["landmarks"]).read_text())["points"]
        for (row, col, vis), p in zip(pts, LANDMARKS):
            # CT frame (axis 0, 1, 2) -> (x, y, z) = (axis 1, axis 2, axis 0) about the isocentre, rotated
            c = np.asarray(p) - np.asarray(g.isocenter)
            x = g.rotation() @ np.array([c[1], c[2], c[0]])
            d = x[2] + g.sid
            u, v = g.sdd * x[0] / d, g.sdd * x[1] / d
            want = (u / g.pixel_pitch[0] + 15.5, v / g.pixel_pitch[1] + 15.5)
            assert abs(row - want[0]) < 1e-6 and abs(col - want[1]) < 1e-6
            assert vis == int(-0.5 <= want[0] < 31.5 and -0.5 <= want[1] < 31.5)
    plan = plan_carm([CT], 2, 0, detector_shape=(32, 32), iso_jitter_mm=0.0, landmarks=[CENTRE])
    from synxray.datasets.carm_plan import project_landmarks

    for p in plan.tasks[0]["poses"]:
        (row, col, vis) = project_landmarks(Geometry.from_dict(p), [CENTRE], vol.shape, spacing)[0]
        assert abs(row - 15.5) < 1e-9 and abs(col - 15.5) < 1e-9 and vis == 1.0  # the principal point
    g = Geometry.from_dict(plan.tasks[0]["poses"][0])
    src = g.source(vol.shape, spacing)
    behind = np.asarray(CENTRE) + 1.5 * (src - np.asarray(CENTRE))  # beyond the source
    fine = Geometry.from_dict({**g.to_dict(), "pixel_pitch": [0.05, 0.05]})  # a 1.6 mm detector
    lm = project_landmarks(g, [behind], vol.shape, spacing)
    assert lm[0, 2] == 0.0 and np.isnan(lm[0, :2]).all()
    lm = project_landmarks(fine, [CENTRE, [2.0, 30.0, 5.0]], vol.shape, spacing)
    assert lm[0, 2] == 1.0 and lm[1, 2] == 0.0 and not (-0.5 <= lm[1, 0] < 31.5 and -0.5 <= lm[1, 1] < 31.5)


def test_masks_and_lengths_match_direct_material_renders(built, hu):
    vol, spacing = hu
    frac = MaterialModel.default().fractions(vol)
    r = _records(built)[1]
    g = Geometry.load(built / r["files"]["pose"])
    seen = 0
    for k, m in enumerate(MATERIALS):
        direct = (
            render_carm(
                (1000.0 * (frac[k] - 1.0)).astype(np.float32),
                g,
                model="attenuation",
                spacing=spacing,
                mu_water=1.0,
                device="cpu",
            )
            .integral.cpu()
            .numpy()
        )
        length = np.load(built / r["files"][f"length_{m}"], allow_pickle=False)
        mask = np.asarray(Image.open(built / r["files"][f"mask_{m}"]))
        assert length.dtype == np.float32 and mask.dtype == np.uint8
        np.testing.assert_allclose(length, direct, rtol=1e-6, atol=1e-6)
        assert np.array_equal(mask > 0, direct > 0) and set(np.unique(mask)) <= {0, 255}
        seen += int((mask > 0).any())
    assert seen >= 3  # the phantom has air, soft tissue and bone
    # every material's length is at most the chord through the CT box along the same ray
    total = sum(np.load(built / r["files"][f"length_{m}"]) for m in MATERIALS)
    box = render_carm(np.zeros_like(vol), g, model="attenuation", spacing=spacing, mu_water=1.0, device="cpu")
    np.testing.assert_allclose(total, box.integral.cpu().numpy(), rtol=1e-4, atol=1e-3)  # fractions sum to 1


def test_verify_passes_then_finds_damage(built, tmp_path, capsys):
    assert main(["dataset", "verify", str(built)]) == 0
    assert "ok, carm dataset, 5 records, 55 files" in capsys.readouterr().out
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(built, copy)
    rel = _records(copy)[2]["files"]["length_bone"]
    data = bytearray((copy / rel).read_bytes())
    data[-1] ^= 1
    (copy / rel).write_bytes(bytes(data))
    assert main(["dataset", "verify", str(copy)]) == 1
    assert f"{rel}: sha256 differs from the manifest" in capsys.readouterr().err


def test_killed_build_resumes_to_identical_bytes(tmp_path, built, hu):
    out = tmp_path / "killed"
    vol, _ = hu
    np.save(tmp_path / "lab.npy", np.where(vol > 300, 2, np.where(vol > -500, 1, 0)).astype(np.uint8))  # from HU
    (tmp_path / "lm.json").write_text(json.dumps(LANDMARKS))
    args = [CT, "--views", "14", "--seed", "4", "--size", "32", "--block", "1", "--quiet", "--workers", "1"]
    args += ["--labels", str(tmp_path / "lab.npy"), "--landmarks", str(tmp_path / "lm.json")]
    proc = subprocess.Popen(
        [sys.executable, "-m", "synxray.cli", "dataset", "carm", *args, "-o", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    parts = out / ".work" / "parts"
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            if parts.is_dir() and len(list(parts.glob("*.jsonl"))) >= 2:
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = len(list(parts.glob("*.jsonl")))
    assert proc.returncode == -signal.SIGKILL and 2 <= done < 14, f"kill was not mid-run ({done} parts)"
    (parts / "carm-ct0-00000.jsonl").unlink()  # a lost part: its view is rendered again
    assert main(["dataset", "carm", *args, "-o", str(out)]) == 0
    assert main(["dataset", "verify", str(out)]) == 0
    recs = _records(out)  # 14 distinct views, none twice
    assert [r["index"] for r in recs] == list(range(14))
    assert len({r["sha256"]["image"] for r in recs}) == 14 and len({r["sha256"]["pose"] for r in recs}) == 14
    assert all(set(r["files"]) >= {"mask_1", "mask_2", "length_1", "length_2", "landmarks"} for r in recs)
    clean = tmp_path / "clean"
    assert main(["dataset", "carm", *args, "-o", str(clean)]) == 0
    assert _tree(out) == _tree(clean)
    # the first views of a 14-view build are the 5-view build's (same seed, same indices)
    assert (out / "views/000003/image.png").read_bytes() == (built / "views/000003/image.png").read_bytes()


def test_carm_views_with_two_workers(built):
    import torch
    from torch.utils.data import DataLoader

    from synxray.datasets import CarmViews

    ds = CarmViews(built)
    assert len(ds) == 5
    item = ds[0]
    g = Geometry.load(built / "views/000000/pose.json")
    assert torch.equal(item["pose"], torch.tensor([g.primary, g.secondary, g.inplane, *g.isocenter]).float())
    np.testing.assert_array_equal(item["matrix"][:3].numpy(), g.matrix((32, 32, 32), (1.0, 1.0, 1.0)))
    img = np.asarray(Image.open(built / "views/000000/image.png")).astype(np.float32) / 65535
    assert torch.equal(item["image"][0], torch.from_numpy(img))
    batches = list(DataLoader(ds, batch_size=2, num_workers=2))
    assert [b["image"].shape[0] for b in batches] == [2, 2, 1]
    b = batches[0]
    assert b["image"].shape == (2, 1, 32, 32) and b["image"].dtype == torch.float32
    assert 0.0 <= float(b["image"].min()) and float(b["image"].max()) <= 1.0
    assert b["pose"].shape == (2, 6) and b["matrix"].shape == (2, 4, 4)
    assert b["masks"].shape == (2, len(MATERIALS), 32, 32) and b["lengths"].shape == (2, len(MATERIALS), 32, 32)
    assert b["landmarks"].shape == (2, 2, 3)
    assert torch.equal(torch.cat([x["index"] for x in batches]), torch.arange(5))


def test_two_workers_give_the_same_bytes(built, tmp_path):
    (tmp_path / "lm.json").write_text(json.dumps(LANDMARKS))
    out = tmp_path / "w2"
    args = [a if a != "1" else "2" for a in ARGS]  # --workers 2
    assert args[-1] == "2"
    assert main(["dataset", "carm", *args, "--landmarks", str(tmp_path / "lm.json"), "-o", str(out)]) == 0
    assert _tree(out) == _tree(built)


# --- label volumes, physics options, float images, needle, Dask, pose.json round trip -------------
# A 20 x 24 x 22 NIfTI CT of 1.25 mm voxels (water body, a bone block) and its label map: a cube
# of label 3 and a small block of label 7.  The NIfTI's voxel axes (i, j, k) are the CT's
# (column, row, slice), so the arrays below are written transposed.
SP = 1.25
CUBE = (slice(6, 16), slice(8, 20), slice(5, 14))  # voxels of label 3, (slice, row, column)
SMALL = (slice(2, 5), slice(3, 6), slice(3, 6))  # label 7
NLM = [[10.0, 15.0, 12.5], [3.0, 26.0, 5.0]]  # landmarks, CT-frame mm
NARGS = ["--views", "4", "--seed", "9", "--size", "40", "--block", "2", "--quiet", "--workers", "1"]


def _save_nifti(arr, path):
    import nibabel as nib

    nib.save(nib.Nifti1Image(np.transpose(arr, (2, 1, 0)), np.diag([SP, SP, SP, 1.0])), str(path))


@pytest.fixture(scope="module")
def nifti(tmp_path_factory):
    d = tmp_path_factory.mktemp("nifti")
    shape = (20, 24, 22)
    z, y, x = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    body = ((z - 9.5) / 9.0) ** 2 + ((y - 11.5) / 11.0) ** 2 + ((x - 10.5) / 10.0) ** 2 <= 1.0
    hu = np.where(body, 40.0, -1000.0).astype(np.float32)
    hu[8:12, 10:14, 9:13] = 900.0
    lab = np.zeros(shape, np.int16)
    lab[CUBE] = 3
    lab[SMALL] = 7
    _save_nifti(hu, d / "ct.nii.gz")
    _save_nifti(lab, d / "lab.nii.gz")
    np.save(d / "lab.npy", lab.astype(np.int32))
    _save_nifti(lab[:, :, :-1], d / "short.nii.gz")
    (d / "lm.json").write_text(json.dumps(NLM))
    _, spacing, _, got = load_ct_source(str(d / "ct.nii.gz"), hu=True)
    assert got.shape == shape and tuple(spacing) == (SP, SP, SP) and np.array_equal(got, hu)  # the CT as planned
    return d


@pytest.fixture(scope="module")
def labelled(nifti):
    out = nifti / "ds"
    args = [
        str(nifti / "ct.nii.gz"),
        *NARGS,
        "--labels",
        str(nifti / "lab.nii.gz"),
        "--landmarks",
        str(nifti / "lm.json"),
    ]
    assert main(["dataset", "carm", *args, "-o", str(out)]) == 0
    return out


def _chord(g, shape, spacing, box_vox):
    """Analytic chord (mm) of every pixel's ray through a voxel block (slab intersection with its box).

    Also a mask of the rays whose crossing of each face's ramp (the half voxel either side of the
    face, where the interpolated 0/1 indicator rises from 0 to 1) stays half a voxel clear of the
    other faces: there the indicator along the ray is one linear ramp, whose integral is the chord.
    Near an edge the interpolation rounds the block off.
    """
    sp = np.asarray(spacing, np.float64)
    lo = np.array([s.start - 0.5 for s in box_vox]) * sp  # the block's outer voxel faces
    hi = np.array([s.stop - 0.5 for s in box_vox]) * sp
    src = g.source(shape, spacing)
    d = g.pixel_points(shape, spacing) - src
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    with np.errstate(divide="ignore"):
        t0, t1 = (lo - src) / d, (hi - src) / d
    enter = np.minimum(t0, t1).max(axis=-1)
    leave = np.maximum(t0, t1).min(axis=-1)
    chord = np.clip(leave - np.maximum(enter, 0.0), 0.0, None)
    clear = chord > 0
    for t, a in ((enter, np.minimum(t0, t1).argmax(axis=-1)), (leave, np.maximum(t0, t1).argmin(axis=-1))):
        da = np.take_along_axis(np.abs(d), a[..., None], -1)[..., 0]
        half = 0.5 * sp[a] / np.maximum(da, 1e-12)  # ray length across half a voxel of the face's axis
        for tt in (t - half, t + half):
            x = src + tt[..., None] * d
            margin = np.minimum(x - lo, hi - x) / sp - 0.5  # voxels inside the box shrunk by half a voxel
            np.put_along_axis(margin, a[..., None], np.inf, -1)  # the face's own axis ramps: not checked
            clear &= margin.min(axis=-1) >= 0.0
    return chord, clear


def test_label_lengths_equal_the_analytic_chord(labelled, nifti):
    recs = _records(labelled)
    assert json.loads((labelled / "dataset.json").read_text())["config"]["materials"] == ["3", "7"]
    checked = {"3": 0, "7": 0}
    for r in recs:
        assert set(r["files"]) == {"image", "pose", "mask_3", "length_3", "mask_7", "length_7", "landmarks"}
        g = Geometry.load(labelled / r["files"]["pose"])
        shape = (20, 24, 22)
        for name, box in (("3", CUBE), ("7", SMALL)):
            length = np.load(labelled / r["files"][f"length_{name}"], allow_pickle=False)
            mask = np.asarray(Image.open(labelled / r["files"][f"mask_{name}"]))
            want, core = _chord(g, shape, (SP, SP, SP), box)
            assert length.dtype == np.float32 and length.shape == (40, 40)
            assert np.array_equal(mask > 0, length > 0) and set(np.unique(mask)) <= {0, 255}
            core &= want >= 0.5 * want.max()  # short chords: the half-voxel sampling of the ramps shows
            checked[name] += int(core.sum())
            err = np.abs(length[core] - want[core]) / want[core]
            assert err.max(initial=0.0) < 0.01, (name, float(err.max(initial=0.0)))
            assert np.all(length[want == 0] < 0.75 * SP * 2)  # outside: at most the interpolated rim
            assert (length[want > 0] > 0).all()  # every ray through the block is in the mask
    assert checked["3"] >= 40  # (the 3-voxel block of label 7 has few rays clear of its edges)


def test_landmarks_equal_the_geometry_matrix(labelled):
    for r in _records(labelled):
        g = Geometry.load(labelled / r["files"]["pose"])
        P = g.matrix((20, 24, 22), (SP, SP, SP))
        pts = json.loads((labelled / r["files"]["landmarks"]).read_text())["points"]
        for (row, col, vis), p in zip(pts, NLM):
            h = P @ np.array([*(np.asarray(p) / SP), 1.0])
            assert abs(row - h[0] / h[2]) <= 1e-6 and abs(col - h[1] / h[2]) <= 1e-6
            assert vis == int(h[2] > 0 and -0.5 <= h[0] / h[2] < 39.5 and -0.5 <= h[1] / h[2] < 39.5)


def test_npy_labels_give_the_same_files(labelled, nifti):
    out = nifti / "ds_npy"
    args = [str(nifti / "ct.nii.gz"), *NARGS, "--labels", str(nifti / "lab.npy"), "--landmarks", str(nifti / "lm.json")]
    assert main(["dataset", "carm", *args, "-o", str(out)]) == 0
    a, b = _tree(out), _tree(labelled)
    views = [k for k in a if k.startswith("views/")]
    assert views and all(a[k] == b[k] for k in views)


@pytest.mark.parametrize(
    "which, match",
    [
        ("short.nii.gz", r"shape \(20, 24, 21\) differs from the CT's \(20, 24, 22\)"),
        ("missing.nii.gz", "no such file"),
        ("float.npy", "not all integers"),
        ("spacing.nii.gz", r"spacing \(2.0, 2.0, 2.0\) mm differs from the CT's \(1.25, 1.25, 1.25\) mm"),
    ],
)
def test_bad_labels_exit_2_one_line_nothing_written(nifti, tmp_path, capsys, which, match):
    import nibabel as nib

    np.save(tmp_path / "float.npy", np.full((20, 24, 22), 0.5))
    lab = np.asarray(nib.load(str(nifti / "lab.nii.gz")).dataobj)
    nib.save(nib.Nifti1Image(lab, np.diag([2.0, 2.0, 2.0, 1.0])), str(tmp_path / "spacing.nii.gz"))
    src = nifti / which if (nifti / which).exists() or which == "missing.nii.gz" else tmp_path / which
    out = tmp_path / "x"
    assert main(["dataset", "carm", str(nifti / "ct.nii.gz"), *NARGS, "--labels", str(src), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and __import__("re").search(match, err[0]), err
    assert not out.exists()


def test_pose_json_rendered_by_synxray_carm_is_the_stored_image(labelled, nifti, tmp_path, capsys):
    r = _records(labelled)[2]
    x = tmp_path / "x.npy"
    pose = str(labelled / r["files"]["pose"])
    assert main(["carm", str(nifti / "ct.nii.gz"), "--geometry", pose, "--model", "attenuation", "-o", str(x)]) == 0
    stored = np.asarray(Image.open(labelled / r["files"]["image"]))
    assert np.array_equal(transmission_u16(np.load(x)), stored)  # bit for bit
    # the float format stores the image itself: the same bytes of values as synxray carm's .npy
    out = tmp_path / "npy"
    assert main(["dataset", "carm", str(nifti / "ct.nii.gz"), *NARGS, "--image-format", "npy", "-o", str(out)]) == 0
    r = _records(out)[2]
    assert r["files"]["image"].endswith("image.npy") and "sizes" in r
    img = np.load(out / r["files"]["image"], allow_pickle=False)
    assert img.dtype == np.float32 and np.array_equal(img, np.load(x))
    assert main(["dataset", "verify", str(out)]) == 0


def test_physics_noise_seeded_per_view_and_float_tiff(nifti, tmp_path):
    import tifffile

    base = [str(nifti / "ct.nii.gz"), *NARGS, "--model", "physics", "--energy", "60", "--mas", "0.05"]
    a, b, quiet = tmp_path / "a", tmp_path / "b", tmp_path / "q"
    assert main(["dataset", "carm", *base, "--noise", "--image-format", "tiff", "-o", str(a)]) == 0
    assert main(["dataset", "carm", *base, "--noise", "--image-format", "tiff", "-o", str(b)]) == 0
    assert main(["dataset", "carm", *base, "--image-format", "tiff", "-o", str(quiet)]) == 0
    assert _tree(a) == _tree(b)  # a rerun gives the same bytes
    recs = _records(a)
    seeds = [r["noise_seed"] for r in recs]
    assert len(set(seeds)) == len(seeds)
    from synxray.datasets.carm_plan import view_noise_seed

    assert seeds == [view_noise_seed(9, i) for i in range(4)]
    for r in recs:
        noisy = tifffile.imread(a / r["files"]["image"])
        clean = tifffile.imread(quiet / r["files"]["image"])
        assert noisy.dtype == np.float32 and noisy.shape == (40, 40)
        assert not np.array_equal(noisy, clean) and abs(float(noisy.mean() - clean.mean())) < 0.05
    # synxray carm with the view's pose and noise seed renders the stored noisy image
    r = recs[1]
    x = tmp_path / "x.npy"
    cmd = ["carm", str(nifti / "ct.nii.gz"), "--geometry", str(a / r["files"]["pose"]), "--model", "physics"]
    cmd += ["--energy", "60", "--mas", "0.05", "--noise", "--seed", str(r["noise_seed"]), "--look", "transmission"]
    assert main([*cmd, "-o", str(x)]) == 0
    assert np.array_equal(np.load(x), tifffile.imread(a / r["files"]["image"]))


def test_needle_chord_by_sampling_the_rays(nifti, tmp_path):
    from synxray.carm.geometry import pixel_rays

    hub, tip = np.array([4.0, 6.0, 5.0]), np.array([18.0, 22.0, 20.0])
    out = tmp_path / "needle"
    needle = ["--needle", *map(str, [*hub, *tip]), "--needle-radius", "1.0", "--needle-tip", "0"]
    assert main(["dataset", "carm", str(nifti / "ct.nii.gz"), *NARGS, *needle, "-o", str(out)]) == 0
    plain = tmp_path / "plain"
    assert main(["dataset", "carm", str(nifti / "ct.nii.gz"), *NARGS, "-o", str(plain)]) == 0
    axis = (tip - hub) / np.linalg.norm(tip - hub)
    L = float(np.linalg.norm(tip - hub))
    for r in _records(out)[:2]:
        chord = np.load(out / r["files"]["needle_chord"], allow_pickle=False)
        assert chord.dtype == np.float32 and chord.shape == (40, 40) and chord.max() > 1.5
        g = Geometry.load(out / r["files"]["pose"])
        o, d = pixel_rays(g, (20, 24, 22), (SP, SP, SP))
        hit = np.argwhere(chord > 0)
        pick = [tuple(p) for p in hit[:: max(1, len(hit) // 12)]] + [(0, 0), (39, 39)]
        t = np.arange(0.0, 2000.0, 0.002)
        for p in pick:
            x = o[p] + t[:, None] * d[p]  # points along the ray, mm
            a = (x - hub) @ axis
            inside = (a >= 0) & (a <= L) & (np.linalg.norm(x - hub - a[:, None] * axis, axis=1) <= 1.0)
            assert abs(inside.sum() * 0.002 - chord[p]) < 0.01
        img = np.asarray(Image.open(out / r["files"]["image"])).astype(np.int64)
        ref = np.asarray(Image.open(plain / r["files"]["image"])).astype(np.int64)
        assert (img[chord > 0.5] < ref[chord > 0.5]).all() and np.array_equal(img[chord == 0], ref[chord == 0])


@pytest.mark.slow
def test_dask_local_cluster_and_scheduler_address_give_the_bytes_of_one_worker(labelled, nifti, tmp_path):
    from distributed import LocalCluster

    args = [
        str(nifti / "ct.nii.gz"),
        *NARGS,
        "--labels",
        str(nifti / "lab.nii.gz"),
        "--landmarks",
        str(nifti / "lm.json"),
    ]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        out = tmp_path / "address"
        assert main(["dataset", "carm", *args, "--scheduler", cluster.scheduler_address, "-o", str(out)]) == 0
        workers = cluster.scheduler_info["workers"]
        assert len(workers) == 2
    assert _tree(out) == _tree(labelled)
    local = tmp_path / "local"
    two = [a if a != "1" else "2" for a in args]
    assert main(["dataset", "carm", *two, "--scheduler", "local", "-o", str(local)]) == 0
    assert _tree(local) == _tree(labelled)


def test_dicom_series_labels(tmp_path):
    from tests.ct.ct_factory import write_series

    shape = (12, 16, 14)
    hu = np.full(shape, -1000.0)
    hu[2:10, 3:13, 2:12] = 40.0
    lab = np.zeros(shape, np.int16)
    lab[4:8, 5:11, 4:9] = 5
    kw = {"dz": SP, "pixel_spacing": (SP, SP)}
    write_series(tmp_path / "ct", hu, **kw)
    write_series(tmp_path / "seg", lab, intercept=0.0, series_uid="1.2.826.0.1.3680043.10.2", **kw)
    np.save(tmp_path / "seg.npy", lab)
    _, spacing, _, got = load_ct_source(str(tmp_path / "ct"), hu=True)
    assert got.shape == shape and np.array_equal(got, hu) and tuple(spacing) == (SP, SP, SP)
    a, b = tmp_path / "a", tmp_path / "b"
    base = [str(tmp_path / "ct"), "--views", "2", "--size", "24", "--quiet", "--workers", "1"]
    assert main(["dataset", "carm", *base, "--labels", str(tmp_path / "seg"), "-o", str(a)]) == 0
    assert main(["dataset", "carm", *base, "--labels", str(tmp_path / "seg.npy"), "-o", str(b)]) == 0
    ta, tb = _tree(a), _tree(b)
    assert sorted(k for k in ta if "length_" in k) == ["views/000000/length_5.npy", "views/000001/length_5.npy"]
    assert all(ta[k] == tb[k] for k in ta if k.startswith("views/"))
    assert np.load(a / "views/000000/length_5.npy").max() > 4.0


def test_labels_on_the_native_slices_of_a_resampled_ct(tmp_path):
    import nibabel as nib

    # 10 slices 2.5 mm apart, 1.25 mm in-plane: the CT loader interpolates 19 slices of 1.25 mm,
    # slice k at native slice k / 2; the label map stays on the 10 native slices
    shape = (10, 16, 14)
    hu = np.full(shape, -1000.0, np.float32)
    hu[1:9, 2:14, 2:12] = 40.0
    lab = np.zeros(shape, np.uint8)
    lab[3:7, 4:12, 3:10] = 2
    aff = np.diag([SP, SP, 2.5, 1.0])  # NIfTI axes (i, j, k) = (column, row, slice)
    nib.save(nib.Nifti1Image(np.transpose(hu, (2, 1, 0)), aff), str(tmp_path / "ct.nii.gz"))
    nib.save(nib.Nifti1Image(np.transpose(lab, (2, 1, 0)), aff), str(tmp_path / "lab.nii.gz"))
    _, spacing, _, got = load_ct_source(str(tmp_path / "ct.nii.gz"), hu=True)
    assert got.shape == (19, 16, 14) and tuple(spacing) == (SP, SP, SP)
    # nearest native slice of CT slice k: floor(k / 2 + 0.5), so native 3..6 are CT slices 5..12
    on_grid = np.zeros((19, 16, 14), np.uint8)
    on_grid[5:13, 4:12, 3:10] = 2
    np.save(tmp_path / "grid.npy", on_grid)
    base = [str(tmp_path / "ct.nii.gz"), "--views", "2", "--size", "24", "--quiet", "--workers", "1"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["dataset", "carm", *base, "--labels", str(tmp_path / "lab.nii.gz"), "-o", str(a)]) == 0
    assert main(["dataset", "carm", *base, "--labels", str(tmp_path / "grid.npy"), "-o", str(b)]) == 0
    ta, tb = _tree(a), _tree(b)
    assert "views/000001/length_2.npy" in ta and all(ta[k] == tb[k] for k in ta if k.startswith("views/"))


def test_no_masks_writes_the_same_images_and_no_masks(built, tmp_path):
    # --no-masks: one render a view; image, pose and landmarks are the masked build's bytes, no mask files,
    # and CarmViews gives (0, H, W) masks
    from synxray.datasets import CarmViews

    (tmp_path / "lm.json").write_text(json.dumps(LANDMARKS))
    out = tmp_path / "ds"
    assert main(["dataset", "carm", *ARGS, "--landmarks", str(tmp_path / "lm.json"), "--no-masks", "-o", str(out)]) == 0
    full, bare = _records(built), _records(out)
    assert [r["index"] for r in bare] == [r["index"] for r in full]
    for a, b in zip(full, bare):
        assert sorted(b["files"]) == ["image", "landmarks", "pose"]
        for k in b["files"]:
            assert (out / b["files"][k]).read_bytes() == (built / a["files"][k]).read_bytes()
    item = CarmViews(out)[0]
    assert item["masks"].shape == (0, 32, 32) and item["lengths"].shape == (0, 32, 32)
    assert main(["dataset", "verify", str(out)]) == 0
    with pytest.raises(ValueError, match="masks=False"):
        plan_carm([CT], 2, 0, labels=["x.npy"], masks=False)

"""The shipped default SR model and ``synxray sr infer``: recipe hash, weights hash, tiles, --degrade panel, errors."""

import json
import re
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from synxray.cli import main
from synxray.degrade import downscale, resize
from synxray.sr import pretrained
from synxray.sr.archs import Bicubic
from synxray.sr.evaluate import infer, infer_tiles, load_model
from synxray.sr.metrics import psnr, ssim

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _hr(shape=(96, 80), seed=0):
    """A smooth test image with edges: blurred blocks plus a disc, uint8."""
    rng = np.random.default_rng(seed)
    nb = (-(-shape[0] // 16), -(-shape[1] // 16))
    blocks = rng.uniform(40, 215, nb).repeat(16, 0).repeat(16, 1)[: shape[0], : shape[1]]
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    disc = 60.0 * (((yy - shape[0] / 2) ** 2 + (xx - shape[1] / 3) ** 2) < (shape[1] / 5) ** 2)
    return np.clip(blocks + disc, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- the recipe and the shipped file


@pytest.mark.slow
def test_tiny_recipe_reproduces_its_own_hash(tmp_path):
    a = pretrained.train_default(tmp_path / "a", pretrained.TINY)
    b = pretrained.train_default(tmp_path / "b", pretrained.TINY)
    assert a["state_sha256"] == b["state_sha256"] and a["file_sha256"] == b["file_sha256"]
    assert a["step"] == pretrained.TINY["max_steps"]
    # training moved the weights: another seed gives another hash
    c = pretrained.train_default(tmp_path / "c", dict(pretrained.TINY, seed=1))
    assert c["state_sha256"] != a["state_sha256"]
    # the file holds exactly the tensors the hash names
    state = torch.load(a["weights"], weights_only=True)
    assert pretrained.state_sha256(state) == a["state_sha256"]


def test_shipped_weights_match_the_recorded_hashes_and_size():
    assert pretrained.WEIGHTS.stat().st_size <= 10 * 2**20
    assert pretrained.file_sha256(pretrained.WEIGHTS) == pretrained.WEIGHTS_SHA256
    state = torch.load(pretrained.WEIGHTS, weights_only=True)
    assert pretrained.state_sha256(state) == pretrained.STATE_SHA256
    net, cfg = load_model(None, "cpu")
    assert cfg["network"] == pretrained.NETWORK and not net.training
    assert sum(p.numel() for p in net.parameters()) == sum(t.numel() for t in state.values())


def test_a_changed_weights_file_is_refused(tmp_path):
    bad = tmp_path / "w.pt"
    shutil.copy(pretrained.WEIGHTS, bad)
    data = bytearray(bad.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        pretrained.load_default(path=bad)
    with pytest.raises(ValueError, match="missing"):
        pretrained.load_default(path=tmp_path / "none.pt")


# ---------------------------------------------------------------- tiles


@pytest.mark.parametrize("shape, tile", [((37, 50), 16), ((16, 16), 16), ((17, 5), 8), ((40, 40), None)])
def test_tiles_cover_the_output_exactly_once(shape, tile):
    count = np.zeros((4 * shape[0], 4 * shape[1]), np.int32)
    for rs, cs, ors, ocs in infer_tiles(shape, tile, overlap=4):
        assert 0 <= rs.start < rs.stop <= shape[0] and 0 <= cs.start < cs.stop <= shape[1]
        y, x = 4 * rs.start, 4 * cs.start
        count[y + ors.start : y + ors.stop, x + ocs.start : x + ocs.stop] += 1
    assert (count == 1).all()


def test_tiled_bicubic_equals_one_pil_resize():
    lr = _hr((45, 38), 3)
    calls = []
    out = infer(Bicubic(), lr, np.zeros((4, 4), np.uint8), tile=16, progress=lambda d, t: calls.append((d, t)))
    assert np.array_equal(out, resize(lr, (180, 152), "pil_bicubic"))
    assert calls == [(i, 9) for i in range(1, 10)]


def test_default_model_tiled_is_close_to_one_pass():
    net, _ = load_model(None, "cpu")
    lr = downscale(_hr((160, 160), 1), "pil_bicubic")
    whole = infer(net, lr, np.zeros((4, 4), np.uint8), tile=None)
    tiled = infer(net, lr, np.zeros((4, 4), np.uint8), tile=20)
    diff = np.abs(whole.astype(int) - tiled.astype(int))
    assert diff.mean() < 1.0 and psnr(tiled, whole) > 40


# ---------------------------------------------------------------- the command


def test_degrade_writes_sr_and_panel_with_recomputed_scores(tmp_path, capsys):
    hr = _hr((98, 84), 2)  # sides cropped to 96 x 84
    src = tmp_path / "hr.png"
    Image.fromarray(hr).save(src)
    out = tmp_path / "sr.png"
    assert main(["sr", "infer", str(src), "--degrade", "cv_cubic", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    sr8 = np.asarray(Image.open(out))
    hr8 = hr[:96, :84]
    assert sr8.shape == hr8.shape
    lr8 = downscale(hr8, "cv_cubic")
    bic = resize(lr8, hr8.shape, "pil_bicubic")
    got = {m[0]: (float(m[1]), float(m[2])) for m in re.findall(r"^(.+?): PSNR ([\d.]+) dB, SSIM ([\d.]+)", text, re.M)}
    assert got["bicubic"] == pytest.approx((psnr(bic, hr8), ssim(bic, hr8)), abs=6e-4)
    assert got["SR (RCAN-default)"] == pytest.approx((psnr(sr8, hr8), ssim(sr8, hr8)), abs=6e-4)
    panel = Image.open(tmp_path / "sr_panel.png")
    assert panel.size[0] >= 4 * 84 and panel.size[1] >= 96


def test_size_resizes_first_and_lr_input_gives_x4(tmp_path):
    src = tmp_path / "in.png"
    Image.fromarray(_hr((70, 90), 4)).save(src)
    assert (
        main(["sr", "infer", str(src), "--size", "64", "--degrade", "pil_bicubic", "-o", str(tmp_path / "a.png")]) == 0
    )
    assert Image.open(tmp_path / "a.png").size == (64, 64)
    assert main(["sr", "infer", str(src), "-o", str(tmp_path / "b.npy")]) == 0  # IMAGE is the LR without --degrade
    assert np.load(tmp_path / "b.npy").shape == (280, 360)
    assert not (tmp_path / "b_panel.png").exists()


def test_a_dicom_radiograph_is_read_bone_bright(tmp_path):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    img = _hr((64, 64), 5).astype(np.uint16) * 16  # 12-bit values
    meta = FileMetaDataset()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1"
    meta.MediaStorageSOPInstanceUID = generate_uid()
    ds = FileDataset(str(tmp_path / "x.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.Rows, ds.Columns, ds.SamplesPerPixel = 64, 64, 1
    ds.PhotometricInterpretation = "MONOCHROME1"  # high values dark: read inverted
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    ds.PixelData = img.tobytes()
    ds.save_as(tmp_path / "x.dcm", enforce_file_format=True)
    assert (
        main(["sr", "infer", str(tmp_path / "x.dcm"), "--degrade", "pil_bicubic", "-o", str(tmp_path / "d.png")]) == 0
    )
    lo, hi = img.min(), img.max()
    want = 255 - np.rint((img - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    sr8 = np.asarray(Image.open(tmp_path / "d.png"))
    # the SR of the stretched, inverted image, not of the raw one
    assert sr8.shape == (64, 64) and psnr(sr8, want) > psnr(sr8, 255 - want) + 10


def test_user_errors_exit_2_with_one_line(tmp_path, capsys):
    src = tmp_path / "in.png"
    Image.fromarray(_hr((32, 32))).save(src)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    o = str(tmp_path / "o.png")
    cases = [
        (["sr", "infer", "-o", o], "no input image"),
        (["sr", "infer", str(src), "--lr", str(src), "-o", o], "not both"),
        (["sr", "infer", "--lr", str(src), "--degrade", "pil_bicubic", "-o", o], "pass it as IMAGE"),
        (["sr", "infer", str(tmp_path / "none.png"), "-o", o], "not found"),
        (["sr", "infer", str(junk), "-o", o], "not a readable image"),
        (["sr", "infer", str(src), "--size", "3", "-o", o], "--size"),
        (["sr", "infer", str(src), "--tile", "5", "-o", o], "--tile"),
        (["sr", "infer", str(src), "-o", str(tmp_path / "o.webm")], "unknown image suffix"),
        (["sr", "infer", str(src), "--checkpoint", str(tmp_path / "none.pt"), "-o", o], "not found"),
    ]
    for argv, msg in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0] and "Traceback" not in err[0], (argv, err)
    tiny = tmp_path / "tiny.png"
    Image.fromarray(np.zeros((12, 40), np.uint8)).save(tiny)
    assert main(["sr", "infer", str(tiny), "--degrade", "pil_bicubic", "-o", o]) == 2
    assert "at least 16 x 16" in capsys.readouterr().err
    assert not (tmp_path / "o.png").exists() and not (tmp_path / "o_panel.png").exists()


def test_unknown_kernel_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["sr", "infer", "x.png", "--degrade", "lanczos", "-o", str(tmp_path / "o.png")])
    assert e.value.code == 2 and "lanczos" in capsys.readouterr().err


# ---------------------------------------------------------------- the bundled references (TTSR-family models)


def test_pick_reference_finds_the_bundled_view_it_was_given():
    refs = pretrained.reference_views()
    assert len(refs) == 2 * len(pretrained.REFERENCE_VIEWS)
    for name, im in refs.items():
        lr = downscale(np.ascontiguousarray(im[8:-8, 12:-4]), "cv_cubic")  # cropped and reduced: not the same pixels
        assert pretrained.pick_reference(lr, refs)[0] == name


@pytest.fixture(scope="module")
def ttsr_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer_ttsr")
    data = root / "d"
    data.mkdir()
    rng = np.random.default_rng(0)
    rows = []
    for i in range(2):
        for kind in ("hr", "ref"):
            Image.fromarray(rng.integers(0, 255, (32, 32), dtype=np.uint8)).save(data / f"{kind}{i}.png")
        rows.append({"HR": f"hr{i}.png", "Ref": f"ref{i}.png"})
    (data / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    cfg = root / "t.yaml"
    cfg.write_text(
        "name: TinyTTSR\ndevice: cpu\nnetwork: {type: TTSR, n_feats: 8, n_res_blocks: [1, 1, 1, 1]}\n"
        f"data: {{source: folder, train_path: {data}, val_path: {data}}}\n"
        f"train: {{epochs: 1, batch_size: 2, progress: false, threads: 1, out_dir: {root / 'run'}}}\n"
    )
    assert main(["sr", "train", str(cfg)]) == 0
    return root / "run" / "last.pt"


def test_a_ttsr_model_without_ref_uses_the_nearest_bundled_view(ttsr_checkpoint, tmp_path, capsys):
    lateral = np.asarray(Image.open(pretrained.REFS / "lateral_rg.png"))
    src = tmp_path / "lat.png"
    Image.fromarray(lateral[::4, ::4].copy()).save(src)  # 64 x 64 LR
    ck = str(ttsr_checkpoint)
    assert main(["sr", "infer", str(src), "--checkpoint", ck, "--tile", "0", "-o", str(tmp_path / "a.png")]) == 0
    assert "bundled view lateral_rg" in capsys.readouterr().err
    assert Image.open(tmp_path / "a.png").size == (256, 256)
    # --ref overrides: another reference gives another image, and no bundled view is named
    other = tmp_path / "ref.png"
    Image.fromarray(np.asarray(Image.open(pretrained.REFS / "ap_fl.png"))).save(other)
    assert (
        main(
            [
                "sr",
                "infer",
                str(src),
                "--checkpoint",
                ck,
                "--ref",
                str(other),
                "--tile",
                "0",
                "-o",
                str(tmp_path / "b.png"),
            ]
        )
        == 0
    )
    assert "bundled view" not in capsys.readouterr().err
    assert not np.array_equal(np.asarray(Image.open(tmp_path / "a.png")), np.asarray(Image.open(tmp_path / "b.png")))

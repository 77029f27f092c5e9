"""``synxray sr train|eval|infer`` end to end on tiny data; user errors exit 2 with one line."""

import csv
import json

import numpy as np
import pytest
from PIL import Image

from synxray.cli import main

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _folder(path, n, seed):
    path.mkdir()
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        for kind in ("hr", "ref"):
            img = np.clip(rng.normal(128, 40, (4, 4)).repeat(8, 0).repeat(8, 1) + rng.normal(0, 5, (32, 32)), 0, 255)
            Image.fromarray(img.astype(np.uint8)).save(path / f"{kind}{i}.png")
        rows.append({"HR": f"hr{i}.png", "Ref": f"ref{i}.png"})
    (path / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("sr_cli")
    tr, va = _folder(root / "train", 2, 0), _folder(root / "val", 1, 1)
    cfg = root / "tiny.yaml"
    cfg.write_text(f"""# tiny
#   synxray sr train tiny.yaml
name: TinyTTSR
device: cpu
network: {{type: TTSR, n_feats: 8, n_res_blocks: [1, 1, 1, 1]}}
losses: [{{type: L1Loss, weight: 1.0}}, {{type: FDLoss, weight: 0.01}}]
data: {{source: folder, train_path: {tr}, val_path: {va}}}
train: {{epochs: 1, batch_size: 2, progress: false, threads: 1, out_dir: {root / "run"}}}
""")
    assert main(["sr", "train", str(cfg), "train.epochs=2"]) == 0
    return root


def test_train_wrote_checkpoints_logs_and_plot(trained):
    run = trained / "run"
    assert (run / "last.pt").is_file() and (run / "best.pt").is_file() and (run / "curves.png").is_file()
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows if r["kind"] == "val"] == [1, 2]


def test_eval_writes_kernel_table_and_panels(trained, capsys):
    out = trained / "eval"
    rc = main(
        [
            "sr",
            "eval",
            "--checkpoint",
            str(trained / "run" / "best.pt"),
            "--data",
            str(trained / "val"),
            "--kernels",
            "pil_bicubic,cv_linear",
            "-o",
            str(out),
            "--panels",
            "1",
        ]
    )
    assert rc == 0
    md = (out / "results.md").read_text()
    assert "| Method | pil_bicubic | cv_linear |" in md and "| TinyTTSR |" in md and "| Bicubic |" in md
    assert "Y-channel PSNR" in md
    assert len((out / "results.csv").read_text().splitlines()) == 1 + 2 * 2
    per = list(csv.DictReader(open(out / "results_per_image.csv")))
    assert len(per) == 2 * 2 * 1 and set(per[0]) == {
        "method",
        "kernel",
        "level",
        "index",
        "psnr",
        "ssim",
        "psnr_y",
        "ssim_y",
    }
    for k in ("pil_bicubic", "cv_linear"):
        assert Image.open(out / f"panel_{k}_sr.png").size[0] > 32 * 4
        assert (out / f"panel_{k}_spectrum.png").is_file()


def test_infer_writes_x4_png(trained, capsys):
    lr = trained / "lr.png"
    Image.fromarray(np.full((8, 12), 90, np.uint8)).save(lr)
    out = trained / "sr.png"
    rc = main(
        [
            "sr",
            "infer",
            "--checkpoint",
            str(trained / "run" / "last.pt"),
            "--lr",
            str(lr),
            "--ref",
            str(trained / "val" / "ref0.png"),
            "-o",
            str(out),
        ]
    )
    assert rc == 0 and Image.open(out).size == (48, 32) and Image.open(out).format == "PNG"
    for suffix, fmt in ((".jpg", "JPEG"), (".tif", "TIFF")):
        o = trained / f"sr{suffix}"
        assert (
            main(
                [
                    "sr",
                    "infer",
                    "--checkpoint",
                    str(trained / "run" / "last.pt"),
                    "--lr",
                    str(lr),
                    "--ref",
                    str(trained / "val" / "ref0.png"),
                    "-o",
                    str(o),
                ]
            )
            == 0
        )
        assert Image.open(o).format == fmt  # the format the suffix names, not PNG bytes
    assert (
        main(
            [
                "sr",
                "infer",
                "--checkpoint",
                str(trained / "run" / "last.pt"),
                "--lr",
                str(lr),
                "--ref",
                str(trained / "val" / "ref0.png"),
                "-o",
                str(trained / "sr.webm"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert "unknown image suffix" in err[-1] and not (trained / "sr.webm").exists()


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["sr", "train", "missing.yaml"], "not found"),
        (["sr", "eval", "--checkpoint", "missing.pt", "--data", "."], "not found"),
        (["sr", "eval", "--checkpoint", "x.pt", "--data", ".", "--kernels", "lanczos"], "unknown kernel"),
    ],
)
def test_user_errors_exit_2_one_line(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0] and "Traceback" not in err[0]


def test_train_on_a_data_file_names_it(tmp_path, capsys):
    fake = tmp_path / "fake.nii.gz"
    fake.write_bytes(b"\x1f\x8b\x08\x00binary")
    assert main(["sr", "train", str(fake)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(fake) in err[0] and "not a YAML config" in err[0]
    assert main(["sr", "train", str(tmp_path / "missing.nii.gz")]) == 2
    assert "missing.nii.gz" in capsys.readouterr().err


def test_infer_help_documents_checkpoint_and_device(capsys):
    with pytest.raises(SystemExit):
        main(["sr", "infer", "--help"])
    h = " ".join(capsys.readouterr().out.split())
    assert "checkpoint .pt written by 'synxray sr train'" in h and "torch device: auto" in h


def test_unknown_config_key_exit_2(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("name: x\ntrain: {epoch: 3}\n")
    assert main(["sr", "train", str(cfg)]) == 2
    assert "'train.epoch'" in capsys.readouterr().err


def test_infer_errors(trained, tmp_path, capsys):
    ck = str(trained / "run" / "last.pt")
    lr = trained / "lr2.png"
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(lr)
    # no --ref: a reference-based model takes the nearest bundled view (tests/sr/test_infer.py)
    assert main(["sr", "infer", "--checkpoint", ck, "--lr", str(lr), "-o", str(tmp_path / "o.png")]) == 0
    assert "bundled view" in capsys.readouterr().err
    assert (
        main(
            [
                "sr",
                "infer",
                "--checkpoint",
                ck,
                "--lr",
                str(tmp_path / "none.png"),
                "--ref",
                str(lr),
                "-o",
                str(tmp_path / "o.png"),
            ]
        )
        == 2
    )
    assert "not found" in capsys.readouterr().err
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    assert (
        main(
            ["sr", "infer", "--checkpoint", str(junk), "--lr", str(lr), "--ref", str(lr), "-o", str(tmp_path / "o.png")]
        )
        == 2
    )
    assert "checkpoint" in capsys.readouterr().err


def test_train_and_eval_on_a_synxray_dataset_folder(tmp_path, capsys):
    ds = tmp_path / "ds"
    assert (
        main(
            [
                "dataset",
                "refsr",
                "--ct",
                "phantom:48",
                "--patient",
                "a",
                "--image-size",
                "64",
                "--crop-size",
                "16",
                "--limit",
                "4",
                "--test-groups",
                "2",
                "--seed",
                "7",
                "--quiet",
                "--workers",
                "1",
                "-o",
                str(ds),
            ]
        )
        == 0
    )
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"""name: DMKTiny
device: cpu
network: {{type: TTSR, n_feats: 8, n_res_blocks: [1, 1, 1, 1]}}
losses: [{{type: L1Loss}}, {{type: DualLoss, weight: 1.0e-3, n_feats: 4}}]
data: {{source: folder, train_path: {ds}, val_path: {ds}, kernels: [pil_bicubic, pil_bilinear, pil_nearest]}}
train: {{epochs: 1, max_steps: 2, batch_size: 4, progress: false, threads: 1, out_dir: {tmp_path / "run"}}}
""")
    assert main(["sr", "train", str(cfg)]) == 0
    out = tmp_path / "eval"
    assert (
        main(
            [
                "sr",
                "eval",
                "--checkpoint",
                str(tmp_path / "run" / "best.pt"),
                "--data",
                str(ds),
                "--kernels",
                "cv_cubic",
                "-o",
                str(out),
                "--panels",
                "0",
            ]
        )
        == 0
    )
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [(r["method"], r["level"], r["n"]) for r in rows] == [
        (m, f"L{lv}", "2") for lv in (1, 2, 3, 4) for m in ("Bicubic", "DMKTiny")
    ]
    md = (out / "results.md").read_text()
    assert "Reference level L1 (headline)" in md and md.index("level L1") < md.index("level L4")
    per = list(csv.DictReader(open(out / "results_per_image.csv")))
    assert len(per) == 2 * 4 * 2  # methods x levels x groups
    # the per-image rows are independent measurements: their mean is the table's mean
    r = next(r for r in rows if r["method"] == "DMKTiny" and r["level"] == "L2")
    vals = [float(p["psnr"]) for p in per if p["method"] == "DMKTiny" and p["level"] == "L2"]
    assert float(r["psnr"]) == pytest.approx(np.mean(vals), abs=1e-4)
    # --limit, --levels; progress and an estimate on stderr
    capsys.readouterr()
    out2 = tmp_path / "eval2"
    assert (
        main(
            [
                "sr",
                "eval",
                "--checkpoint",
                str(tmp_path / "run" / "best.pt"),
                "--data",
                str(ds),
                "--levels",
                "1,3",
                "--limit",
                "1",
                "--kernels",
                "pil_bicubic,cv_cubic",
                "-o",
                str(out2),
                "--panels",
                "0",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "estimated time:" in err and "sr eval" in err and "4 test images" in err
    rows = list(csv.DictReader(open(out2 / "results.csv")))
    assert {(r["level"], r["kernel"], r["n"]) for r in rows} == {
        (f"L{lv}", k, "1") for lv in (1, 3) for k in ("pil_bicubic", "cv_cubic")
    }
    assert (
        main(
            [
                "sr",
                "eval",
                "--checkpoint",
                str(tmp_path / "run" / "best.pt"),
                "--data",
                str(ds),
                "--levels",
                "7",
                "-o",
                str(out2),
            ]
        )
        == 2
    )
    assert "has levels 1, 2, 3, 4" in capsys.readouterr().err


def test_eval_and_infer_refuse_a_code_running_checkpoint(trained, tmp_path, capsys):
    import torch

    from tests.sr.test_sr_train import _RunsCode

    ck = torch.load(trained / "run" / "last.pt", weights_only=True)
    marker = tmp_path / "code_ran"
    ck["config"]["name"] = _RunsCode(marker)
    bad = tmp_path / "bad.pt"
    torch.save(ck, bad)
    lr = tmp_path / "lr.png"
    Image.fromarray(np.zeros((8, 8), np.uint8)).save(lr)
    for argv in (
        ["sr", "eval", "--checkpoint", str(bad), "--data", str(trained / "val"), "-o", str(tmp_path / "e")],
        ["sr", "infer", "--checkpoint", str(bad), "--lr", str(lr), "--ref", str(lr), "-o", str(tmp_path / "o.png")],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "refused" in err[0] and "Traceback" not in err[0]
    assert not marker.exists() and not (tmp_path / "e").exists() and not (tmp_path / "o.png").exists()


def test_torchrun_ranks_above_0_log_warnings_only(monkeypatch):
    import logging

    from synxray.commands.sr import _logging

    lg = logging.getLogger("sr")
    level = lg.level
    try:
        monkeypatch.setenv("RANK", "1")
        _logging()
        assert not lg.isEnabledFor(logging.INFO) and lg.isEnabledFor(logging.WARNING)
        monkeypatch.setenv("RANK", "0")
        _logging()
        assert lg.isEnabledFor(logging.INFO)
    finally:
        lg.setLevel(level)

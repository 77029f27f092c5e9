"""Latent bug: a multi-seed campaign resumed with more kernels wrote NaN statistics for the new ones.

``run_campaign`` skips a run whose ``eval_per_image.csv`` exists; rerun with a
kernel that file lacks (``--kernels`` extended), it collected an empty list of
PSNRs for that kernel, and ``stats.csv``/``stats.md`` got ``nan`` for its mean,
difference and intervals (only RuntimeWarnings said so).
"""

import csv

import numpy as np
import pytest

import synxray.sr.multiseed as ms

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config(path):
    path.write_text("""name: Tiny
device: cpu
network: {type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}
losses: [{type: L1Loss}]
data: {source: phantom, volume_size: 32, n_train: 2, n_val: 1, n_test: 2, crop: 16, crops_per_pair: 1, cache_dir: null}
train: {epochs: 1, max_steps: 1, batch_size: 2, progress: false, val_progress: false, threads: 1}
""")
    return path


def _rows(path):
    return list(csv.DictReader(open(path)))


def test_resumed_campaign_evaluates_only_the_new_kernel(tmp_path, monkeypatch):
    cfg, out = _config(tmp_path / "a.yaml"), tmp_path / "ms"
    first = ms.run_campaign([cfg], [0], out, kernels=("pil_bicubic",))
    per = out / "Tiny" / "seed0" / "eval_per_image.csv"
    before = _rows(per)
    assert [r["kernel"] for r in before] == ["pil_bicubic"] * 2
    # the rerun must neither train again nor re-evaluate the kernel it has
    monkeypatch.setattr("synxray.sr.train.train", lambda cfg: pytest.fail("retrained a finished run"))
    asked = []
    real = ms._eval_run
    monkeypatch.setattr(
        ms, "_eval_run", lambda ck, c, kernels, dev: asked.append(tuple(kernels)) or real(ck, c, kernels, dev)
    )
    stats = ms.run_campaign([cfg], [0], out, kernels=("pil_bicubic", "cv_linear"))  # before the fix: high <= 0
    assert asked == [("cv_linear",)]
    after = _rows(per)
    assert after[:2] == before and [r["kernel"] for r in after[2:]] == ["cv_linear"] * 2
    rows = {r["kernel"]: r for r in stats}
    old = next(r for r in first if r["kernel"] == "pil_bicubic")
    for key in ("mean", "diff", "boot_lo", "boot_hi", "n_seeds", "n_images"):  # (sd and t interval: NaN, one seed)
        assert rows["pil_bicubic"][key] == old[key]
    new = rows["cv_linear"]
    # one seed, two images: the arm's mean PSNR is the mean of the two new rows, the paired difference against
    # bicubic the mean of the per-image differences
    psnr = np.array([float(r["psnr"]) for r in after[2:]])
    bic = np.array([float(r["bicubic_psnr"]) for r in after[2:]])
    assert new["n_images"] == 2 and new["mean"] == pytest.approx(psnr.mean(), abs=1e-9)
    assert new["diff"] == pytest.approx((psnr - bic).mean(), abs=1e-9)
    assert "cv_linear" in (out / "stats.md").read_text()

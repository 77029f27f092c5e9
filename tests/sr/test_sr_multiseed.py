"""Multi-seed campaign at toy size: trains, evaluates per image, resumes without retraining; paired statistics vs SciPy."""

import numpy as np
import pytest
from scipy import stats as sps

import synxray.sr.multiseed as ms

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_t_quantiles_are_scipy_s():
    for df, q in ms._T975.items():
        assert q == pytest.approx(sps.t.ppf(0.975, df), abs=1e-3)


def test_paired_stats_against_scipy():
    rng = np.random.default_rng(0)
    bic = np.tile(rng.normal(29, 1, 12), (4, 1))
    a = bic + 0.3 + rng.normal(0, 0.2, (4, 12))
    b = bic + 0.5 + rng.normal(0, 0.2, (4, 12))
    rows = ms.paired_stats({"pil_bicubic": {"A": a, "B": b, "Bicubic": bic}}, "A")
    r = next(r for r in rows if r["arm"] == "B" and r["baseline"] == "A")
    d = b.mean(1) - a.mean(1)
    half = sps.t.ppf(0.975, 3) * d.std(ddof=1) / 2
    assert r["diff"] == pytest.approx(d.mean(), abs=1e-12)
    assert (r["ci_lo"], r["ci_hi"]) == pytest.approx((d.mean() - half, d.mean() + half), abs=2e-3)
    res = sps.ttest_rel(b.mean(1), a.mean(1))
    assert res.confidence_interval(0.95).low == pytest.approx(r["ci_lo"], abs=2e-3)
    assert r["boot_lo"] < (b - a).mean() < r["boot_hi"]
    assert {(r["arm"], r["baseline"]) for r in rows} == {("A", "Bicubic"), ("B", "Bicubic"), ("B", "A")}


def _config(path, name, network, data="n_test: 2, crop: 16"):
    path.write_text(f"""name: {name}
device: cpu
network: {network}
losses: [{{type: L1Loss}}]
data: {{source: phantom, volume_size: 32, n_train: 2, n_val: 1, {data}, crops_per_pair: 1, cache_dir: null}}
train: {{epochs: 1, max_steps: 1, batch_size: 2, progress: false, val_progress: false, threads: 1}}
""")
    return path


def test_toy_campaign_trains_evaluates_and_resumes(tmp_path, monkeypatch):
    cfgs = [
        _config(
            tmp_path / "a.yaml",
            "TinyTTSR",
            "{type: TTSR, n_feats: 4, n_res_blocks: [1, 1, 1, 1], global_residual: true}",
        ),
        _config(
            tmp_path / "b.yaml",
            "TinyRCAN",
            "{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}",
        ),
    ]
    out = tmp_path / "ms"
    stats = ms.run_campaign(cfgs, [0, 1], out, kernels=("pil_bicubic",))
    for arm in ("TinyTTSR", "TinyRCAN"):
        for s in (0, 1):
            assert (out / arm / f"seed{s}" / "best.pt").is_file()
            assert len((out / arm / f"seed{s}" / "eval_per_image.csv").read_text().splitlines()) == 1 + 2
    r = next(r for r in stats if r["arm"] == "TinyRCAN" and r["baseline"] == "TinyTTSR")
    assert r["n_seeds"] == 2 and r["n_images"] == 2 and np.isfinite(r["diff"])
    assert "TinyRCAN" in (out / "stats.md").read_text()
    # seeds differ (they are not one run counted twice)
    import csv

    p0, p1 = (
        [row["psnr"] for row in csv.DictReader(open(out / "TinyTTSR" / f"seed{s}" / "eval_per_image.csv"))]
        for s in (0, 1)
    )
    assert p0 != p1
    # a rerun resumes: nothing is trained again, the statistics are the same
    monkeypatch.setattr("synxray.sr.train.train", lambda cfg: pytest.fail("retrained a finished run"))
    assert ms.run_campaign(cfgs, [0, 1], out, kernels=("pil_bicubic",)) == stats


def test_arms_may_differ_in_training_kernels_but_not_in_the_test_set(tmp_path, monkeypatch):
    # DMK trains on several kernels (data.kernels) and must pair with the others; another test set must not
    net = "{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2}"
    a = _config(tmp_path / "a.yaml", "A", net)
    dmk = _config(tmp_path / "d.yaml", "D", net, "n_test: 2, crop: 16, kernels: [pil_bicubic, pil_nearest]")
    other = _config(tmp_path / "o.yaml", "O", net, "n_test: 3, crop: 16")
    trained = []

    class Trained(Exception):
        pass

    def fake_train(cfg):
        trained.append(cfg["name"])
        raise Trained  # the campaign got past the data check; no need to train

    monkeypatch.setattr("synxray.sr.train.train", fake_train)
    with pytest.raises(ValueError, match=r"differs from the first config's in \['n_test'\]"):
        ms.run_campaign([a, other], [0], tmp_path / "x", kernels=("pil_bicubic",))
    assert trained == []  # refused before any training
    with pytest.raises(Trained):
        ms.run_campaign([dmk, a], [0], tmp_path / "y", kernels=("pil_bicubic",))
    assert trained == ["D"]


def _rows(path):
    import csv

    return list(csv.DictReader(open(path)))


def test_campaign_ssim_is_scikit_images_and_its_statistics_pair_it(tmp_path):
    from skimage.metrics import structural_similarity

    from synxray.sr.config import load_config
    from synxray.sr.data import PairDataset, rendered_views
    from synxray.sr.metrics import to_uint8

    net = "{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}"
    cfgs = [_config(tmp_path / "a.yaml", "A", net), _config(tmp_path / "b.yaml", "B", net)]
    out = tmp_path / "ms"
    stats = ms.run_campaign(cfgs, [0, 1], out, kernels=("pil_bicubic",), pairs=[("A", "B")])
    # bicubic's SSIM, recomputed here from the rendered test views: skimage, uint8, 7x7 uniform window
    hr, ref, _ = rendered_views(load_config(cfgs[0])["data"])["test"]
    ds = PairDataset(hr, ref, None, 1, ("pil_bicubic",))
    want = [structural_similarity(to_uint8(s["HR"]), to_uint8(s["LR_sr"]), data_range=255) for s in ds]
    per = {(a, s): _rows(out / a / f"seed{s}" / "eval_per_image.csv") for a in "AB" for s in (0, 1)}
    assert [float(r["bicubic_ssim"]) for r in per["A", 0]] == pytest.approx(want, abs=1e-6)
    assert all(0 < float(r["ssim"]) <= 1 for rows in per.values() for r in rows)
    # B - A on SSIM: the mean over seeds of the per-seed mean differences, from the CSVs
    d = [np.mean([float(x["ssim"]) - float(y["ssim"]) for x, y in zip(per["B", s], per["A", s])]) for s in (0, 1)]
    r = next(r for r in stats if (r["arm"], r["baseline"]) == ("B", "A"))
    assert r["ssim_diff"] == pytest.approx(np.mean(d), abs=2e-6)
    # the extra pair A - B is the negative of B - A, PSNR and SSIM
    q = next(r for r in stats if (r["arm"], r["baseline"]) == ("A", "B"))
    assert q["diff"] == pytest.approx(-r["diff"], abs=1e-12) and q["ssim_diff"] == pytest.approx(-r["ssim_diff"])
    assert "SSIM" in (out / "stats.md").read_text() and "not measured" not in (out / "stats.md").read_text()
    with pytest.raises(ValueError, match="comparison A:Z needs two different arms"):
        ms.run_campaign(cfgs, [0, 1], out, kernels=("pil_bicubic",), pairs=[("A", "Z")])


def test_committed_csvs_without_checkpoints_give_statistics_and_unmeasured_ssim(tmp_path, monkeypatch):
    net = "{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}"
    cfg = _config(tmp_path / "a.yaml", "A", net)
    out = tmp_path / "ms"
    first = ms.run_campaign([cfg], [0, 1], out, kernels=("pil_bicubic",))
    for s in (0, 1):  # as committed: no checkpoints, and a CSV from before SSIM was recorded
        run = out / "A" / f"seed{s}"
        for f in run.glob("*.pt"):
            f.unlink()
        rows = _rows(run / "eval_per_image.csv")
        (run / "eval_per_image.csv").write_text(
            "kernel,index,psnr,bicubic_psnr\n"
            + "".join(f"{r['kernel']},{r['index']},{r['psnr']},{r['bicubic_psnr']}\n" for r in rows)
        )
    monkeypatch.setattr("synxray.sr.train.train", lambda cfg: pytest.fail("retrained a run its CSVs describe"))
    again = ms.run_campaign([cfg], [0, 1], out, kernels=("pil_bicubic",))
    for a, b in zip(first, again):
        assert {k: a[k] for k in ("diff", "ci_lo", "boot_hi")} == {k: b[k] for k in ("diff", "ci_lo", "boot_hi")}
        assert np.isfinite(a["ssim_diff"]) and np.isnan(b["ssim_diff"])
    assert "not measured (rerun needed)" in (out / "stats.md").read_text()
    assert ",nan," in (out / "stats.csv").read_text()


def test_ssim_filled_from_a_checkpoint_only_when_its_psnr_matches_the_stored_rows(tmp_path):
    net = "{type: RCAN, n_feats: 4, n_resgroups: 1, n_resblocks: 1, reduction: 2, global_residual: true}"
    cfg = _config(tmp_path / "a.yaml", "A", net)
    out = tmp_path / "ms"
    ms.run_campaign([cfg], [0], out, kernels=("pil_bicubic",))
    per = out / "A" / "seed0" / "eval_per_image.csv"
    rows = _rows(per)

    def old_format(psnr_shift=0.0):
        per.write_text(
            "kernel,index,psnr,bicubic_psnr\n"
            + "".join(
                f"{r['kernel']},{r['index']},{float(r['psnr']) + psnr_shift:.6f},{r['bicubic_psnr']}\n" for r in rows
            )
        )

    old_format()
    ms.run_campaign([cfg], [0], out, kernels=("pil_bicubic",))  # best.pt is there: SSIM re-evaluated
    assert [r["ssim"] for r in _rows(per)] == [r["ssim"] for r in rows]
    old_format(psnr_shift=0.01)  # rows that another model wrote
    with pytest.raises(ValueError, match="stored pil_bicubic PSNRs differ"):
        ms.run_campaign([cfg], [0], out, kernels=("pil_bicubic",))

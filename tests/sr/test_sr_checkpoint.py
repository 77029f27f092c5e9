"""Resume checkpoints (layout 2): bit-identical fp32 resume, the fp16 option, sizes, old and damaged files."""

import io
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml

from synxray.sr.config import validate
from synxray.sr.data import PairDataset
from synxray.sr.train import (
    CHECKPOINT_VERSION,
    Trainer,
    load_checkpoint,
    pack_state,
    save_checkpoint,
    unpack_state,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _views(n, size=32, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = torch.from_numpy(rng.random((1, 1, size // 4, size // 4))).float()
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False)[0, 0].numpy()
        out.append(np.clip((x + 0.05 * rng.standard_normal((size, size))) * 255, 0, 255).astype(np.uint8))
    return out


def _cfg(out, precision=None, **train):
    """Tiny TTSR with every kind of stored state: LTE group, dual model (aux), WGAN-GP critic (beta1 = 0)."""
    cfg = validate(
        {
            "name": "tiny",
            "seed": 1,
            "device": "cpu",
            "network": {"type": "TTSR", "n_feats": 8, "n_res_blocks": [1, 1, 1, 1]},
            "losses": [
                {"type": "L1Loss", "weight": 1.0},
                {"type": "AdversarialLoss", "weight": 1e-3},
                {"type": "TransferalPerceptualLoss", "weight": 1e-2},
                {"type": "DualLoss", "weight": 1e-3, "n_feats": 4},
            ],
            "discriminator": {
                "type": "Discriminator",
                "n_feats": 4,
                "n_stages": 2,
                "input_size": 16,
            },  # the crop of _sets()
            "train": {
                "epochs": 3,
                "batch_size": 2,
                "warmup_epochs": 1,
                "log_every": 1,
                "progress": False,
                "val_progress": False,
                "out_dir": str(out),
                **train,
            },
        }
    )
    if precision is not None:  # set after validation: config.py may not list the key yet
        cfg["train"]["checkpoint_precision"] = precision
    return cfg


def _sets():
    v = _views(4)
    return {
        "train": PairDataset(
            v[:3], v[1:4], crop=16, crops_per_pair=2, kernels=("pil_bicubic", "pil_bilinear"), augment=True, seed=5
        ),
        "val": None,
    }


def _bits(t):
    """Integer view of a tensor's bits (torch.equal would call -0.0 equal to +0.0)."""
    t = t.detach().contiguous()
    return t.view({8: torch.int64, 4: torch.int32, 2: torch.int16, 1: torch.uint8}[t.element_size()])


def _same_bits(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and torch.equal(_bits(a), _bits(b))


def _all_state(tr):
    """Every tensor a resumed run must reproduce: weights and both optimizers' states."""
    out = {f"net.{k}": v for k, v in tr.net.state_dict().items()}
    out |= {f"critic.{k}": v for k, v in tr.critic.state_dict().items()}
    out |= {f"aux.{k}": v for k, v in tr.losses.state_dict().items()}
    for name, opt in (("g", tr.opt_g), ("d", tr.opt_d)):
        for pid, st in opt.state_dict()["state"].items():
            out |= {f"opt_{name}.{pid}.{k}": v for k, v in st.items()}
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted 6-step run and one stopped at step 4 (epoch 2: the critic has Adam state)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # (module scope: one_torch_thread is not active yet)
    try:
        root = tmp_path_factory.mktemp("ck")
        full = Trainer(_cfg(root / "full", max_steps=6), _sets())
        full.fit()
        part = Trainer(_cfg(root / "part", max_steps=4), _sets())
        part.fit()
    finally:
        torch.set_num_threads(n)
    return root, full, part


def test_fp32_resume_is_bit_identical_including_optimizer_state(runs, tmp_path):
    root, full, part = runs
    ck = torch.load(root / "part" / "last.pt", weights_only=True)
    assert ck["version"] == CHECKPOINT_VERSION and ck["precision"] == "fp32"
    # the critic's exp_avg (Adam beta1 = 0) is stored as sign bits only, the generator's in full
    stored = {tuple(r[0]): r[3] for r in ck["index"]}
    assert {s for k, s in stored.items() if k[0] == "opt_d" and k[2] == "exp_avg"} == {"signbit"}
    assert {s for k, s in stored.items() if k[0] == "opt_g" and k[2] != "step"} == {"float32"}
    loaded = load_checkpoint(root / "part" / "last.pt")
    live = part.state()
    for sect in ("model", "critic"):
        assert all(_same_bits(live[sect][k], loaded[sect][k]) for k in live[sect])
    for name in ("opt_g", "opt_d"):
        for pid, st in live[name]["state"].items():
            for k, v in st.items():
                if name == "opt_d" and k == "exp_avg":  # rebuilt as zeros of the same sign
                    assert torch.equal(torch.signbit(loaded[name]["state"][pid][k]), torch.signbit(v))
                    assert not loaded[name]["state"][pid][k].any()
                else:
                    assert _same_bits(v, loaded[name]["state"][pid][k]), (name, pid, k)
    resumed = Trainer(_cfg(tmp_path, max_steps=6, resume=str(root / "part" / "last.pt")), _sets())
    resumed.fit()
    assert [s for s, _ in resumed.step_losses] == [5, 6]
    assert resumed.step_losses == full.step_losses[4:]  # exact float equality
    a, b = _all_state(full), _all_state(resumed)
    assert a.keys() == b.keys() and all(_same_bits(a[k], b[k]) for k in a)


def test_layout_1_checkpoint_of_earlier_releases_still_resumes_exactly(runs, tmp_path):
    root, full, _ = runs
    v1 = load_checkpoint(root / "part" / "last.pt")  # the plain Trainer.state() dict layout 1 stored
    v1.pop("precision")
    torch.save(v1, tmp_path / "v1.pt")
    assert "format" not in torch.load(tmp_path / "v1.pt", weights_only=True)
    resumed = Trainer(_cfg(tmp_path, max_steps=6, resume=str(tmp_path / "v1.pt")), _sets())
    resumed.fit()
    assert resumed.step_losses == full.step_losses[4:]
    a, b = _all_state(full), _all_state(resumed)
    assert all(_same_bits(a[k], b[k]) for k in a)


@pytest.mark.parametrize("foreach", [False, True])
def test_beta1_zero_exp_avg_rebuilt_from_its_sign_gives_the_same_adam_step(foreach):
    """torch's Adam with betas (0, 0.9): the next step from the true state and from sign-only exp_avg agree bit for bit.

    67 elements: a vectorised body and a scalar tail (67 = 2 * 32 + 3); the signed zeros
    (param -0 with grad -0 after a negative exp_avg) sit in both.
    """
    g = torch.Generator().manual_seed(0)
    p0 = torch.randn(67, generator=g)
    grads = [torch.randn(67, generator=g), torch.randn(67, generator=g)]
    for i in (0, 1, 64, 65, 66):
        p0[i] = -0.0 if i % 2 else 0.0
        grads[0][i] = -1.0 if i != 1 else 1.0  # a negative (or positive) exp_avg before the step ...
        grads[1][i] = -0.0 if i != 65 else 0.0  # ... then a zero gradient of either sign
    results = []
    for rebuild in (False, True):
        p = torch.nn.Parameter(p0.clone())
        opt = torch.optim.Adam([p], lr=1e-2, betas=(0.0, 0.9), foreach=foreach)
        p.grad = grads[0].clone()
        opt.step()
        if rebuild:
            st = {
                "config": {},
                "epoch": 0,
                "batch": 0,
                "step": 1,
                "best": {},
                "elapsed_s": 0.0,
                "cpu_s": 0.0,
                "rng": {},
                "model": {},
                "aux": {},
                "critic": None,
                "opt_g": opt.state_dict(),
                "opt_d": None,
            }
            packed = pack_state(st, "fp32")
            assert [r[3] for r in packed["index"] if r[0][2] == "exp_avg"] == ["signbit"]
            opt.load_state_dict(unpack_state(packed)["opt_g"])
            assert not opt.state[p]["exp_avg"].any()
        p.grad = grads[1].clone()
        opt.step()
        results.append((p.detach().clone(), opt.state[p]["exp_avg"].clone(), opt.state[p]["exp_avg_sq"].clone()))
    for a, b in zip(*results):
        assert _same_bits(a, b)


def test_fp16_option_rounds_the_state_once_and_resumes_close(runs, tmp_path):
    _, full, part = runs
    from synxray.sr.train import PRECISIONS

    assert PRECISIONS == ("fp32", "fp16")
    live = part.state()
    save_checkpoint(tmp_path / "last.pt", live, "fp16")
    got = load_checkpoint(tmp_path / "last.pt")
    assert got["precision"] == "fp16"
    for sect in ("model", "critic"):  # weights: the float16 rounding of the float32 weights, back in float32
        for k, v in live[sect].items():
            assert got[sect][k].dtype == torch.float32 and torch.equal(got[sect][k], v.half().float()), k
    n_small = 0
    for name in ("opt_g", "opt_d"):
        for pid, st in live[name]["state"].items():
            for k, v in st.items():
                want = (
                    v
                    if k == "step"
                    else torch.zeros_like(v)
                    if (name, k) == ("opt_d", "exp_avg")
                    else v.to(torch.bfloat16).float()
                )
                assert torch.equal(got[name]["state"][pid][k], want), (name, pid, k)
                if k == "exp_avg_sq":  # second moments below float16's smallest subnormal survive (bfloat16 range)
                    small = (v > 0) & (v < 2.0**-24)
                    n_small += int(small.sum())
                    assert (got[name]["state"][pid][k][small] > 0).all()
    assert n_small > 0
    resumed = Trainer(_cfg(tmp_path, max_steps=6, resume="auto", precision="fp16"), _sets())
    resumed.fit()
    ref = [l for _, l in full.step_losses[4:]]
    got_l = [l for _, l in resumed.step_losses]
    assert got_l != ref and np.allclose(got_l, ref, rtol=5e-4)  # close (1e-5 measured), not equal
    assert load_checkpoint(tmp_path / "last.pt")["precision"] == "fp16"
    size = {p: len(_serialised(pack_state(live, p))) for p in PRECISIONS}
    assert size["fp16"] < 0.55 * size["fp32"]


def _serialised(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _counts(cfg):
    from synxray.sr.archs import build_network

    torch.manual_seed(0)
    net, critic = build_network(cfg["network"]), build_network(cfg["discriminator"])
    return (sum(p.numel() for p in net.parameters() if p.requires_grad), sum(p.numel() for p in critic.parameters()))


def test_file_size_is_the_parameter_count_formula(runs):
    """Toy size: last.pt bytes = per-parameter bytes x parameter counts + a small fixed overhead."""
    root, _, part = runs
    n_g, n_d = _counts(part.cfg)
    n_g += sum(p.numel() for p in part.aux_params)  # the dual model trains with the generator
    real = (root / "part" / "last.pt").stat().st_size
    payload = 12 * n_g + 8 * n_d + math.ceil(n_d / 8)  # weights + 2 moments; critic: weights, exp_avg_sq, sign bits
    assert 0 < real - payload < 60_000, (real, payload)
    fp16 = len(_serialised(pack_state(part.state(), "fp16")))
    assert 0 < fp16 - (6 * n_g + 4 * n_d) < 60_000


def test_thesis_scale_sizes_from_parameter_counts():
    """full_ttsr_fd.yaml: exact fp32 120.1 MB of tensors (layout 1: 138.9 MB), fp16 under 60 MB (10^6 bytes)."""
    from synxray.sr.config import load_config

    cfg = load_config(os.path.join(os.path.dirname(__file__), "..", "..", "sr", "configs", "full_ttsr_fd.yaml"))
    n_g, n_d = _counts(cfg)
    assert (n_g, n_d) == (6_729_603, 4_843_233)  # TTSR 64 feats [16, 16, 8, 4] with its LTE; critic 32 feats
    old = 12 * (n_g + n_d)  # layout 1: float32 weights and both Adam moments of everything
    exact = 12 * n_g + 8 * n_d + math.ceil(n_d / 8)
    half = 6 * n_g + 4 * n_d
    overhead = 150_000  # config, RNG states, index rows, zip records (measured 0.11 MB at this size)
    assert old / 1e6 == pytest.approx(138.87, abs=0.01) and exact / 1e6 == pytest.approx(120.11, abs=0.01)
    assert exact + overhead > 60e6 and half + overhead < 60e6


def _state_with(x):
    return {
        "config": {"name": "t"},
        "epoch": 0,
        "batch": 0,
        "step": 1,
        "best": {},
        "elapsed_s": 0.0,
        "cpu_s": 0.0,
        "rng": {},
        "model": {"w": x},
        "aux": {},
        "critic": None,
        "opt_g": None,
        "opt_d": None,
    }


def test_damaged_old_and_foreign_files_are_refused_with_one_clear_error(runs, tmp_path):
    root, _, _ = runs
    good = (root / "part" / "last.pt").read_bytes()
    for frac in (0.1, 0.5, 0.999):  # a file cut short (never what save_checkpoint leaves behind)
        (tmp_path / "cut.pt").write_bytes(good[: int(len(good) * frac)])
        with pytest.raises(ValueError, match="truncated or corrupted"):
            load_checkpoint(tmp_path / "cut.pt")
    import zipfile

    with zipfile.ZipFile(root / "part" / "last.pt") as z:  # one flipped byte inside the largest tensor buffer
        info = max(z.infolist(), key=lambda i: i.file_size)
    raw = bytearray(good)
    name_len, extra_len = (
        int.from_bytes(raw[info.header_offset + o : info.header_offset + o + 2], "little") for o in (26, 28)
    )
    raw[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x10
    (tmp_path / "flip.pt").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="corrupted"):
        load_checkpoint(tmp_path / "flip.pt")
    ck = torch.load(root / "part" / "last.pt", weights_only=True)
    torch.save(ck | {"version": CHECKPOINT_VERSION + 1}, tmp_path / "new.pt")
    with pytest.raises(ValueError, match=f"layout version {CHECKPOINT_VERSION + 1}; this synxray reads"):
        load_checkpoint(tmp_path / "new.pt")
    torch.save(
        ck | {"index": ck["index"][:-1] + [[["model", "x"], [10**9], "float32", "float32", 0]]}, tmp_path / "idx.pt"
    )
    with pytest.raises(ValueError, match="index does not match"):
        load_checkpoint(tmp_path / "idx.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an sr training checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    old = load_checkpoint(root / "part" / "last.pt")  # an older layout without RNG states cannot resume exactly
    del old["rng"], old["precision"]
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"old or incomplete checkpoint layout \(no rng\)"):
        Trainer(_cfg(tmp_path / "o", resume=str(tmp_path / "old.pt")), _sets())
    other = _cfg(tmp_path / "o", resume=str(root / "part" / "last.pt"))
    other["network"]["n_feats"] = 16
    with pytest.raises(ValueError, match="does not fit this config's networks"):
        Trainer(other, _sets())
    with pytest.raises(ValueError, match="train.checkpoint_precision"):
        Trainer(_cfg(tmp_path / "o", precision="fp8"), _sets())


def test_killed_writer_leaves_the_previous_checkpoint_and_a_temporary_that_never_loads(tmp_path):
    """SIGKILL halfway through writing last.pt: the old file stays valid, the torn .part is refused."""
    from synxray._shared.atomic import sweep_temporaries

    save_checkpoint(tmp_path / "last.pt", _state_with(torch.arange(4.0)))
    before = (tmp_path / "last.pt").read_bytes()
    torch.save(_state_with(torch.arange(200_000.0)), tmp_path / "b.pt")  # the state the killed writer writes
    child = textwrap.dedent("""
        import io, sys, time, torch
        import synxray.sr.train as T
        real = torch.save
        def torn(obj, fh):  # writes half the bytes, then hangs until killed
            buf = io.BytesIO(); real(obj, buf); b = buf.getvalue()
            fh.write(b[: len(b) // 2]); fh.flush(); print("half", flush=True); time.sleep(60)
        T.torch.save = torn
        T.save_checkpoint(sys.argv[1], torch.load(sys.argv[2], weights_only=True))
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", child, str(tmp_path / "last.pt"), str(tmp_path / "b.pt")],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "half"
    finally:
        proc.kill()
        proc.wait(30)
    assert proc.returncode == -9
    assert (tmp_path / "last.pt").read_bytes() == before
    assert torch.equal(load_checkpoint(tmp_path / "last.pt")["model"]["w"], torch.arange(4.0))
    torn = list(tmp_path.glob(".last.pt.*.part"))
    assert len(torn) == 1 and torn[0].stat().st_size > 100_000
    with pytest.raises(ValueError, match="truncated or corrupted"):
        load_checkpoint(torn[0])
    assert sweep_temporaries(tmp_path) == 1


def test_slices_choose_exact_when_it_fits_and_fp16_only_below_the_cap(runs, tmp_path):
    from synxray.sr.config import apply_overrides
    from synxray.sr.slices import choose_precision, run_slices

    sizes = {"mb": {"fp32": 120.2, "fp16": 59.9}}
    assert choose_precision(None, max_mb=200, sizes=sizes)[0] == "fp32"
    assert choose_precision(None, max_mb=60, sizes=sizes)[0] == "fp16"
    with pytest.raises(ValueError, match="above --max-mb 60"):
        choose_precision(None, max_mb=60, precision="fp32", sizes=sizes)
    with pytest.raises(ValueError, match="fp32 120.2 MB, fp16 59.9 MB"):
        choose_precision(None, max_mb=50, sizes=sizes)

    _, full, _ = runs
    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(yaml.safe_dump(_cfg(tmp_path / "sliced", max_steps=2)))
    calls, logs = [], []

    def runner(config, overrides):  # in-process; the precision override set after validation (see _cfg)
        prec = [o.split("=", 1)[1] for o in overrides if o.startswith("train.checkpoint_precision=")]
        rest = [o for o in overrides if not o.startswith("train.checkpoint_precision=")]
        cfg = validate(apply_overrides(yaml.safe_load(cfg_file.read_text()), rest))
        cfg["train"]["checkpoint_precision"] = prec[0] if prec else "fp32"
        if not calls:
            cfg["train"]["time_limit_s"] = 0.0  # the first slice ends after one step
        tr = Trainer(cfg, _sets())
        calls.append((prec, tr.fit(), tr.step_losses))
        return calls[-1][1]

    with pytest.raises(ValueError, match="above --max-mb"):  # refused before any slice runs
        run_slices(cfg_file, slice_s=60, max_mb=1e-3, precision="fp32", runner=runner, log=logs.append)
    assert calls == []
    exact = choose_precision(cfg_file)[1]["mb"]["fp32"]
    summary = run_slices(cfg_file, slice_s=60, max_mb=exact * 0.9, precision="auto", runner=runner, log=logs.append)
    assert summary["finished"] and [c[0] for c in calls] == [["fp16"], ["fp16"]]
    assert "APPROXIMATE resume" in logs[0]
    assert load_checkpoint(tmp_path / "sliced" / "last.pt")["precision"] == "fp16"
    got = [l for c in calls for _, l in c[2]]
    ref = [l for _, l in full.step_losses[:2]]
    assert got[0] == ref[0] and got != ref and np.allclose(got, ref, rtol=5e-4)

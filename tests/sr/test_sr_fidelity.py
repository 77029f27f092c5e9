"""Fidelity to the official TTSR code (researchmm/TTSR), each against a small re-statement of it.

The re-statements follow model/MainNet.py (skips, concatenation order, merge
tail and clamp), trainer.py (LTE parameter group at lr_rate_lte, transferal
perceptual loss through ``LTE_copy`` with T attached), loss/loss.py (WGAN-GP
critic updated GAN_k=2 times with Adam betas (0, 0.9) before the generator's
term, on [-1, 1] images) and model/Vgg19.py (``features[0:30]``, relu5_1).
"""

import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from synxray.sr.archs import VGG19, build_network
from synxray.sr.config import validate
from synxray.sr.data import PairDataset
from synxray.sr.losses import AdversarialLoss, FDLoss, L1Loss, TransferalPerceptualLoss, fd_loss
from synxray.sr.train import Trainer

pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY = {"type": "TTSR", "n_feats": 8, "n_res_blocks": [1, 1, 1, 1]}


def _inputs(seed=0, h=6, r=8):
    g = torch.Generator().manual_seed(seed)
    lr = torch.rand(2, 1, h, h, generator=g)
    lr_sr = F.interpolate(lr, scale_factor=4, mode="bicubic", align_corners=False).clamp(0, 1)
    ref = torch.rand(2, 1, 4 * r, 4 * r, generator=g)
    return lr, lr_sr, ref, F.avg_pool2d(ref, 4).repeat_interleave(4, 2).repeat_interleave(4, 3)


def _official_mainnet(net, x, S, T3, T2, T1):
    """model/MainNet.py ``MainNet.forward`` re-stated over our layers (conv by conv)."""
    up = lambda t, f: F.interpolate(t, scale_factor=f, mode="bicubic", align_corners=False)  # noqa: E731
    relu = F.relu
    x = net.head(x)
    x = x + net.sfe(x)  # SFE: RBs + conv_tail, skip from the head
    x11 = x + net.fuse11(torch.cat((x, T3), 1)) * S
    x11 = x11 + net.rb11(x11)
    x21 = x11
    x22 = net.up12(x11)  # conv, pixel shuffle, ReLU
    x22 = x22 + net.fuse22(torch.cat((x22, T2), 1)) * up(S, 2)
    c = net.csfi2  # CSFI2: cat (x1, x21) and (x2, x12)
    x12 = relu(c.up(up(x21, 2)))
    x21d = relu(c.down(x22))
    r21 = relu(c.merge1(torch.cat((x21, x21d), 1)))
    r22 = relu(c.merge2(torch.cat((x22, x12), 1)))
    x21, x22 = x21 + net.rb21(r21), x22 + net.rb22(r22)  # skips from before CSFI
    x31, x32 = x21, x22
    x33 = net.up23(x22)
    x33 = x33 + net.fuse33(torch.cat((x33, T1), 1)) * up(S, 4)
    c = net.csfi3
    x12 = relu(c.up12(up(x31, 2)))
    x13 = relu(c.up14(up(x31, 4)))
    x21d = relu(c.down21(x32))
    x23 = relu(c.up24(up(x32, 2)))
    x31d = relu(c.down41b(relu(c.down41a(x33))))
    x32d = relu(c.down42(x33))
    r1 = relu(c.merge1(torch.cat((x31, x21d, x31d), 1)))
    r2 = relu(c.merge2(torch.cat((x32, x12, x32d), 1)))
    r3 = relu(c.merge4(torch.cat((x33, x13, x23), 1)))
    x31, x32, x33 = x31 + net.rb31(r1), x32 + net.rb32(r2), x33 + net.rb33(r3)
    t = net.tail  # MergeTail
    x13 = relu(t.up14(up(x31, 4)))
    x23 = relu(t.up24(up(x32, 2)))
    y = relu(t.merge(torch.cat((x33, x13, x23), 1)))
    return torch.clamp(t.tail2(t.tail1(y)), -1, 1)


def test_ttsr_forward_is_the_official_mainnet():
    torch.manual_seed(0)
    net = build_network(TINY)
    with torch.no_grad():  # large output weights, so that the final clamp is exercised
        net.tail.tail2.weight.mul_(40.0)
    lr, lr_sr, ref, ref_sr = _inputs()
    out = net(lr, lr_sr, ref, ref_sr)
    want = _official_mainnet(net, lr.expand(-1, 3, -1, -1) * 2 - 1, out["S"], out["T"][2], out["T"][1], out["T"][0])
    assert (want.abs() == 1).float().mean() > 0.05  # the clamp is active somewhere
    torch.testing.assert_close(out["sr"], (want.mean(1, keepdim=True) + 1) / 2, rtol=0, atol=1e-6)


def _cfg(tmp_path, losses, **train):
    return validate(
        {
            "name": "fid",
            "seed": 1,
            "device": "cpu",
            "network": TINY,
            "losses": losses,
            "discriminator": {
                "type": "Discriminator",
                "n_feats": 4,
                "n_stages": 2,
                "input_size": 32,
            },  # the crop of _sets()
            "train": {
                "epochs": 1,
                "batch_size": 2,
                "log_every": 1,
                "progress": False,
                "out_dir": str(tmp_path),
                **train,
            },
        }
    )


def _sets():
    rng = np.random.default_rng(0)
    v = [rng.integers(0, 256, (32, 32), dtype=np.uint8) for _ in range(3)]
    return {"train": PairDataset(v[:2], v[1:3], crop=32), "val": PairDataset(v[2:], v[:1])}


def test_lte_trains_in_its_own_group_at_1e_5(tmp_path):
    tr = Trainer(_cfg(tmp_path, [{"type": "L1Loss"}, {"type": "DualLoss", "n_feats": 4}]), _sets())
    groups = {g["name"]: g for g in tr.opt_g.param_groups}
    assert groups["main"]["lr"] == 1e-4 and groups["lte"]["lr"] == 1e-5
    lte = {id(p) for p in tr.net.lte.parameters()}
    assert {id(p) for p in groups["lte"]["params"]} == lte
    main = {id(p) for p in groups["main"]["params"]}
    want = {id(p) for p in tr.net.parameters()} - lte | {id(p) for p in tr.losses[1].parameters()}
    assert main == want  # the rest of the network and the dual model at lr


def test_transferal_perceptual_loss_uses_a_frozen_lte_copy_with_t_attached():
    torch.manual_seed(0)
    net = build_network(TINY)
    lr, lr_sr, ref, ref_sr = _inputs(1)

    def grads(loss_fn):
        net.zero_grad(set_to_none=True)
        out = net(lr, lr_sr, ref, ref_sr)
        loss_fn(out).backward()
        return {n: (p.grad.clone() if p.grad is not None else torch.zeros_like(p)) for n, p in net.named_parameters()}

    def official(out):  # trainer.py: LTE_copy loaded with LTE's weights, frozen; T not detached
        lte_copy = copy.deepcopy(net.lte).requires_grad_(False)
        feats = lte_copy(out["sr"])
        return 0.01 * sum(F.mse_loss(f, t) for f, t in zip(feats, out["T"])) / 3

    ours = grads(lambda out: TransferalPerceptualLoss(0.01)({}, out, net))
    want = grads(official)
    for n in ours:
        torch.testing.assert_close(ours[n], want[n], rtol=1e-4, atol=1e-10, msg=n)
    lte_grad = sum(float(ours[n].abs().sum()) for n in ours if n.startswith("lte."))
    assert lte_grad > 0  # the LTE learns through T = LTE(Ref) patches
    detached_t = grads(
        lambda out: (
            0.01
            * sum(
                F.mse_loss(f, t.detach())
                for f, t in zip(copy.deepcopy(net.lte).requires_grad_(False)(out["sr"]), out["T"])
            )
            / 3
        )
    )
    diff = sum(float((detached_t[n] - ours[n]).abs().sum()) for n in ours if n.startswith("lte."))
    assert diff > 0.1 * lte_grad  # detaching T (or an unfrozen LTE on SR) would change the LTE's gradient


def test_perceptual_vgg_is_features_0_to_30_relu5_1():
    vgg = VGG19(in_channels=3)
    layers = list(vgg.features)
    assert len(layers) == 30 and isinstance(layers[29], torch.nn.ReLU)
    assert isinstance(layers[28], torch.nn.Conv2d) and layers[28].in_channels == layers[28].out_channels == 512
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in layers) == 4
    assert validate({"losses": [{"type": "PerceptualLoss"}]})["losses"][0].get("layer") is None  # default applies
    from synxray.sr.losses import PerceptualLoss

    assert len(PerceptualLoss().vgg.features) == 30


def test_critic_steps_twice_before_the_generator_with_betas_0_09(tmp_path):
    cfg = _cfg(tmp_path, [{"type": "L1Loss"}, {"type": "AdversarialLoss", "weight": 1e-3}], max_steps=1)
    tr = Trainer(cfg, _sets())
    assert tr.opt_d.param_groups[0]["betas"] == (0.0, 0.9) and tr.cfg["train"]["critic_steps"] == 2
    calls = []
    orig_critic_loss = tr.adv.critic_loss
    tr.adv.critic_loss = lambda *a: (calls.append("critic"), orig_critic_loss(*a))[1]
    orig_fwd = tr.adv.forward
    tr.adv.forward = lambda *a: (calls.append("generator"), orig_fwd(*a))[1]
    from torch.utils.data import default_collate

    batch = default_collate([tr.train_set[0], tr.train_set[1]])
    net0 = copy.deepcopy(tr.net)
    res = tr.train_step(batch, epoch=0)
    assert calls == ["critic", "critic", "generator"]
    with torch.no_grad():  # the generator's term uses the critic after its two updates
        sr0 = net0(batch["LR"], batch["LR_sr"], batch["Ref"], batch["Ref_sr"])["sr"]
        want = -1e-3 * tr.critic(sr0 * 2 - 1).mean()
    assert res["AdversarialLoss"] == pytest.approx(float(want), rel=1e-5, abs=1e-9)


def test_gradient_penalty_is_measured_on_signed_images():
    """Critic D(x) = <w, x> on [-1, 1] input: its gradient there is w, so GP = (||w|| - 1)^2."""
    w = torch.randn(1, 1, 6, 6, generator=torch.Generator().manual_seed(2))

    def critic(x):
        return (x * w).flatten(1).sum(1)

    g = torch.Generator().manual_seed(3)
    real, fake = torch.rand(3, 1, 6, 6, generator=g), torch.rand(3, 1, 6, 6, generator=g)
    got = AdversarialLoss(gp_weight=10.0).critic_loss(critic, real, fake)
    want = critic(fake * 2 - 1).mean() - critic(real * 2 - 1).mean() + 10.0 * (w.norm() - 1) ** 2
    assert got.item() == pytest.approx(want.item(), rel=1e-5)


def test_reconstruction_terms_on_signed_range_and_fd_norms():
    rng = np.random.default_rng(4)
    hr, sr = rng.random((2, 1, 16, 12)), rng.random((2, 1, 16, 12))
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    batch, out = {"HR": t(hr)}, {"sr": t(sr)}
    assert L1Loss(1.0)(batch, out).item() == pytest.approx(np.mean(np.abs((2 * sr - 1) - (2 * hr - 1))), rel=1e-12)
    assert L1Loss(1.0, signed=False)(batch, out).item() == pytest.approx(np.mean(np.abs(sr - hr)), rel=1e-12)
    want = np.mean(np.abs(np.fft.rfft2(2 * hr - 1) - np.fft.rfft2(2 * sr - 1)))
    assert FDLoss(1.0)(batch, out).item() == pytest.approx(want, rel=1e-12)
    want_o = np.mean(np.abs(np.fft.rfft2(2 * hr - 1, norm="ortho") - np.fft.rfft2(2 * sr - 1, norm="ortho")))
    assert FDLoss(1.0, norm="ortho")(batch, out).item() == pytest.approx(want_o, rel=1e-12)
    with pytest.raises(ValueError, match="norm"):
        FDLoss(1.0, norm="forward")


def test_orthonormal_fd_does_not_grow_with_the_crop_side():
    """White error: |FFT| grows with the side for the thesis form, not for the orthonormal one."""
    g = torch.Generator().manual_seed(5)
    ratio = {}
    for norm in ("backward", "ortho"):
        v = [
            fd_loss(torch.rand(4, 1, n, n, generator=g), torch.rand(4, 1, n, n, generator=g), norm).item()
            for n in (48, 128)
        ]
        ratio[norm] = v[1] / v[0]
    assert ratio["backward"] == pytest.approx(128 / 48, rel=0.05)
    assert ratio["ortho"] == pytest.approx(1.0, rel=0.05)

"""Losses against independent computations: NumPy FFT, analytic gradient penalty, manual L1."""

import numpy as np
import pytest
import torch

from synxray.sr.losses import DualLoss, FDLoss, L1Loss, build_loss, fd_loss, gradient_penalty

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_fd_loss_equals_numpy_fft():
    rng = np.random.default_rng(0)
    hr, sr = rng.random((2, 1, 12, 10)), rng.random((2, 1, 12, 10))
    want = np.mean(np.abs(np.fft.rfft2(hr) - np.fft.rfft2(sr)))  # complex modulus, half spectrum
    got = fd_loss(torch.from_numpy(sr).float(), torch.from_numpy(hr).float())
    assert got.item() == pytest.approx(want, rel=1e-5)
    got64 = fd_loss(torch.from_numpy(sr), torch.from_numpy(hr))
    assert got64.item() == pytest.approx(want, rel=1e-12)


def test_fd_loss_module_weight_zero_and_gradient():
    hr = torch.rand(1, 1, 8, 8)
    sr = torch.rand(1, 1, 8, 8, requires_grad=True)
    m = FDLoss(weight=0.01)
    assert m({"HR": hr}, {"sr": hr}).item() == 0.0
    v = m({"HR": hr}, {"sr": sr})
    assert v.item() == pytest.approx(0.01 * fd_loss(2 * sr - 1, 2 * hr - 1).item(), rel=1e-6)  # on [-1, 1]
    assert v.item() == pytest.approx(0.02 * fd_loss(sr, hr).item(), rel=1e-5)  # linear: twice the [0, 1] value
    v.backward()
    assert torch.isfinite(sr.grad).all() and sr.grad.abs().sum() > 0


def test_gradient_penalty_of_linear_critic_is_analytic():
    """D(x) = <w, x>: grad norm is ||w|| everywhere, so GP = (||w|| - 1)^2."""
    w = torch.randn(1, 1, 6, 6, generator=torch.Generator().manual_seed(0))

    def critic(x):
        return (x * w).flatten(1).sum(1)

    gp = gradient_penalty(critic, torch.rand(3, 1, 6, 6), torch.rand(3, 1, 6, 6))
    assert gp.item() == pytest.approx((w.norm().item() - 1.0) ** 2, rel=1e-5)


def test_l1_and_dual_losses_equal_manual():
    g = torch.Generator().manual_seed(1)
    hr, sr, lr = (
        torch.rand(2, 1, 16, 16, generator=g),
        torch.rand(2, 1, 16, 16, generator=g),
        torch.rand(2, 1, 4, 4, generator=g),
    )
    batch, out = {"HR": hr, "LR": lr}, {"sr": sr}
    # on [-1, 1] images (the official TTSR's range): twice the [0, 1] difference
    assert L1Loss(2.0)(batch, out).item() == pytest.approx(2.0 * 2.0 * (sr - hr).abs().mean().item(), rel=1e-6)
    d = DualLoss(weight=1e-3, n_feats=4)
    with torch.no_grad():
        want = 1e-3 * ((2 * lr - 1) - (2 * d.dual(sr) - 1)).abs().mean()
    assert d(batch, out).item() == pytest.approx(want.item(), rel=1e-6)
    assert sum(p.numel() for p in d.parameters()) > 0  # the dual model trains with the generator


def test_adversarial_critic_loss_sign():
    adv = build_loss({"type": "AdversarialLoss", "weight": 1e-3, "gp_weight": 0.0})

    def critic(x):
        return x.flatten(1).mean(1)

    real, fake = torch.ones(2, 1, 4, 4), torch.zeros(2, 1, 4, 4)
    # the critic sees [-1, 1]: real -> 1, fake -> -1, so E[D(fake)] - E[D(real)] = -2
    assert adv.critic_loss(critic, real, fake).item() == pytest.approx(-2.0)
    assert adv({}, {"sr": real}, None, critic).item() == pytest.approx(-1e-3)


def test_unknown_loss_kwarg_is_an_error():
    with pytest.raises(ValueError, match="wieght"):
        build_loss({"type": "L1Loss", "wieght": 1.0})

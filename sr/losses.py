"""Losses of TTSR, TTSR-FD and TTSR-DMK: a plain function plus a thin weighted module.

Each module's ``forward`` takes the batch dict and the network output dict
(see :mod:`sr.archs`) and returns a scalar already multiplied by ``weight``,
so a config lists losses by ``type`` and ``weight`` and training sums them.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from synxray.sr.archs import VGG19, DualModel
from synxray.sr.registry import LOSSES

__all__ = [
    "LOSSES",
    "build_loss",
    "fd_loss",
    "gradient_penalty",
    "L1Loss",
    "FDLoss",
    "PerceptualLoss",
    "TransferalPerceptualLoss",
    "AdversarialLoss",
    "DualLoss",
]


def build_loss(opt: dict) -> nn.Module:
    """Build a registered loss from ``{"type": name, "weight": w, **kwargs}``."""
    return LOSSES.build(opt)


def fd_loss(sr, hr, norm: str = "backward"):
    """Frequency-domain loss ``mean |rfft2(HR) - rfft2(SR)|`` (complex modulus), thesis Eq. 5-4.

    Parameters
    ----------
    sr, hr : Tensor (B, C, H, W)
    norm : {"backward", "ortho"}
        ``"backward"``: the thesis's unnormalised FFT, whose modulus grows with the
        image side (so a fixed weight weighs more on larger crops); ``"ortho"``: the
        unitary FFT (divided by ``sqrt(H*W)``), independent of the crop size for white error.

    Returns
    -------
    Tensor ()
        Mean over the (B, C, H, W//2+1) half-spectrum of the modulus of the difference.
    """
    if sr.shape != hr.shape:
        raise ValueError(f"sr and hr shapes do not match ({tuple(sr.shape)} vs {tuple(hr.shape)})")
    if norm not in _FD_NORMS:
        raise ValueError(f"fd_loss norm must be one of {', '.join(_FD_NORMS)}, got {norm!r}")
    return torch.abs(torch.fft.rfft2(hr, norm=norm) - torch.fft.rfft2(sr, norm=norm)).mean()


_FD_NORMS = ("backward", "ortho")


def _signed(x, signed: bool):
    """[0, 1] images -> [-1, 1] (the official TTSR's range, where its loss weights were set) if ``signed``."""
    return x * 2.0 - 1.0 if signed else x


def gradient_penalty(critic: nn.Module, real, fake):
    """WGAN-GP penalty ``E[(||grad D(x_hat)||_2 - 1)^2]`` on random interpolates (B, C, H, W)."""
    a = torch.rand(real.shape[0], 1, 1, 1, device=real.device, dtype=real.dtype)
    x = (a * real + (1 - a) * fake).requires_grad_(True)
    (g,) = torch.autograd.grad(critic(x).sum(), x, create_graph=True)
    return ((g.flatten(1).norm(dim=1) - 1) ** 2).mean()


class _Weighted(nn.Module):
    needs_critic = False
    #: Active during the warm-up epochs (pixel-fidelity terms: L1, FD, dual); the others wait.
    reconstruction = False

    def __init__(self, weight: float = 1.0):
        super().__init__()
        self.weight = float(weight)


@LOSSES.register
class L1Loss(_Weighted):
    """Reconstruction loss ``weight * mean |SR - HR|`` over (B, 1, H, W).

    ``signed=True`` (default) measures it on images mapped to [-1, 1], as the official
    TTSR does (twice the value on [0, 1]), so the loss weights balance as published.
    """

    reconstruction = True

    def __init__(self, weight: float = 1.0, signed: bool = True):
        super().__init__(weight)
        self.signed = bool(signed)

    def forward(self, batch, out, model=None):
        return self.weight * F.l1_loss(_signed(out["sr"], self.signed), _signed(batch["HR"], self.signed))


@LOSSES.register
class FDLoss(_Weighted):
    """``weight * fd_loss(SR, HR, norm)``; thesis's lambda_fd = 1e-2.  A fidelity term: active in the warm-up.

    Parameters
    ----------
    norm : {"backward", "ortho"}
        The thesis's unnormalised FFT (default) or the orthonormal one (see :func:`fd_loss`).
    signed : bool
        On [-1, 1] images (the official range, default) or [0, 1].
    """

    reconstruction = True

    def __init__(self, weight: float = 1e-2, norm: str = "backward", signed: bool = True):
        super().__init__(weight)
        if norm not in _FD_NORMS:
            raise ValueError(f"FDLoss norm must be one of {', '.join(_FD_NORMS)}, got {norm!r}")
        self.norm, self.signed = norm, bool(signed)

    def forward(self, batch, out, model=None):
        return self.weight * fd_loss(_signed(out["sr"], self.signed), _signed(batch["HR"], self.signed), self.norm)


@LOSSES.register
class PerceptualLoss(_Weighted):
    """``weight * mean (VGG19_layer(SR) - VGG19_layer(HR))^2`` (thesis Eq. 2-12), frozen VGG19.

    Parameters
    ----------
    layer : str
        VGG19 layer name, default ``relu5_1`` (``features[0:30]``, the official TTSR's).
    vgg19_weights : str, optional
        Local weights file; random init, logged, without.
    """

    def __init__(
        self, weight: float = 1e-2, layer: str = "relu5_1", vgg19_weights: str | None = None, in_channels: int = 3
    ):
        super().__init__(weight)
        self.vgg = VGG19(layer, vgg19_weights, in_channels)

    def forward(self, batch, out, model=None):
        with torch.no_grad():
            target = self.vgg(batch["HR"])
        return self.weight * F.mse_loss(self.vgg(out["sr"]), target)


@LOSSES.register
class TransferalPerceptualLoss(_Weighted):
    """``weight * mean_j mean (LTE'_j(SR) - T_j)^2`` over the three levels (thesis Eq. 2-13).

    As the official TTSR (model/TTSR.py ``LTE_copy``): ``LTE'`` is a frozen copy of
    the model's texture extractor ``model.lte`` with its current weights, so SR
    receives gradients through it but the LTE's weights do not; the transferred
    textures ``out["T"]`` stay attached, so the LTE learns through ``T = LTE(Ref)``
    patches.  SISR outputs (no ``T``) contribute 0.
    """

    def forward(self, batch, out, model=None):
        if "T" not in out:
            return out["sr"].new_zeros(())
        lte = model.lte
        frozen = {k: v.detach() for k, v in lte.named_parameters()} | dict(lte.named_buffers())
        feats = torch.func.functional_call(lte, frozen, (out["sr"],))
        return self.weight * sum(F.mse_loss(f, t) for f, t in zip(feats, out["T"])) / len(feats)


@LOSSES.register
class AdversarialLoss(_Weighted):
    """WGAN-GP generator term ``-weight * E[D(SR)]``; the trainer updates the critic with :meth:`critic_loss`.

    Parameters
    ----------
    gp_weight : float
        Gradient-penalty weight (10).
    """

    needs_critic = True

    def __init__(self, weight: float = 1e-3, gp_weight: float = 10.0):
        super().__init__(weight)
        self.gp_weight = float(gp_weight)

    def forward(self, batch, out, model=None, critic=None):
        return -self.weight * critic(out["sr"] * 2.0 - 1.0).mean()

    def critic_loss(self, critic, real, fake):
        """``E[D(fake)] - E[D(real)] + gp_weight * GP`` for (B, 1, H, W) real/fake in [0, 1] (fake detached).

        The critic sees [-1, 1] images, as the official TTSR's, so the penalty's
        unit gradient norm is measured in that range.
        """
        real, fake = real * 2.0 - 1.0, fake.detach() * 2.0 - 1.0
        return critic(fake).mean() - critic(real).mean() + self.gp_weight * gradient_penalty(critic, real, fake)


@LOSSES.register
class DualLoss(_Weighted):
    """Dual regression ``weight * mean |LR - D(SR)|`` (thesis Eq. 5-5); owns the dual model D.

    ``signed=True`` measures it on [-1, 1] like the reconstruction loss (same balance).

    D's parameters train with the generator's optimizer (they are part of this
    module, which the trainer adds to the optimised parameters).
    """

    has_params = True
    reconstruction = True

    def __init__(
        self, weight: float = 1e-3, n_feats: int = 64, in_channels: int = 1, scale: int = 4, signed: bool = True
    ):
        super().__init__(weight)
        self.dual = DualModel(in_channels, n_feats, scale)
        self.signed = bool(signed)

    def forward(self, batch, out, model=None):
        d = self.dual(out["sr"])  # D maps [0, 1] SR to a [0, 1] LR estimate
        return self.weight * F.l1_loss(_signed(d, self.signed), _signed(batch["LR"], self.signed))

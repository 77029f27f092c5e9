"""Networks for x4 super-resolution of gray X-ray images, registered by name.

Every network maps gray images in ``[0, 1]`` to a gray SR image in ``[0, 1]``
through one call signature, so training and evaluation never branch on the
model name::

    out = net(lr, lr_sr=None, ref=None, ref_sr=None)
    out["sr"]            # (B, 1, s*h, s*w)

with ``lr`` (B, 1, h, w), ``lr_sr`` = ``lr`` bicubic-upsampled (B, 1, s*h, s*w),
``ref`` (B, 1, Hr, Wr) and ``ref_sr`` = ``ref`` down- then up-sampled.  SISR
networks ignore the reference.  Inside, gray is repeated to 3 channels
(``in_channels=3``, the thesis's setting) or kept as one (``in_channels=1``) and
mapped to ``[-1, 1]``; the output is the channel mean mapped back.

``global_residual=True`` adds ``lr_sr`` to the network output (the network
learns the residual over bicubic); the original TTSR/RCAN/ESRGAN do not.
"""

from __future__ import annotations

import logging
import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from synxray.sr.registry import ARCHS

__all__ = [
    "ARCHS",
    "build_network",
    "VGG19",
    "LTE",
    "TTSR",
    "DualModel",
    "RCAN",
    "RRDBNet",
    "Bicubic",
    "Discriminator",
    "relevance",
    "transfer",
    "search_transfer",
    "VGG19_LAYERS",
]

log = logging.getLogger("sr")


def build_network(opt: dict) -> nn.Module:
    """Build a registered network from ``{"type": name, **kwargs}``."""
    return ARCHS.build(opt)


# ---------------------------------------------------------------- VGG19

_VGG19_CFG = (64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M")


def _vgg19_layer_names() -> list[str]:
    names, block, conv = [], 1, 1
    for v in _VGG19_CFG:
        if v == "M":
            names.append(f"pool{block}")
            block, conv = block + 1, 1
        else:
            names += [f"conv{block}_{conv}", f"relu{block}_{conv}"]
            conv += 1
    return names


#: Layer names of ``VGG19.features`` in index order (``relu5_4`` is index 35).
VGG19_LAYERS = tuple(_vgg19_layer_names())


def _vgg19_features(upto: str, in_channels: int = 3) -> nn.Sequential:
    """VGG19 ``features`` up to and including layer ``upto``, indexed as torchvision's."""
    if upto not in VGG19_LAYERS:
        raise ValueError(f"unknown VGG19 layer {upto!r}; choose one of {', '.join(VGG19_LAYERS)}")
    layers, c = [], in_channels
    for v in _VGG19_CFG:
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=False)]
            c = v
    return nn.Sequential(*layers[: VGG19_LAYERS.index(upto) + 1])


def load_vgg19_weights(features: nn.Sequential, path, what: str = "VGG19") -> None:
    """Load ImageNet VGG19 weights from a local file into ``features`` (in place).

    Parameters
    ----------
    features : nn.Sequential
        From :func:`_vgg19_features`; only its layers are loaded.
    path : str or None
        A ``torch.save``-d state dict with torchvision's keys ``features.N.weight`` / ``.bias``
        (or bare ``N.weight``).  ``None`` keeps the random initialisation, logged as a warning.
    """
    if path is None:
        log.warning(
            "%s: no VGG19 weights file given -> RANDOM initialisation (features are not ImageNet "
            "features; pass vgg19_weights=PATH to load torchvision's vgg19 state dict)",
            what,
        )
        return
    if not os.path.isfile(path):
        raise OSError(f"VGG19 weights file {path} not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only refuses other pickled objects: nothing in the file ran
        raise ValueError(
            f"VGG19 weights file {path} is not a state dict of tensors ({type(exc).__name__}); refused: "
            "give torchvision's vgg19 weights saved with torch.save(model.state_dict())"
        ) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"VGG19 weights file {path} is not a state dict of tensors; refused")
    state = {k[len("features.") :] if k.startswith("features.") else k: v for k, v in state.items()}
    own = features.state_dict()
    for k in own:
        if k not in state:
            raise ValueError(f"VGG19 weights file {path} lacks key features.{k}")
        w = state[k]
        if w.shape != own[k].shape and k == "0.weight" and own[k].shape[1] == 1:
            w = w.sum(dim=1, keepdim=True)  # 1-channel input: gray = sum of RGB filters
        own[k] = w
    features.load_state_dict(own)
    log.info("%s: loaded VGG19 weights from %s", what, path)


_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


class _ImageNetNorm(nn.Module):
    """``[0, 1]`` images (B, C, H, W), C in {1, 3}, normalised with ImageNet statistics."""

    def __init__(self, in_channels: int):
        super().__init__()
        mean, std = torch.tensor(_MEAN), torch.tensor(_STD)
        if in_channels == 1:
            mean, std = mean.mean(0, keepdim=True), std.mean(0, keepdim=True)
        self.register_buffer("mean", mean.view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", std.view(1, -1, 1, 1), persistent=False)

    def forward(self, x):
        return (x - self.mean) / self.std


class VGG19(nn.Module):
    """Frozen VGG19 feature extractor for the perceptual loss.

    Parameters
    ----------
    layer : str
        Last layer: ``"relu5_1"`` (``features[0:30]``, the official TTSR's) or e.g. ``"relu5_4"``.
    weights : str, optional
        Local VGG19 state-dict file (see :func:`load_vgg19_weights`); random init without.
    in_channels : int
        1 or 3; gray input is repeated to 3 channels when 3.

    Input (B, 1, H, W) in ``[0, 1]``; output (B, 512, H/16, W/16) for ``relu5_*``.
    """

    def __init__(self, layer: str = "relu5_1", weights: str | None = None, in_channels: int = 3):
        super().__init__()
        self.in_channels = int(in_channels)
        self.norm = _ImageNetNorm(self.in_channels)
        self.features = _vgg19_features(layer, self.in_channels)
        load_vgg19_weights(self.features, weights, "perceptual VGG19")
        for p in self.parameters():
            p.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):
        return super().train(False)  # frozen: always eval

    def forward(self, x):
        return self.features(self.norm(_gray_to(x, self.in_channels)))


class LTE(nn.Module):
    """Learnable texture extractor: VGG19 to ``relu3_1``, three scales (trainable).

    Input (B, 1, H, W) in ``[0, 1]``; returns ``(lv1, lv2, lv3)`` of shapes
    (B, 64, H, W), (B, 128, H/2, W/2), (B, 256, H/4, W/4) (``relu1_1``, ``relu2_1``, ``relu3_1``).
    """

    channels = (64, 128, 256)

    def __init__(self, in_channels: int = 3, vgg19_weights: str | None = None):
        super().__init__()
        self.in_channels = int(in_channels)
        self.norm = _ImageNetNorm(self.in_channels)
        f = _vgg19_features("relu3_1", self.in_channels)
        load_vgg19_weights(f, vgg19_weights, "TTSR texture extractor (LTE)")
        self.slice1, self.slice2, self.slice3 = f[0:2], f[2:7], f[7:12]

    def forward(self, x):
        x = self.norm(_gray_to(x, self.in_channels))
        lv1 = self.slice1(x)
        lv2 = self.slice2(lv1)
        return lv1, lv2, self.slice3(lv2)


# ---------------------------------------------------------------- helpers


def _gray_to(x, channels: int):
    """(B, 1, H, W) -> (B, channels, H, W) by repetition (3-channel input passes through)."""
    if x.shape[1] == channels:
        return x
    if x.shape[1] != 1:
        raise ValueError(f"expected gray images (B, 1, H, W), got shape {tuple(x.shape)}")
    return x.expand(-1, channels, -1, -1)


def _to_net(x, channels: int):
    """[0, 1] gray (B, 1, H, W) -> [-1, 1] (B, channels, H, W)."""
    return _gray_to(x, channels) * 2.0 - 1.0


def _from_net(y):
    """[-1, 1] (B, C, H, W) -> [0, 1] gray (B, 1, H, W), channel mean."""
    return (y.mean(dim=1, keepdim=True) + 1.0) * 0.5


def _upsampled(lr, lr_sr, scale: int):
    if lr_sr is not None:
        return lr_sr
    return F.interpolate(lr, scale_factor=scale, mode="bicubic", align_corners=False).clamp(0, 1)


def _check_lr(lr, scale: int, lr_sr=None):
    if lr.dim() != 4 or lr.shape[1] != 1:
        raise ValueError(f"lr must be gray (B, 1, h, w), got shape {tuple(lr.shape)}")
    if lr_sr is not None and tuple(lr_sr.shape[-2:]) != (lr.shape[-2] * scale, lr.shape[-1] * scale):
        raise ValueError(f"lr_sr must be x{scale} the lr size, got {tuple(lr_sr.shape)} vs {tuple(lr.shape)}")


def _conv(cin, cout, k=3, stride=1):
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)


class ResBlock(nn.Module):
    """conv-ReLU-conv with identity skip; (B, nf, H, W) -> same."""

    def __init__(self, nf: int, res_scale: float = 1.0):
        super().__init__()
        self.body = nn.Sequential(_conv(nf, nf), nn.ReLU(inplace=True), _conv(nf, nf))
        self.res_scale = res_scale

    def forward(self, x):
        return x + self.body(x) * self.res_scale


def _res_stack(nf: int, n: int) -> nn.Sequential:
    return nn.Sequential(*[ResBlock(nf) for _ in range(n)], _conv(nf, nf))


def _upsampler(nf: int, scale: int) -> nn.Sequential:
    """Pixel-shuffle x2 stages: (B, nf, H, W) -> (B, nf, scale*H, scale*W)."""
    n = int(round(math.log2(scale)))
    if 2**n != scale:
        raise ValueError(f"scale must be a power of 2, got {scale}")
    layers = []
    for _ in range(n):
        layers += [_conv(nf, 4 * nf), nn.PixelShuffle(2), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


# ---------------------------------------------------------------- relevance search


def _unfold_norm(x):
    """3x3 patches (pad 1), L2-normalised: (B, C, h, w) -> (B, 9C, h*w)."""
    return F.normalize(F.unfold(x, 3, padding=1), dim=1)


def relevance(q, k, chunk: int | None = None):
    """Hard and soft attention from normalised 3x3-patch inner products.

    Parameters
    ----------
    q : Tensor (B, C, h, w)
        Query texture features, ``LTE(LR_sr)`` at ``relu3_1``.
    k : Tensor (B, C, hr, wr)
        Key features, ``LTE(Ref_sr)`` at ``relu3_1``.
    chunk : int, optional
        Queries per block.  ``None`` is the dense form, one (B, hr*wr, h*w)
        relevance matrix; an int bounds that matrix to (B, hr*wr, chunk).

    Returns
    -------
    star : Tensor (B, h*w)
        Max relevance per query (soft attention ``S``), differentiable.
    index : LongTensor (B, h*w)
        Argmax reference position per query (hard attention ``H``).
    """
    if q.dim() != 4 or k.dim() != 4 or q.shape[:2] != k.shape[:2]:
        raise ValueError(f"q and k must be (B, C, h, w) with equal B and C, got {tuple(q.shape)} vs {tuple(k.shape)}")
    qu = _unfold_norm(q)  # (B, 9C, L)
    ku = _unfold_norm(k).transpose(1, 2)  # (B, Lr, 9C)
    L = qu.shape[-1]
    if chunk is None or chunk >= L:
        return torch.bmm(ku, qu).max(dim=1)
    stars, idxs = [], []
    for s in range(0, L, int(chunk)):
        st, ix = torch.bmm(ku, qu[:, :, s : s + int(chunk)]).max(dim=1)
        stars.append(st)
        idxs.append(ix)
    return torch.cat(stars, 1), torch.cat(idxs, 1)


#: Texture border normalisations of :func:`transfer`: the official constant 9, or the true overlap count.
TEXTURE_NORMS = ("official", "overlap")


def _check_norm(norm: str) -> None:
    if norm not in TEXTURE_NORMS:
        raise ValueError(
            f"texture_norm must be official (fold / 9, the official TTSR) or overlap (fold / patch-overlap "
            f"count), got {norm!r}"
        )


def _transfer_dense(v, index, out_hw, ksize, stride, pad, norm="official"):
    """Reference transfer: unfold V, gather patches, fold, divide by 9 (``official``) or the overlap count."""
    B, C = v.shape[:2]
    vu = F.unfold(v, ksize, padding=pad, stride=stride)  # (B, C*k*k, Lr)
    t = torch.gather(vu, 2, index.unsqueeze(1).expand(-1, vu.shape[1], -1))  # (B, C*k*k, L)
    t = F.fold(t, out_hw, ksize, padding=pad, stride=stride)
    if norm == "official":
        return t / float((ksize // stride) ** 2)  # 9 at every level: the interior overlap count
    ones = torch.ones(1, ksize * ksize, index.shape[1], dtype=v.dtype, device=v.device)
    return t / F.fold(ones, out_hw, ksize, padding=pad, stride=stride)


def _transfer_offsets(v, index, out_hw, ksize, stride, pad, q_hw, r_hw, norm="official"):
    """Same result as :func:`_transfer_dense` without unfolded tensors: one gather per patch offset.

    Query patch (qy, qx) covers output pixels ``(s*qy - p + dy, s*qx - p + dx)``
    and takes V at ``(s*ry - p + dy, s*rx - p + dx)`` for its best match (ry, rx).
    """
    B, C, Hv, Wv = v.shape
    (h, w), (_, wr) = q_hw, r_hw
    Ho, Wo = out_hw
    vp = F.pad(v, (pad, pad, pad, pad)).reshape(B, C, -1)
    Wp = Wv + 2 * pad
    base = (stride * (index // wr)) * Wp + stride * (index % wr)  # (B, L) top-left in padded V
    out = v.new_zeros(B, C, Ho + 2 * pad + stride, Wo + 2 * pad + stride)
    cnt = v.new_zeros(1, 1, Ho + 2 * pad + stride, Wo + 2 * pad + stride)
    for dy in range(ksize):
        for dx in range(ksize):
            src = (base + dy * Wp + dx).unsqueeze(1).expand(-1, C, -1)
            vals = torch.gather(vp, 2, src).view(B, C, h, w)
            out[:, :, dy : dy + stride * h : stride, dx : dx + stride * w : stride] += vals
            cnt[:, :, dy : dy + stride * h : stride, dx : dx + stride * w : stride] += 1
    out = out[:, :, pad : pad + Ho, pad : pad + Wo]
    if norm == "official":
        return out / float((ksize // stride) ** 2)
    return out / cnt[:, :, pad : pad + Ho, pad : pad + Wo]


#: Above this size of the unfolded value tensor, :func:`transfer` uses the offset form.
_DENSE_TRANSFER_BYTES = 256 * 2**20


def transfer(v, index, q_hw, r_hw, level: int, dense: bool | None = None, norm: str = "official"):
    """Transferred texture ``T`` at one level from hard-attention indices.

    Parameters
    ----------
    v : Tensor (B, C, f*hr, f*wr)
        Value features ``LTE(Ref)`` at level ``level`` (f = 1, 2, 4 for levels 3, 2, 1).
    index : LongTensor (B, h*w)
        From :func:`relevance`.
    q_hw, r_hw : (int, int)
        Query (LR) and reference feature sizes at level 3.
    dense : bool, optional
        ``True``: the unfold/fold form (memory grows with k*k*C*h*w); ``False``: one gather
        per patch offset (memory of the output only); ``None``: unfold/fold under autograd
        while its tensor stays below 256 MiB (its backward is cheaper), offsets otherwise.
    norm : {"official", "overlap"}
        ``"official"`` (default): the folded patches divided by the constant 9, as the official
        TTSR ``SearchTransfer`` (``F.fold(...) / (3. * 3.)``), so positions within one patch of
        the border (fewer than 9 overlapping patches) are damped: 4/9 at the corners, 6/9 along
        the edges.  ``"overlap"``: divided by the true overlap count (a plain average everywhere;
        this project's legacy form).  The interior is the same in both.

    Returns
    -------
    Tensor (B, C, f*h, f*w)
        Patches of ``3f x 3f`` (stride f), folded and normalised by ``norm``.
    """
    _check_norm(norm)
    f = {3: 1, 2: 2, 1: 4}[level]
    ksize, stride, pad = 3 * f, f, f
    out_hw = (q_hw[0] * f, q_hw[1] * f)
    if tuple(v.shape[-2:]) != (r_hw[0] * f, r_hw[1] * f):
        raise ValueError(f"value features {tuple(v.shape)} do not match reference size {r_hw} at level {level}")
    if dense is None:  # unfold/fold is faster under autograd; offsets when it would be large or without grad
        big = v.shape[0] * v.shape[1] * ksize * ksize * index.shape[1] * v.element_size() > _DENSE_TRANSFER_BYTES
        dense = torch.is_grad_enabled() and v.requires_grad and not big
    if dense:
        return _transfer_dense(v, index, out_hw, ksize, stride, pad, norm)
    return _transfer_offsets(v, index, out_hw, ksize, stride, pad, q_hw, r_hw, norm)


def search_transfer(q, k, values, chunk: int | None = 1024, dense: bool = False, norm: str = "official"):
    """Relevance search and texture transfer at the three LTE levels.

    Parameters
    ----------
    q, k : Tensor (B, 256, h, w), (B, 256, hr, wr)
    values : (v1, v2, v3)
        ``LTE(Ref)``: (B, 64, 4hr, 4wr), (B, 128, 2hr, 2wr), (B, 256, hr, wr).
    chunk : int or None
        Queries per relevance block (``None``: dense).
    dense : bool
        Dense relevance and unfold/fold transfer (the original form, for tests);
        otherwise chunked relevance and :func:`transfer`'s automatic choice.
    norm : {"official", "overlap"}
        Texture border normalisation (see :func:`transfer`).

    Returns
    -------
    S : Tensor (B, 1, h, w)
        Soft attention (max relevance).
    T : (T1, T2, T3)
        (B, 64, 4h, 4w), (B, 128, 2h, 2w), (B, 256, h, w).
    """
    star, index = relevance(q, k, None if dense else chunk)
    q_hw, r_hw = tuple(q.shape[-2:]), tuple(k.shape[-2:])
    T = tuple(transfer(v, index, q_hw, r_hw, lvl, True if dense else None, norm) for v, lvl in zip(values, (1, 2, 3)))
    return star.view(q.shape[0], 1, *q_hw), T


# ---------------------------------------------------------------- TTSR


def _up(x, f):
    return F.interpolate(x, scale_factor=f, mode="bicubic", align_corners=False)


class _CSFI2(nn.Module):
    """Cross-scale feature integration of x1 and x2 features (official ``CSFI2``, same concatenation order)."""

    def __init__(self, nf):
        super().__init__()
        self.down = _conv(nf, nf, 3, 2)
        self.up = _conv(nf, nf, 1)
        self.merge1, self.merge2 = _conv(2 * nf, nf), _conv(2 * nf, nf)

    def forward(self, x1, x2):
        up = F.relu(self.up(_up(x1, 2)))
        down = F.relu(self.down(x2))
        return F.relu(self.merge1(torch.cat([x1, down], 1))), F.relu(self.merge2(torch.cat([x2, up], 1)))


class _CSFI3(nn.Module):
    """Cross-scale feature integration of x1, x2 and x4 features (official ``CSFI3``, same concatenation order)."""

    def __init__(self, nf):
        super().__init__()
        self.up12, self.up14, self.up24 = _conv(nf, nf, 1), _conv(nf, nf, 1), _conv(nf, nf, 1)
        self.down21, self.down41a, self.down41b, self.down42 = (_conv(nf, nf, 3, 2) for _ in range(4))
        self.merge1, self.merge2, self.merge4 = (_conv(3 * nf, nf) for _ in range(3))

    def forward(self, x1, x2, x4):
        y1 = torch.cat([x1, F.relu(self.down21(x2)), F.relu(self.down41b(F.relu(self.down41a(x4))))], 1)
        y2 = torch.cat([x2, F.relu(self.up12(_up(x1, 2))), F.relu(self.down42(x4))], 1)
        y4 = torch.cat([x4, F.relu(self.up14(_up(x1, 4))), F.relu(self.up24(_up(x2, 2)))], 1)
        return F.relu(self.merge1(y1)), F.relu(self.merge2(y2)), F.relu(self.merge4(y4))


class _MergeTail(nn.Module):
    """Official ``MergeTail``: 1x1 conv + ReLU on the upsampled x1 and x2 branches, merge, two convs."""

    def __init__(self, nf, out_channels):
        super().__init__()
        self.up14, self.up24 = _conv(nf, nf, 1), _conv(nf, nf, 1)
        self.merge = _conv(3 * nf, nf)
        self.tail1, self.tail2 = _conv(nf, nf // 2), _conv(nf // 2, out_channels, 1)

    def forward(self, x1, x2, x4):
        y = torch.cat([x4, F.relu(self.up14(_up(x1, 4))), F.relu(self.up24(_up(x2, 2)))], 1)
        return self.tail2(self.tail1(F.relu(self.merge(y))))


@ARCHS.register
class TTSR(nn.Module):
    """Texture Transformer Network for SR (Yang et al., CVPR 2020), x4, own implementation.

    Parameters
    ----------
    n_feats : int
        Backbone features (64).
    n_res_blocks : (int, int, int, int)
        Residual blocks in the shallow extractor and the x1, x2, x4 stages ((16, 16, 8, 4)).
    in_channels : int
        3 (gray repeated, the thesis) or 1.
    vgg19_weights : str, optional
        Local VGG19 state dict to initialise the LTE; random init (logged) without.
    chunk : int
        Queries per relevance block, bounding memory (see :func:`relevance`).
    global_residual : bool
        Add ``lr_sr`` to the output.
    texture_norm : {"official", "overlap"}
        Border normalisation of the transferred textures ``T`` (see :func:`transfer`):
        ``official`` (fold / 9, the official TTSR) or ``overlap`` (fold / overlap count).
        Legacy configs lack the key and were trained with ``overlap``;
        :func:`sr.config.stored_config` restores it for their checkpoints.

    Forward: ``lr`` (B, 1, h, w), ``lr_sr`` (B, 1, 4h, 4w), ``ref``/``ref_sr`` (B, 1, Hr, Wr),
    all in [0, 1], sizes multiples of 4 for the reference.  Returns ``{"sr": (B, 1, 4h, 4w),
    "S": (B, 1, h, w), "T": (T1, T2, T3)}``.
    """

    scale = 4
    uses_ref = True

    def __init__(
        self,
        n_feats: int = 64,
        n_res_blocks=(16, 16, 8, 4),
        in_channels: int = 3,
        vgg19_weights: str | None = None,
        chunk: int = 1024,
        global_residual: bool = False,
        texture_norm: str = "official",
    ):
        super().__init__()
        _check_norm(texture_norm)
        self.texture_norm = texture_norm
        nf, (n0, n1, n2, n3) = int(n_feats), (int(n) for n in n_res_blocks)
        self.in_channels, self.chunk, self.global_residual = int(in_channels), int(chunk), bool(global_residual)
        self.lte = LTE(self.in_channels, vgg19_weights)
        c1, c2, c3 = LTE.channels
        self.head = nn.Sequential(_conv(self.in_channels, nf), nn.ReLU(inplace=True))
        self.sfe = _res_stack(nf, n0)
        self.fuse11 = _conv(nf + c3, nf)
        self.rb11 = _res_stack(nf, n1)
        self.up12 = _upsampler(nf, 2)
        self.fuse22 = _conv(nf + c2, nf)
        self.csfi2 = _CSFI2(nf)
        self.rb21, self.rb22 = _res_stack(nf, n2), _res_stack(nf, n2)
        self.up23 = _upsampler(nf, 2)
        self.fuse33 = _conv(nf + c1, nf)
        self.csfi3 = _CSFI3(nf)
        self.rb31, self.rb32, self.rb33 = _res_stack(nf, n3), _res_stack(nf, n3), _res_stack(nf, n3)
        self.tail = _MergeTail(nf, self.in_channels)

    def forward(self, lr, lr_sr=None, ref=None, ref_sr=None):
        _check_lr(lr, 4, lr_sr)
        if ref is None or ref_sr is None:
            raise ValueError("TTSR needs ref and ref_sr")
        if ref.shape != ref_sr.shape or ref.shape[-1] % 4 or ref.shape[-2] % 4:
            raise ValueError(
                f"ref and ref_sr must match with sides multiples of 4, got {tuple(ref.shape)} vs {tuple(ref_sr.shape)}"
            )
        lr_sr = _upsampled(lr, lr_sr, 4)
        _, _, q = self.lte(lr_sr)
        _, _, k = self.lte(ref_sr)
        S, (T1, T2, T3) = search_transfer(q, k, self.lte(ref), self.chunk, norm=self.texture_norm)
        x = self.head(_to_net(lr, self.in_channels))
        x = x + self.sfe(x)
        x1 = x + self.fuse11(torch.cat([x, T3], 1)) * S
        x1 = x1 + self.rb11(x1)
        x2 = self.up12(x1)
        x2 = x2 + self.fuse22(torch.cat([x2, T2], 1)) * _up(S, 2)
        # official MainNet: the residual stacks run on the CSFI output, the skips come from before it
        a1, a2 = self.csfi2(x1, x2)
        x1, x2 = x1 + self.rb21(a1), x2 + self.rb22(a2)
        x4 = self.up23(x2)
        x4 = x4 + self.fuse33(torch.cat([x4, T1], 1)) * _up(S, 4)
        a1, a2, a4 = self.csfi3(x1, x2, x4)
        x1, x2, x4 = x1 + self.rb31(a1), x2 + self.rb32(a2), x4 + self.rb33(a4)
        y = self.tail(x1, x2, x4)
        if self.global_residual:
            y = y + _to_net(lr_sr, self.in_channels)
        y = y.clamp(-1.0, 1.0)  # official MergeTail's clamp (after the residual, when there is one)
        return {"sr": _from_net(y), "S": S, "T": (T1, T2, T3)}


# ---------------------------------------------------------------- dual model (DMK)


@ARCHS.register
class DualModel(nn.Module):
    """Dual (closed-loop) model of TTSR-DMK: SR (B, C, H, W) -> LR estimate (B, C, H/s, W/s).

    ``log2(scale)`` downsampling blocks, each Conv2d stride 2 + LeakyReLU then
    Conv2d stride 1 + LeakyReLU (two blocks for x4).  Works in ``[0, 1]``.
    """

    def __init__(self, in_channels: int = 1, n_feats: int = 64, scale: int = 4):
        super().__init__()
        n = int(round(math.log2(scale)))
        if 2**n != scale:
            raise ValueError(f"scale must be a power of 2, got {scale}")
        layers = [_conv(in_channels, n_feats), nn.LeakyReLU(0.2, inplace=True)]
        for _ in range(n):
            layers += [
                _conv(n_feats, n_feats, 3, 2),
                nn.LeakyReLU(0.2, inplace=True),
                _conv(n_feats, n_feats),
                nn.LeakyReLU(0.2, inplace=True),
            ]
        layers.append(_conv(n_feats, in_channels))
        self.body = nn.Sequential(*layers)

    def forward(self, sr):
        return self.body(sr)


# ---------------------------------------------------------------- RCAN


class _RCAB(nn.Module):
    def __init__(self, nf, reduction):
        super().__init__()
        self.body = nn.Sequential(_conv(nf, nf), nn.ReLU(inplace=True), _conv(nf, nf))
        self.ca = nn.Sequential(
            nn.AdaptiveAvgPool2d(1),
            nn.Conv2d(nf, max(1, nf // reduction), 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(max(1, nf // reduction), nf, 1),
            nn.Sigmoid(),
        )

    def forward(self, x):
        r = self.body(x)
        return x + r * self.ca(r)


class _ResidualGroup(nn.Module):
    def __init__(self, nf, n, reduction):
        super().__init__()
        self.body = nn.Sequential(*[_RCAB(nf, reduction) for _ in range(n)], _conv(nf, nf))

    def forward(self, x):
        return x + self.body(x)


@ARCHS.register
class RCAN(nn.Module):
    """Residual channel attention network (Zhang et al. 2018), SISR x``scale``.

    Forward ``lr`` (B, 1, h, w) -> ``{"sr": (B, 1, s*h, s*w)}``; the reference is ignored.
    """

    uses_ref = False

    def __init__(
        self,
        n_feats: int = 64,
        n_resgroups: int = 10,
        n_resblocks: int = 20,
        reduction: int = 16,
        in_channels: int = 3,
        scale: int = 4,
        global_residual: bool = False,
    ):
        super().__init__()
        self.scale, self.in_channels, self.global_residual = int(scale), int(in_channels), bool(global_residual)
        self.head = _conv(self.in_channels, n_feats)
        self.body = nn.Sequential(
            *[_ResidualGroup(n_feats, n_resblocks, reduction) for _ in range(n_resgroups)], _conv(n_feats, n_feats)
        )
        self.up = _upsampler(n_feats, self.scale)
        self.tail = _conv(n_feats, self.in_channels)

    def forward(self, lr, lr_sr=None, ref=None, ref_sr=None):
        _check_lr(lr, self.scale, lr_sr)
        x = self.head(_to_net(lr, self.in_channels))
        y = self.tail(self.up(x + self.body(x)))
        if self.global_residual:
            y = y + _to_net(_upsampled(lr, lr_sr, self.scale), self.in_channels)
        return {"sr": _from_net(y)}


# ---------------------------------------------------------------- ESRGAN generator


class _DenseBlock(nn.Module):
    def __init__(self, nf, gc):
        super().__init__()
        self.convs = nn.ModuleList([_conv(nf + i * gc, gc if i < 4 else nf) for i in range(5)])

    def forward(self, x):
        feats = [x]
        for i, c in enumerate(self.convs):
            y = c(torch.cat(feats, 1))
            if i < 4:
                feats.append(F.leaky_relu(y, 0.2))
        return x + 0.2 * y


class _RRDB(nn.Module):
    def __init__(self, nf, gc):
        super().__init__()
        self.blocks = nn.Sequential(_DenseBlock(nf, gc), _DenseBlock(nf, gc), _DenseBlock(nf, gc))

    def forward(self, x):
        return x + 0.2 * self.blocks(x)


@ARCHS.register
class RRDBNet(nn.Module):
    """ESRGAN generator (Wang et al. 2018): residual-in-residual dense blocks, nearest x2 upsampling.

    Forward ``lr`` (B, 1, h, w) -> ``{"sr": (B, 1, 4h, 4w)}``.
    """

    uses_ref = False
    scale = 4

    def __init__(
        self,
        n_feats: int = 64,
        n_blocks: int = 23,
        growth: int = 32,
        in_channels: int = 3,
        global_residual: bool = False,
    ):
        super().__init__()
        self.in_channels, self.global_residual = int(in_channels), bool(global_residual)
        nf = int(n_feats)
        self.first = _conv(self.in_channels, nf)
        self.body = nn.Sequential(*[_RRDB(nf, growth) for _ in range(n_blocks)])
        self.body_conv = _conv(nf, nf)
        self.up1, self.up2, self.hr = _conv(nf, nf), _conv(nf, nf), _conv(nf, nf)
        self.last = _conv(nf, self.in_channels)

    def forward(self, lr, lr_sr=None, ref=None, ref_sr=None):
        _check_lr(lr, 4, lr_sr)
        f = self.first(_to_net(lr, self.in_channels))
        f = f + self.body_conv(self.body(f))
        f = F.leaky_relu(self.up1(F.interpolate(f, scale_factor=2, mode="nearest")), 0.2)
        f = F.leaky_relu(self.up2(F.interpolate(f, scale_factor=2, mode="nearest")), 0.2)
        y = self.last(F.leaky_relu(self.hr(f), 0.2))
        if self.global_residual:
            y = y + _to_net(_upsampled(lr, lr_sr, 4), self.in_channels)
        return {"sr": _from_net(y)}


@ARCHS.register
class Bicubic(nn.Module):
    """The floor: ``lr_sr`` when given (the dataset's PIL bicubic), else torch bicubic x``scale``."""

    uses_ref = False

    def __init__(self, scale: int = 4):
        super().__init__()
        self.scale = int(scale)

    def forward(self, lr, lr_sr=None, ref=None, ref_sr=None):
        _check_lr(lr, self.scale, lr_sr)
        return {"sr": _upsampled(lr, lr_sr, self.scale)}


# ---------------------------------------------------------------- discriminator

#: Critic heads: the official TTSR's flatten + Linear(512*(s/32)^2, 1024), or the legacy average pool.
CRITIC_HEADS = ("flatten", "avgpool")


def _stage_side(side: int, n_stages: int) -> int:
    """Side after ``n_stages`` stride-2 3x3 convs with padding 1: ``ceil(side / 2)`` each (``side / 32`` for 5 at multiples of 32)."""
    for _ in range(n_stages):
        side = (side - 1) // 2 + 1
    return side


@ARCHS.register
class Discriminator(nn.Module):
    """WGAN-GP critic: strided conv stages + LeakyReLU, then a head; no normalisation.

    The body is the official TTSR discriminator's (``model/discriminator.py``): ``n_stages``
    stages of conv 3x3 + LeakyReLU(0.2) and stride-2 conv 3x3 + LeakyReLU(0.2), with
    ``min(n_feats * 2**i, 512)`` channels (32, 64, 128, 256, 512 at the defaults).

    Parameters
    ----------
    in_channels : int
        1 (gray SR images; the official critic takes RGB).
    n_feats, n_stages : int
        Width of the first stage (32) and number of stages (5).
    head : {"flatten", "avgpool"}
        ``"flatten"`` (default, the official head): the (B, C, s', s') features flattened into
        ``Linear(C * s'^2, 1024)`` + LeakyReLU(0.2) + ``Linear(1024, 1)``, where ``s'`` is
        ``input_size`` after the stride-2 stages (``s / 32`` for 5 stages when ``s`` is a
        multiple of 32: 12800 inputs at the official 160, 2048 = 512 * 2 * 2 at 48); the critic then
        takes only ``input_size`` x ``input_size`` images.  ``"avgpool"``: this project's legacy
        head, global average pool + ``Linear(C, 256)`` + LeakyReLU + ``Linear(256, 1)``,
        any input size; needed to load critics saved with it.
    input_size : int
        Side of the (square) critic input for the flatten head: the training crop
        (:func:`sr.config.validate` fills it from ``data.crop`` when not given; official 160).

    Input (B, in_channels, H, W) in [-1, 1] (:class:`sr.losses.AdversarialLoss` maps to it),
    H = W = ``input_size`` (flatten) or any H, W >= 32 (avgpool); output (B,) critic scores.
    """

    def __init__(
        self, in_channels: int = 1, n_feats: int = 32, n_stages: int = 5, head: str = "flatten", input_size: int = 160
    ):
        super().__init__()
        if head not in CRITIC_HEADS:
            raise ValueError(f"discriminator head must be flatten (official TTSR) or avgpool (legacy), got {head!r}")
        if isinstance(input_size, bool) or not isinstance(input_size, int) or input_size < 1:
            raise ValueError(
                f"discriminator input_size must be a positive integer (the training crop side), got {input_size!r}"
            )
        self.head, self.input_size = head, int(input_size)
        layers, c = [], in_channels
        for i in range(n_stages):
            o = min(n_feats * 2**i, 512)
            layers += [_conv(c, o), nn.LeakyReLU(0.2, inplace=True), _conv(o, o, 3, 2), nn.LeakyReLU(0.2, inplace=True)]
            c = o
        self.body = nn.Sequential(*layers)
        if head == "flatten":
            n_in = c * _stage_side(self.input_size, n_stages) ** 2
            self.fc = nn.Sequential(nn.Linear(n_in, 1024), nn.LeakyReLU(0.2, inplace=True), nn.Linear(1024, 1))
        else:
            self.fc = nn.Sequential(nn.Linear(c, 256), nn.LeakyReLU(0.2, inplace=True), nn.Linear(256, 1))

    def forward(self, x):
        if self.head == "avgpool":
            return self.fc(self.body(x).mean(dim=(2, 3))).squeeze(1)
        if tuple(x.shape[-2:]) != (self.input_size, self.input_size):
            raise ValueError(
                f"the critic's flatten head takes {self.input_size}x{self.input_size} images "
                f"(discriminator.input_size), got {tuple(x.shape[-2:])}: set discriminator.input_size "
                "to the training crop side"
            )
        return self.fc(self.body(x).flatten(1)).squeeze(1)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As :meth:`torch.nn.Module.load_state_dict`; a critic of the other head is refused in one line."""
        w = state_dict.get("fc.0.weight")
        if w is not None and tuple(w.shape) != tuple(self.fc[0].weight.shape):
            pooled = tuple(w.shape) == (256, self.body[-2].out_channels)  # the avgpool head's first layer
            saved = "avgpool" if pooled else "flatten"
            fix = "" if pooled else f" and discriminator.input_size to its crop ({w.shape[1]} flattened features)"
            raise ValueError(
                f"the saved critic has the {saved} head (fc.0 {tuple(w.shape)}) but this critic has the "
                f"{self.head} head (fc.0 {tuple(self.fc[0].weight.shape)}): set discriminator.head={saved}{fix} "
                "to load it (legacy critics have the avgpool head)"
            )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

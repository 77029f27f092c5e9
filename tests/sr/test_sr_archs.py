"""Networks: x4 shapes, relevance search (dense, chunked, brute-force NumPy), transfer, dual model, VGG19 loading."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from synxray.sr.archs import (
    ARCHS,
    LTE,
    VGG19,
    DualModel,
    _vgg19_features,
    build_network,
    relevance,
    search_transfer,
    transfer,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


TINY = {
    "TTSR": {"n_feats": 8, "n_res_blocks": [1, 1, 1, 1]},
    "RCAN": {"n_feats": 8, "n_resgroups": 1, "n_resblocks": 1, "reduction": 4},
    "RRDBNet": {"n_feats": 8, "n_blocks": 1, "growth": 4},
    "Bicubic": {},
}


def test_every_generator_is_covered():
    assert set(ARCHS.names()) - {"Discriminator", "DualModel"} == set(TINY)


@pytest.mark.parametrize("in_channels", [1, 3])
@pytest.mark.parametrize("name", sorted(TINY))
def test_x4_output_shape(name, in_channels):
    opt = {"type": name, **TINY[name]}
    if name != "Bicubic":
        opt["in_channels"] = in_channels
    net = build_network(opt)
    g = torch.Generator().manual_seed(0)
    lr = torch.rand(2, 1, 6, 9, generator=g)
    lr_sr = F.interpolate(lr, scale_factor=4, mode="bicubic").clamp(0, 1)
    ref = torch.rand(2, 1, 28, 20, generator=g)  # reference of another size
    out = net(lr, lr_sr, ref, ref)
    assert out["sr"].shape == (2, 1, 24, 36)
    assert torch.isfinite(out["sr"]).all()
    if name == "TTSR":
        assert out["S"].shape == (2, 1, 6, 9)
        assert [t.shape[1:] for t in out["T"]] == [(64, 24, 36), (128, 12, 18), (256, 6, 9)]


def test_bicubic_floor_returns_lr_sr():
    lr = torch.rand(1, 1, 5, 5)
    lr_sr = torch.rand(1, 1, 20, 20)
    assert torch.equal(build_network({"type": "Bicubic"})(lr, lr_sr)["sr"], lr_sr)


def test_global_residual_starts_near_bicubic():
    torch.manual_seed(0)
    net = build_network({"type": "RCAN", **TINY["RCAN"], "global_residual": True})
    for p in net.tail.parameters():
        torch.nn.init.zeros_(p)
    lr = torch.rand(1, 1, 6, 6)
    lr_sr = torch.rand(1, 1, 24, 24)
    torch.testing.assert_close(net(lr, lr_sr)["sr"], lr_sr, atol=1e-6, rtol=0)


def _numpy_relevance(q, k):
    """Brute force: 3x3 zero-padded patches, L2-normalised, all inner products, argmax."""

    def patches(x):
        c, h, w = x.shape
        xp = np.pad(x, ((0, 0), (1, 1), (1, 1)))
        p = np.stack([xp[:, i : i + 3, j : j + 3].reshape(-1) for i in range(h) for j in range(w)])
        return p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-12)

    out_s, out_i = [], []
    for b in range(q.shape[0]):
        r = patches(k[b]) @ patches(q[b]).T  # (Lr, L)
        out_s.append(r.max(0))
        out_i.append(r.argmax(0))
    return np.stack(out_s), np.stack(out_i)


def test_relevance_matches_numpy_brute_force():
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(2, 5, 6, 7, generator=g), torch.randn(2, 5, 4, 5, generator=g)
    s, i = relevance(q.double(), k.double())
    s_np, i_np = _numpy_relevance(q.double().numpy(), k.double().numpy())
    np.testing.assert_allclose(s.numpy(), s_np, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(i.numpy(), i_np)


@pytest.mark.parametrize("chunk", [1, 7, 16, 1000])
def test_chunked_relevance_equals_dense(chunk):
    g = torch.Generator().manual_seed(2)
    q, k = torch.randn(2, 16, 8, 6, generator=g), torch.randn(2, 16, 5, 7, generator=g)
    s_d, i_d = relevance(q, k, None)
    s_c, i_c = relevance(q, k, chunk)
    assert torch.equal(i_c, i_d)
    torch.testing.assert_close(s_c, s_d, rtol=0, atol=1e-6)


@pytest.mark.parametrize("level", [1, 2, 3])
def test_offset_transfer_equals_unfold_fold(level):
    f = {3: 1, 2: 2, 1: 4}[level]
    g = torch.Generator().manual_seed(3)
    q_hw, r_hw = (5, 6), (4, 3)
    v = torch.randn(2, 3, r_hw[0] * f, r_hw[1] * f, generator=g, dtype=torch.float64)
    idx = torch.randint(0, r_hw[0] * r_hw[1], (2, q_hw[0] * q_hw[1]), generator=g)
    a = transfer(v, idx, q_hw, r_hw, level, dense=True)
    b = transfer(v, idx, q_hw, r_hw, level, dense=False)
    assert a.shape == (2, 3, q_hw[0] * f, q_hw[1] * f)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_search_transfer_chunked_equals_dense_form():
    g = torch.Generator().manual_seed(4)
    q, k = torch.randn(1, 256, 6, 5, generator=g), torch.randn(1, 256, 4, 4, generator=g)
    vals = (
        torch.randn(1, 64, 16, 16, generator=g),
        torch.randn(1, 128, 8, 8, generator=g),
        torch.randn(1, 256, 4, 4, generator=g),
    )
    S_d, T_d = search_transfer(q, k, vals, dense=True)
    with torch.no_grad():  # the offset form is what large no-grad inference uses
        S_c, T_c = search_transfer(q, k, vals, chunk=4)
    torch.testing.assert_close(S_c, S_d, rtol=0, atol=1e-6)
    for a, b in zip(T_c, T_d):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def test_self_search_finds_itself():
    """Q = K = V: every query's best match is its own position and T3 reproduces V."""
    g = torch.Generator().manual_seed(5)
    x = torch.randn(1, 8, 5, 6, generator=g, dtype=torch.float64)
    s, i = relevance(x, x, chunk=3)
    assert torch.equal(i[0], torch.arange(30))
    torch.testing.assert_close(s, torch.ones_like(s))
    torch.testing.assert_close(transfer(x, i, (5, 6), (5, 6), 3, norm="overlap"), x)  # the plain average
    # official fold / 9: equal in the interior (9 overlapping patches), damped within a patch of the border
    torch.testing.assert_close(transfer(x, i, (5, 6), (5, 6), 3)[..., 1:-1, 1:-1], x[..., 1:-1, 1:-1])


def test_ttsr_forward_identical_dense_and_chunked():
    torch.manual_seed(0)
    a = build_network({"type": "TTSR", **TINY["TTSR"], "chunk": 1000})
    b = build_network({"type": "TTSR", **TINY["TTSR"], "chunk": 5})
    b.load_state_dict(a.state_dict())
    lr, ref = torch.rand(1, 1, 6, 7), torch.rand(1, 1, 24, 16)
    with torch.no_grad():
        torch.testing.assert_close(b(lr, None, ref, ref)["sr"], a(lr, None, ref, ref)["sr"], rtol=0, atol=1e-6)


def test_dual_model_maps_hr_size_to_lr_size():
    d = DualModel(in_channels=1, n_feats=8, scale=4)
    assert d(torch.rand(3, 1, 64, 48)).shape == (3, 1, 16, 12)
    strided = [m for m in d.modules() if isinstance(m, torch.nn.Conv2d) and m.stride == (2, 2)]
    assert len(strided) == 2  # two downsampling blocks for x4
    assert DualModel(1, 8, scale=2)(torch.rand(1, 1, 16, 16)).shape == (1, 1, 8, 8)
    with pytest.raises(ValueError, match="power of 2"):
        DualModel(1, 8, scale=3)


def test_vgg19_weights_file_loads(tmp_path, caplog):
    torch.manual_seed(0)
    src = _vgg19_features("relu3_1")
    path = tmp_path / "vgg19.pth"
    torch.save({f"features.{k}": v for k, v in src.state_dict().items()}, path)
    lte = LTE(3, str(path))
    torch.testing.assert_close(lte.slice3[-2].weight, src[10].weight, rtol=0, atol=0)
    gray = LTE(1, str(path))  # 1-channel input: RGB filters summed
    torch.testing.assert_close(gray.slice1[0].weight, src[0].weight.sum(1, keepdim=True))
    with caplog.at_level("WARNING", logger="sr"):
        VGG19("relu2_1", None)
    assert "RANDOM initialisation" in caplog.text


def test_bad_inputs_raise():
    net = build_network({"type": "TTSR", **TINY["TTSR"]})
    with pytest.raises(ValueError, match="needs ref"):
        net(torch.rand(1, 1, 4, 4))
    with pytest.raises(ValueError, match="gray"):
        net(torch.rand(1, 3, 4, 4), None, torch.rand(1, 1, 8, 8), torch.rand(1, 1, 8, 8))
    with pytest.raises(ValueError, match="unknown network type"):
        build_network({"type": "SRCNN"})

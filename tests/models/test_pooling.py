"""Tests for the mask-pooling strategies (P_t, G_t) -> pooled -> r_t."""

from __future__ import annotations

import re

import pytest
import torch

from affordvla.config.schema import HardPoolingConfig, PoolingConfig, SoftPoolingConfig, TopKPoolingConfig
from affordvla.models.pooling import (
    POOLING,
    AffordanceEmbedder,
    DenseSoftPooling,
    HardRegionPooling,
    MaskPooling,
    PoolingOutput,
    TopKStraightThroughPooling,
    build_pooling,
)


def _analytic_topk_st_grad(logits: torch.Tensor, features: torch.Tensor, w: torch.Tensor, tau: float) -> torch.Tensor:
    """dL/dG for L = <w, (q @ P) / k>, q = k softmax(G / tau), by the closed form
    (1/tau) s_j (u_j - sum_i s_i u_i), s = softmax(G / tau), u_i = <w, P_i>."""
    s = torch.softmax(logits / tau, dim=-1)  # [B, N]
    u = torch.einsum("bnc,bc->bn", features, w)  # [B, N]
    return (1.0 / tau) * s * (u - (s * u).sum(dim=-1, keepdim=True))


def _topk_mean_reference(features: torch.Tensor, logits: torch.Tensor, k: int) -> torch.Tensor:
    """Mean of features at the k largest logits via argsort + python indexing."""
    order = torch.argsort(logits, dim=-1, descending=True)[:, :k]
    return torch.stack([features[b, order[b]].mean(dim=0) for b in range(features.shape[0])])


# 1. top-k straight-through gradient == analytic softmax-surrogate gradient
@pytest.mark.parametrize("tau", [1.0, 0.5])
def test_topk_st_gradient_matches_analytic(tau: float) -> None:
    g = torch.Generator().manual_seed(0)
    b, n, c, k = 3, 20, 7, 5
    features = torch.randn(b, n, c, generator=g, dtype=torch.float64, requires_grad=True)
    logits = torch.randn(b, n, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(b, c, generator=g, dtype=torch.float64)
    pool = TopKStraightThroughPooling(PoolingConfig(k=k, tau=tau)).train()
    out = pool(features, logits)
    (out.pooled * w).sum().backward()
    expected = _analytic_topk_st_grad(logits.detach(), features.detach(), w, tau)
    assert logits.grad is not None
    assert torch.allclose(logits.grad, expected, atol=1e-12, rtol=1e-10)
    # features receive the hard top-k (straight-through forward) gradient w / k at the selected patches
    m_hard = torch.zeros(b, n, dtype=torch.float64).scatter_(-1, logits.detach().topk(k, -1).indices, 1.0)
    assert torch.allclose(features.grad, m_hard.unsqueeze(-1) * w.unsqueeze(1) / k, atol=1e-12)


# 2. top-k forward == mean of the k highest-logit features (train and eval); eval has no graph
@pytest.mark.parametrize("train", [True, False])
def test_topk_forward_is_hard_topk_mean(train: bool) -> None:
    g = torch.Generator().manual_seed(1)
    b, n, c, k = 4, 16, 6, 3
    features = torch.randn(b, n, c, generator=g)
    logits = torch.randn(b, n, generator=g, requires_grad=True)
    pool = TopKStraightThroughPooling(PoolingConfig(k=k)).train(train)
    out = pool(features, logits)
    assert isinstance(out, PoolingOutput)
    ref = _topk_mean_reference(features, logits.detach(), k)
    assert torch.allclose(out.pooled, ref, atol=1e-6)
    assert torch.allclose(out.weights.sum(-1), torch.ones(b))
    assert not out.weights.requires_grad
    assert not out.empty.any()
    if train:
        assert out.pooled.grad_fn is not None
    else:
        assert out.pooled.grad_fn is None  # pure hard top-k: no path to the logits


# 3. hard pooling: no gradient to logits, gradient to features
def test_hard_pooling_blocks_logit_gradient() -> None:
    g = torch.Generator().manual_seed(2)
    b, n, c = 2, 12, 5
    features = torch.randn(b, n, c, generator=g, requires_grad=True)
    logits = torch.randn(b, n, generator=g, requires_grad=True)
    pool = HardRegionPooling(PoolingConfig(name="hard", threshold=0.5))
    assert pool.differentiable is False
    out = pool(features, logits)
    out.pooled.sum().backward()
    assert logits.grad is None or torch.all(logits.grad == 0)
    sel = logits.detach() > 0
    expected = sel.float() / sel.float().sum(-1, keepdim=True)
    assert torch.allclose(features.grad, expected.unsqueeze(-1).expand(-1, -1, c))
    assert features.grad.abs().sum() > 0
    ref = torch.stack([features.detach()[i][sel[i]].mean(0) for i in range(b)])
    assert torch.allclose(out.pooled, ref, atol=1e-6)


# 4. soft pooling: nonzero logit gradient; weights sum to 1
@pytest.mark.parametrize("normalization", ["sigmoid", "softmax"])
def test_soft_pooling_differentiable(normalization: str) -> None:
    g = torch.Generator().manual_seed(3)
    b, n, c = 2, 10, 4
    features = torch.randn(b, n, c, generator=g, requires_grad=True)
    logits = torch.randn(b, n, generator=g, requires_grad=True)
    pool = DenseSoftPooling(PoolingConfig(name="soft", normalization=normalization, tau=0.7))
    assert pool.differentiable is True
    out = pool(features, logits)
    assert torch.allclose(out.weights.sum(-1), torch.ones(b), atol=1e-6)
    if normalization == "sigmoid":
        s = torch.sigmoid(logits.detach())
        assert torch.allclose(out.weights, s / s.sum(-1, keepdim=True), atol=1e-6)
    else:
        assert torch.allclose(out.weights, torch.softmax(logits.detach() / 0.7, -1), atol=1e-6)
    assert torch.allclose(out.pooled, torch.einsum("bn,bnc->bc", out.weights, features.detach()), atol=1e-6)
    (out.pooled * torch.randn(b, c, generator=g)).sum().backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    # very negative logits never produce NaN
    out = pool(features.detach(), torch.full((b, n), -1e4))
    assert torch.isfinite(out.pooled).all() and torch.allclose(out.weights.sum(-1), torch.ones(b))


def test_soft_unknown_normalization() -> None:
    with pytest.raises(ValueError, match="pooling.normalization='relu'.*sigmoid, softmax"):
        build_pooling(PoolingConfig(name="soft", normalization="relu"))


# 5. empty selections: uniform mean fallback, empty flag, no NaN, finite gradient
def test_empty_selection_falls_back_to_uniform_mean() -> None:
    g = torch.Generator().manual_seed(4)
    b, n, c = 2, 9, 3
    for make in ("hard", "mask"):
        features = torch.randn(b, n, c, generator=g, requires_grad=True)
        if make == "hard":
            out = HardRegionPooling(PoolingConfig(name="hard"))(features, torch.full((b, n), -1e4, requires_grad=True))
        else:
            out = TopKStraightThroughPooling(PoolingConfig(k=2)).pool_mask(features, torch.zeros(b, n))
        assert out.empty.dtype == torch.bool and out.empty.all()
        assert not torch.isnan(out.pooled).any()
        assert torch.allclose(out.pooled, features.detach().mean(1), atol=1e-6)
        assert torch.allclose(out.weights, torch.full((b, n), 1.0 / n))
        out.pooled.sum().backward()
        assert torch.isfinite(features.grad).all()
        assert torch.allclose(features.grad, torch.full_like(features, 1.0 / n))


def test_empty_flag_is_per_row() -> None:
    features = torch.randn(2, 4, 3)
    mask = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    out = HardRegionPooling(PoolingConfig(name="hard")).pool_mask(features, mask)
    assert out.empty.tolist() == [True, False]
    assert torch.allclose(out.pooled[1], features[1, 0])


# 6. pool_mask: region mean over mask >= 0.5, no gradient to the mask
@pytest.mark.parametrize("name", ["hard", "soft", "topk_st"])
def test_pool_mask_region_mean(name: str) -> None:
    g = torch.Generator().manual_seed(5)
    b, n, c = 3, 15, 4
    features = torch.randn(b, n, c, generator=g, requires_grad=True)
    mask = torch.rand(b, n, generator=g)
    mask[:, 0] = 0.5  # boundary value is inside the region
    mask[:, 1] = 0.4999
    mask.requires_grad_(True)
    out = build_pooling(PoolingConfig(name=name)).pool_mask(features, mask)
    sel = mask.detach() >= 0.5
    ref = torch.stack([features.detach()[i][sel[i]].mean(0) for i in range(b)])
    assert torch.allclose(out.pooled, ref, atol=1e-6)
    assert not out.empty.any()
    out.pooled.sum().backward()
    assert mask.grad is None
    assert features.grad is not None


def test_pool_mask_accepts_grid_shape() -> None:
    features = torch.randn(2, 12, 4)
    mask = torch.rand(2, 3, 4)
    flat = HardRegionPooling(PoolingConfig(name="hard")).pool_mask(features, mask.flatten(1))
    grid = HardRegionPooling(PoolingConfig(name="hard")).pool_mask(features, mask)
    assert torch.equal(flat.pooled, grid.pooled)
    with pytest.raises(ValueError, match="mask"):
        HardRegionPooling(PoolingConfig(name="hard")).pool_mask(features, torch.rand(2, 11))


# 7. errors, registry, bf16 surrogate precision
def test_topk_k_larger_than_n_raises() -> None:
    pool = TopKStraightThroughPooling(PoolingConfig(k=10))
    with pytest.raises(ValueError, match=r"k=10.*N=6"):
        pool(torch.randn(1, 6, 3), torch.randn(1, 6))


def test_registry_and_build() -> None:
    assert {"hard", "soft", "topk_st"} <= set(POOLING.names())
    with pytest.raises(KeyError) as info:
        build_pooling(PoolingConfig(name="nope"))
    for name in ("hard", "soft", "topk_st"):
        assert name in str(info.value)
    pool = build_pooling(PoolingConfig(name="topk_st", k=4, tau=0.5, threshold=0.3))  # each reads its own keys
    assert isinstance(pool, TopKStraightThroughPooling) and isinstance(pool, MaskPooling)
    assert pool.config == TopKPoolingConfig(k=4, tau=0.5)  # its own class: no threshold
    soft = build_pooling(PoolingConfig(name="soft", normalization="softmax"))
    assert isinstance(soft, DenseSoftPooling) and soft.config == SoftPoolingConfig(normalization="softmax")
    hard = build_pooling(PoolingConfig(name="hard", threshold=0.7))
    assert isinstance(hard, HardRegionPooling) and hard.config == HardPoolingConfig(threshold=0.7)
    # a strategy is built from its own config class as well; its keys are checked there
    assert HardRegionPooling(HardPoolingConfig(threshold=0.2)).config.threshold == 0.2
    with pytest.raises(ValueError, match=re.escape("pooling.threshold=1.5")):
        HardPoolingConfig(threshold=1.5).check("pooling")
    # the section is checked once, naming the key (affordvla.config.checks.check_pooling)
    for bad, needle in ((dict(name="hard", threshold=1.5), "pooling.threshold=1.5"), (dict(k=0), "pooling.k=0"),
                        (dict(tau=0.0), "pooling.tau=0.0"), (dict(name="soft", tau=-1.0), "pooling.tau=-1.0"), (dict(position_frequencies=-1), "pooling.position_frequencies=-1")):
        with pytest.raises(ValueError, match=re.escape(needle)):
            build_pooling(PoolingConfig(**bad))


def test_topk_bf16_logits_fp32_accurate_surrogate() -> None:
    g = torch.Generator().manual_seed(6)
    b, n, c, k, tau = 2, 64, 16, 8, 0.5
    features = torch.randn(b, n, c, generator=g)
    logits_bf16 = (3 * torch.randn(b, n, generator=g)).to(torch.bfloat16).requires_grad_(True)
    w = torch.randn(b, c, generator=g)
    pool = TopKStraightThroughPooling(PoolingConfig(k=k, tau=tau)).train()
    out = pool(features, logits_bf16)
    assert out.pooled.dtype == torch.float32
    (out.pooled * w).sum().backward()
    assert logits_bf16.grad.dtype == torch.bfloat16
    # fp32 reference on the same (bf16-representable) logit values
    logits_fp32 = logits_bf16.detach().float().requires_grad_(True)
    (pool(features, logits_fp32).pooled * w).sum().backward()
    expected = _analytic_topk_st_grad(logits_fp32.detach(), features, w, tau)
    assert torch.allclose(logits_fp32.grad, expected, atol=1e-5)
    # only the final bf16 cast of the gradient may differ: within bf16 rounding of the fp32 grad
    assert torch.allclose(logits_bf16.grad.float(), expected, rtol=1e-2, atol=1e-3 * expected.abs().max())


def test_affordance_embedder() -> None:
    torch.manual_seed(7)
    b, n, vis, llm = 2, 16, 8, 12
    emb = AffordanceEmbedder(PoolingConfig(k=4), vis_dim=vis, llm_dim=llm)
    features = torch.randn(b, n, vis)
    logits = torch.randn(b, 4, 4, requires_grad=True)  # [B, gh, gw] is accepted
    r, out = emb.from_logits(features, logits)
    assert r.shape == (b, llm) and out.pooled.shape == (b, vis)
    assert torch.allclose(r, emb.w_aff(out.pooled))
    r.sum().backward()
    assert logits.grad is not None and emb.w_aff.weight.grad is not None
    r_mask, out_mask = emb.from_mask(features, (torch.rand(b, n) > 0.5).float())
    assert r_mask.shape == (b, llm) and out_mask.weights.shape == (b, n)



def test_pool_mask_small_object_uses_its_best_covered_patch() -> None:
    """A mask that covers no patch by half selects the best-covered patch(es), not the whole image."""
    features = torch.randn(2, 6, 3)
    mask = torch.tensor([[0.0, 0.3, 0.1, 0.3, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    out = HardRegionPooling(PoolingConfig(name="hard")).pool_mask(features, mask)
    assert torch.allclose(out.pooled[0], features[0, [1, 3]].mean(0))
    assert out.empty.tolist() == [False, True]
    assert torch.allclose(out.pooled[1], features[1].mean(0))


def test_position_features_encode_where_the_selection_lies() -> None:
    """position_frequencies > 0: identical pooled content at different places gives different
    embeddings, equal to W_aff(pooled ++ Fourier(centroid)); 0 is the paper's embedder."""
    torch.manual_seed(0)
    emb = AffordanceEmbedder(PoolingConfig(k=1, position_frequencies=2), vis_dim=4, llm_dim=6, grid=(2, 3))
    assert emb.w_aff.in_features == 4 + 8
    feats = torch.ones(2, 6, 4)  # every patch has the same content
    logits = torch.full((2, 6), -5.0)
    logits[0, 0] = 5.0  # top-left patch
    logits[1, 5] = 5.0  # bottom-right patch
    r, out = emb.from_logits(feats, logits)
    assert not torch.allclose(r[0], r[1])
    centre = torch.tensor([-0.5, -2 / 3])  # row, column of patch (0, 0) on a 2x3 grid, in [-1, 1]
    ang = centre[:, None] * torch.tensor([1.0, 2.0]) * torch.pi
    expected = emb.w_aff(torch.cat([torch.ones(4), torch.cat([ang.sin(), ang.cos()], -1).flatten()]))
    torch.testing.assert_close(r[0], expected)
    plain = AffordanceEmbedder(PoolingConfig(k=1), vis_dim=4, llm_dim=6)
    r0, _ = plain.from_logits(feats, logits)
    torch.testing.assert_close(r0[0], r0[1])  # without them, position is invisible here
    with pytest.raises(ValueError, match="needs the patch grid"):
        AffordanceEmbedder(PoolingConfig(name="hard", position_frequencies=2), vis_dim=4, llm_dim=6)


def test_mask_weighted_position_features_place_the_target_inside_a_patch() -> None:
    """position_weights=mask: the centroid averages the soft mask (sigmoid(G), or the given coverage),
    so two targets inside the same top-1 patch still get different position features, and an
    all-zero mask keeps the selection's centroid."""
    torch.manual_seed(0)
    kw = dict(vis_dim=4, llm_dim=6, grid=(1, 3))
    soft = AffordanceEmbedder(PoolingConfig(k=1, position_frequencies=2, position_weights="mask"), **kw)
    hard = AffordanceEmbedder(PoolingConfig(k=1, position_frequencies=2), **kw)
    hard.load_state_dict(soft.state_dict())
    feats = torch.ones(2, 3, 4)
    # both pick patch 1 (top-1), but the second target spills more onto patch 2
    logits = torch.tensor([[-9.0, 4.0, -9.0], [-9.0, 4.0, 0.0]])
    rs, _ = soft.from_logits(feats, logits)
    rh, _ = hard.from_logits(feats, logits)
    torch.testing.assert_close(rh[0], rh[1])
    assert not torch.allclose(rs[0], rs[1])
    p = torch.sigmoid(logits[1])
    col = (p / p.sum()) @ torch.tensor([-2 / 3, 0.0, 2 / 3])
    ang = torch.stack([torch.zeros(()), col])[:, None] * torch.tensor([1.0, 2.0]) * torch.pi
    want = soft.w_aff(torch.cat([torch.ones(4), torch.cat([ang.sin(), ang.cos()], -1).flatten()]))
    torch.testing.assert_close(rs[1], want)
    # a given coverage mask (GT pooling): its own weighted centroid; all-zero: the fallback's
    mask = torch.tensor([[0.0, 0.75, 0.25], [0.0, 0.0, 0.0]])
    rm, out = soft.from_mask(feats, mask)
    col = torch.tensor([0.75, 0.25]) @ torch.tensor([0.0, 2 / 3])
    ang = torch.stack([torch.zeros(()), col])[:, None] * torch.tensor([1.0, 2.0]) * torch.pi
    torch.testing.assert_close(rm[0], soft.w_aff(torch.cat([torch.ones(4), torch.cat([ang.sin(), ang.cos()], -1).flatten()])))
    assert out.empty.tolist() == [False, True]
    torch.testing.assert_close(rm[1], hard.from_mask(feats, mask)[0][1])
    with pytest.raises(ValueError, match="position_weights"):
        AffordanceEmbedder(PoolingConfig(name="hard", position_frequencies=2, position_weights="centre"), **kw)


def test_pooling_section_is_derived_from_each_strategys_own_config_class() -> None:
    """One config class per strategy (POOLING_CONFIGS, by name, the same names as the registry);
    the composed ``pooling`` node holds exactly their keys, the name and the embedder's, each
    declared once: a key two strategies share (tau) has one type and one default."""
    from dataclasses import fields

    from affordvla.config.schema import POOLING_CONFIGS, EmbedderConfig

    assert set(POOLING_CONFIGS) == set(POOLING.names())
    assert all(POOLING.get(n).config_class is c for n, c in POOLING_CONFIGS.items())
    union = [f.name for f in fields(PoolingConfig)]
    own = {f.name for c in (*POOLING_CONFIGS.values(), EmbedderConfig) for f in fields(c)}
    assert union[0] == "name" and set(union[1:]) == own and len(union) == len(set(union))
    defaults = {f.name: f.default for f in fields(PoolingConfig)}
    for cls in POOLING_CONFIGS.values():
        for f in fields(cls):
            assert defaults[f.name] == f.default, (cls.__name__, f.name)
    # --help shows every key with its help line and choices (the union is generated: no `#:`
    # comments to read, so each class declares its help with option())
    from affordvla.cli import keys
    shown = {k.key: k for k in keys(PoolingConfig)}
    assert set(shown) == set(union) and all(k.help for k in shown.values())
    assert shown["normalization"].choices == ("sigmoid", "softmax")

"""Tests for the two-way affordance decoder (A_t, P_t) -> G_t."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from affordvla.config.schema import AffordanceHeadConfig
from affordvla.models.affordance_head import TwoWayAffordanceDecoder, sincos_2d_position_embedding


def _tiny_decoder(query_dim: int = 12, patch_dim: int = 10) -> TwoWayAffordanceDecoder:
    return TwoWayAffordanceDecoder(
        AffordanceHeadConfig(dim=32, num_layers=2, num_heads=2, mlp_dim=64), query_dim=query_dim, patch_dim=patch_dim
    )


# 1. shapes and validation
@pytest.mark.parametrize("grid", [(4, 4), (3, 5)])
def test_output_shape(grid: tuple[int, int]) -> None:
    torch.manual_seed(0)
    dec = _tiny_decoder()
    gh, gw = grid
    logits = dec(torch.randn(2, 3, 12), torch.randn(2, gh * gw, 10), grid)
    assert logits.shape == (2, gh, gw)
    assert torch.isfinite(logits).all()


def test_bad_inputs_raise() -> None:
    dec = _tiny_decoder()
    with pytest.raises(ValueError, match="N=15"):
        dec(torch.randn(2, 3, 12), torch.randn(2, 15, 10), (4, 4))
    with pytest.raises(ValueError, match="query_dim"):
        dec(torch.randn(2, 3, 11), torch.randn(2, 16, 10), (4, 4))
    with pytest.raises(ValueError, match="patch_dim"):
        dec(torch.randn(2, 3, 12), torch.randn(2, 16, 9), (4, 4))
    with pytest.raises(ValueError, match="batch"):
        dec(torch.randn(3, 3, 12), torch.randn(2, 16, 10), (4, 4))


def test_position_embedding_not_in_state_dict_and_cached() -> None:
    dec = _tiny_decoder()
    dec(torch.randn(1, 2, 12), torch.randn(1, 16, 10), (4, 4))
    assert not any("pe" in k.split(".")[-1] or "pos" in k for k in dec.state_dict())
    a = dec.position_embedding((4, 4), torch.device("cpu"), torch.float32)
    assert a is dec.position_embedding((4, 4), torch.device("cpu"), torch.float32)
    assert dec.position_embedding((4, 4), torch.device("cpu"), torch.float64).dtype == torch.float64


# 2. sin-cos embedding
@pytest.mark.parametrize("grid", [(4, 4), (3, 5), (16, 16)])
def test_sincos_embedding_shape_and_distinct(grid: tuple[int, int]) -> None:
    gh, gw = grid
    pe = sincos_2d_position_embedding(gh, gw, 32)
    assert pe.shape == (gh * gw, 32)
    dist = torch.cdist(pe.double(), pe.double())
    dist.fill_diagonal_(float("inf"))
    assert dist.min() > 1e-3  # every position has its own code
    # raster order: row half depends only on the row, column half only on the column
    rows = pe[:, :16].reshape(gh, gw, 16)
    cols = pe[:, 16:].reshape(gh, gw, 16)
    assert torch.allclose(rows, rows[:, :1].expand_as(rows))
    assert torch.allclose(cols, cols[:1].expand_as(cols))
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_2d_position_embedding(gh, gw, 30)


# 3. the decoder can learn a query-conditioned segmentation
def _synthetic_problem(num: int, gen: torch.Generator):
    n_cls, gh, gw, k, qdim, pdim = 4, 4, 4, 2, 8, 8
    q_proto = torch.randn(n_cls, qdim, generator=gen)
    p_proto = torch.randn(n_cls, pdim, generator=gen)

    def sample(m: int):
        target_cls = torch.randint(0, n_cls, (m,), generator=gen)
        patch_cls = torch.randint(0, n_cls, (m, gh * gw), generator=gen)
        queries = q_proto[target_cls].unsqueeze(1).expand(m, k, qdim) + 0.1 * torch.randn(m, k, qdim, generator=gen)
        patches = p_proto[patch_cls] + 0.1 * torch.randn(m, gh * gw, pdim, generator=gen)
        target = (patch_cls == target_cls.unsqueeze(1)).float().reshape(m, gh, gw)
        return queries, patches, target

    return sample(num), sample(num), (gh, gw), qdim, pdim


def _mean_iou(logits: torch.Tensor, target: torch.Tensor) -> float:
    pred = torch.sigmoid(logits) > 0.5
    tgt = target > 0.5
    inter = (pred & tgt).flatten(1).sum(-1).float()
    union = (pred | tgt).flatten(1).sum(-1).float()
    iou = torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(inter))
    return iou.mean().item()


@pytest.fixture
def single_thread():
    """Tiny ops run fastest (and least affected by CPU contention) on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_decoder_learns_synthetic_masks(single_thread) -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    (q, p, y), (q_val, p_val, y_val), grid, qdim, pdim = _synthetic_problem(32, gen)
    dec = _tiny_decoder(query_dim=qdim, patch_dim=pdim)
    opt = torch.optim.Adam(dec.parameters(), lr=3e-3)
    with torch.no_grad():
        iou_before = _mean_iou(dec(q, p, grid), y)
    for _ in range(200):
        loss = F.binary_cross_entropy_with_logits(dec(q, p, grid), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        iou_train = _mean_iou(dec(q, p, grid), y)
        iou_val = _mean_iou(dec(q_val, p_val, grid), y_val)
    assert iou_train > 0.8, (iou_before, iou_train, iou_val)
    assert iou_val > 0.8, (iou_before, iou_train, iou_val)


# 4. the position embedding is used: without it the decoder is patch-permutation equivariant
def test_position_embedding_breaks_permutation_equivariance(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(1)
    dec = _tiny_decoder().eval()
    gh, gw = 4, 4
    queries, patches = torch.randn(2, 3, 12), torch.randn(2, gh * gw, 10)
    perm = torch.randperm(gh * gw)
    with torch.no_grad():
        base = dec(queries, patches, (gh, gw)).flatten(1)
        permuted = dec(queries, patches[:, perm], (gh, gw)).flatten(1)
    assert (permuted - base[:, perm]).abs().max() > 1e-3

    zero_pe = lambda grid, device, dtype: torch.zeros(grid[0] * grid[1], dec.config.dim, device=device, dtype=dtype)
    monkeypatch.setattr(dec, "position_embedding", zero_pe)
    with torch.no_grad():
        base = dec(queries, patches, (gh, gw)).flatten(1)
        permuted = dec(queries, patches[:, perm], (gh, gw)).flatten(1)
    assert torch.allclose(permuted, base[:, perm], atol=1e-5)

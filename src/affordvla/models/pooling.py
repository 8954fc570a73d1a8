"""Mask pooling: (P_t, G_t) -> one pooled patch feature, and W_aff -> affordance embedding r_t.

A strategy pools the patch features ``P_t [B, N, C_vis]`` under the predicted affordance logits
``G_t [B, N]`` (:meth:`MaskPooling.forward`) or under a given coverage mask, e.g. ground truth or
an external segmenter (:meth:`MaskPooling.pool_mask`). :class:`AffordanceEmbedder` then applies
``r_t = W_aff(pooled)`` with ``W_aff: Linear(C_vis -> C_llm)``.

Empty-region rule (all strategies and ``pool_mask``): if a selection contains no patch, the
pooled feature falls back to the uniform mean over all N patches and ``PoolingOutput.empty`` is
True for that row. Outputs are therefore never NaN.

Logits/masks may be given flat ``[B, N]`` or as a grid ``[B, gh, gw]`` (flattened in raster
order).

Each strategy takes its own config class (``config_class``: its keys only, e.g.
:class:`~affordvla.config.schema.TopKPoolingConfig`), registered under the same name in
:data:`POOLING` and :data:`affordvla.config.schema.POOLING_CONFIGS`; the embedder takes the whole
``pooling`` section and :func:`build_pooling` picks the chosen strategy's keys out of it
(:func:`affordvla.config.schema.strategy_config`) after checking it once
(:func:`affordvla.config.checks.check_pooling`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affordvla.config.checks import check_pooling
from affordvla.config.options import typed_section
from affordvla.config.schema import (
    POOLING_CONFIGS,
    HardPoolingConfig,
    PoolingConfig,
    SoftPoolingConfig,
    TopKPoolingConfig,
    embedder_config,
)
from affordvla.models.invariance import per_sample
from affordvla.registry import Registry
from affordvla.utils.dtypes import Fp32Buffers

__all__ = [
    "POOLING",
    "PoolingOutput",
    "MaskPooling",
    "HardRegionPooling",
    "DenseSoftPooling",
    "TopKStraightThroughPooling",
    "AffordanceEmbedder",
    "build_pooling",
]

POOLING: Registry["MaskPooling"] = Registry("pooling strategy")


@dataclass
class PoolingOutput:
    """``pooled [B, C]``; ``weights [B, N]`` actually used (rows sum to 1, detached);
    ``empty [B] bool``: the selection was empty and the uniform-mean fallback was used."""

    pooled: Tensor
    weights: Tensor
    empty: Tensor


def _check_inputs(features: Tensor, scores: Tensor, what: str) -> Tensor:
    """Validate ``features [B, N, C]`` and flatten ``scores`` to ``[B, N]``."""
    if features.ndim != 3:
        raise ValueError(f"features must be [B, N, C], got {tuple(features.shape)}")
    if scores.ndim > 2:
        scores = scores.flatten(1)
    if scores.ndim != 2 or scores.shape != features.shape[:2]:
        raise ValueError(
            f"{what} must be [B, N] (or [B, gh, gw]) matching features [B, N, C]={tuple(features.shape)}, "
            f"got {tuple(scores.shape)}"
        )
    if features.shape[1] == 0:
        raise ValueError("features has N=0 patches; cannot pool")
    return scores


def _weighted_mean(features: Tensor, weights: Tensor) -> Tensor:
    """``weights [B, N] @ features [B, N, C] -> [B, C]`` in the features' dtype."""
    return torch.bmm(weights.to(features.dtype).unsqueeze(1), features).squeeze(1)


def _region_mean(features: Tensor, selected: Tensor) -> PoolingOutput:
    """Mean of features over ``selected [B, N] bool``; empty rows fall back to the uniform mean."""
    n = selected.shape[1]
    sel = selected.to(torch.float32)
    count = sel.sum(dim=1, keepdim=True)  # [B, 1]
    empty = count.squeeze(1) == 0
    uniform = torch.full_like(sel, 1.0 / n)
    weights = torch.where(empty.unsqueeze(1), uniform, sel / count.clamp_min(1.0))
    return PoolingOutput(pooled=_weighted_mean(features, weights), weights=weights, empty=empty)


class MaskPooling(nn.Module):
    """Base class: pools P_t ``[B, N, C]`` to ``[B, C]`` with predicted logits G_t or a given mask.

    ``differentiable`` says whether gradients reach the logits G_t. ``config_class`` is the
    strategy's own config (its keys and their check, in :mod:`affordvla.config.schema`, listed in
    ``POOLING_CONFIGS`` under the strategy's name); the strategy is built from an instance of it or
    from the whole ``pooling`` section, whose keys it picks, and reads them from ``self.config``.
    """

    differentiable: bool = False
    config_class: type

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        self.config = typed_section(self.config_class, cfg, subset=True)

    def forward(self, features: Tensor, logits: Tensor) -> PoolingOutput:  # pragma: no cover - abstract
        """Pool ``features [B, N, C]`` with predicted ``logits [B, N]`` (G_t)."""
        raise NotImplementedError

    def pool_mask(self, features: Tensor, mask: Tensor) -> PoolingOutput:
        """Pool with a given soft coverage ``mask [B, N]`` in [0, 1] (GT or external): region mean over
        patches with ``mask >= 0.5``; if none reaches 0.5 but some coverage exists, over the
        best-covered patch(es); an all-zero mask gives the uniform-mean fallback (``empty``). No
        gradient reaches the mask (features still get one). Same for all strategies."""
        mask = _check_inputs(features, mask, "mask").detach()
        selected = mask >= 0.5
        # A small object may cover no patch by half: take its best-covered patch(es) instead of
        # falling back to the whole image; only an all-zero mask is "empty".
        peak = mask.amax(dim=1, keepdim=True)
        small = ~selected.any(dim=1, keepdim=True) & (peak > 0)
        selected = torch.where(small, (mask == peak) & (mask > 0), selected)
        return _region_mean(features, selected)


@POOLING.register("hard")
class HardRegionPooling(MaskPooling):
    """Binary region ``sigmoid(G_t) > threshold``; mean of P_t inside. No gradient to G_t."""

    differentiable = False
    config_class = HardPoolingConfig

    def forward(self, features: Tensor, logits: Tensor) -> PoolingOutput:
        logits = _check_inputs(features, logits, "logits")
        return _region_mean(features, torch.sigmoid(logits.detach().float()) > self.config.threshold)

    def extra_repr(self) -> str:
        return f"threshold={self.config.threshold}"


@POOLING.register("soft")
class DenseSoftPooling(MaskPooling):
    """Dense weighted mean over all patches; differentiable in G_t.

    ``"sigmoid"``: ``w = sigmoid(G) / sum(sigmoid(G))`` (computed stably as ``softmax(logsigmoid(G))``,
    so very negative logits never divide by zero); ``"softmax"``: ``w = softmax(G / tau)``.
    Weights are computed in at least fp32. Never empty.
    """

    differentiable = True
    config_class = SoftPoolingConfig

    def forward(self, features: Tensor, logits: Tensor) -> PoolingOutput:
        logits = _check_inputs(features, logits, "logits")
        g = logits.to(torch.promote_types(logits.dtype, torch.float32))
        if self.config.normalization == "sigmoid":
            w = torch.softmax(F.logsigmoid(g), dim=-1)
        else:
            w = torch.softmax(g / self.config.tau, dim=-1)
        pooled = torch.bmm(w.unsqueeze(1), features.to(w.dtype)).squeeze(1).to(features.dtype)
        empty = torch.zeros(features.shape[0], dtype=torch.bool, device=features.device)
        return PoolingOutput(pooled=pooled, weights=w.detach(), empty=empty)

    def extra_repr(self) -> str:
        return f"normalization={self.config.normalization!r}, tau={self.config.tau}"


@POOLING.register("topk_st")
class TopKStraightThroughPooling(MaskPooling):
    """Hard top-k mean forward, straight-through softmax surrogate backward.

    Forward: mean of P_t at the k highest logits. Training backward follows
    ``m_st = m_hard + q - q.detach()``, ``q = k * softmax(G / tau)``, ``pooled = (m_st @ P) / k``.
    Implemented as ``hard_mean + ((q - q.detach()) @ P) / k``, which has the same gradient and a
    forward value bit-identical to the hard top-k mean. ``q`` and its product with P are computed
    in at least fp32 (bf16/fp16 logits are upcast; autocast is disabled there). In eval mode (or
    with grad disabled) only the hard top-k is computed.
    """

    differentiable = True
    config_class = TopKPoolingConfig

    def forward(self, features: Tensor, logits: Tensor) -> PoolingOutput:
        logits = _check_inputs(features, logits, "logits")
        n = logits.shape[1]
        if self.config.k > n:
            raise ValueError(f"top-k pooling needs k <= N, got k={self.config.k} > N={n}")
        idx = logits.detach().topk(self.config.k, dim=-1).indices  # [B, k]
        m_hard = torch.zeros(logits.shape, dtype=torch.float32, device=logits.device).scatter_(-1, idx, 1.0)
        gathered = features.gather(1, idx.unsqueeze(-1).expand(-1, -1, features.shape[-1]))  # [B, k, C]
        pooled = gathered.mean(dim=1)
        if self.training and torch.is_grad_enabled() and logits.requires_grad:
            dtype = torch.promote_types(torch.promote_types(logits.dtype, features.dtype), torch.float32)
            with torch.autocast(device_type=logits.device.type, enabled=False):
                q = self.config.k * torch.softmax(logits.to(dtype) / self.config.tau, dim=-1)  # [B, N]
                surrogate = torch.bmm((q - q.detach()).unsqueeze(1), features.to(dtype)).squeeze(1) / self.config.k
            pooled = (pooled.to(dtype) + surrogate).to(features.dtype)  # value: exactly the hard mean
        empty = torch.zeros(features.shape[0], dtype=torch.bool, device=features.device)
        return PoolingOutput(pooled=pooled, weights=m_hard / self.config.k, empty=empty)

    def extra_repr(self) -> str:
        return f"k={self.config.k}, tau={self.config.tau}"


class AffordanceEmbedder(Fp32Buffers):
    """Pooling + W_aff: (P_t [B, N, C_vis], G_t or mask [B, N]) -> r_t [B, C_llm]; the pooling
    section ``cfg`` gives the strategy (:func:`build_pooling`) and the position keys.

    ``position_frequencies > 0`` (an extension; the paper's setting is 0) also gives W_aff where
    the selection lies: the centroid of the pooling weights on the patch ``grid`` (row, column in
    [-1, 1]) as Fourier features ``sin/cos(2^f pi c)``, f < position_frequencies, concatenated to
    the pooled feature. A small model trained from scratch reads "where to act" from this directly
    instead of having to recover it from the pooled content.

    ``position_weights`` says which weights the centroid averages: ``selection`` (the pooling's
    own weights: k patches for top-k, quantised to the patch grid) or ``mask`` (the soft mask:
    sigmoid(G_t), or the given coverage mask, normalised; detached). The mask's per-patch coverage
    places the target to a fraction of a patch, which the hard selection cannot."""

    def __init__(self, cfg: PoolingConfig, *, vis_dim: int, llm_dim: int, grid: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.pooling = build_pooling(cfg)
        #: the embedder's own keys (position_frequencies, position_weights), read from here
        self.config = embedder_config(cfg)
        if self.config.position_frequencies and grid is None:
            raise ValueError("pooling.position_frequencies > 0 needs the patch grid")
        self.w_aff = nn.Linear(vis_dim + 4 * self.config.position_frequencies, llm_dim)
        if self.config.position_frequencies:
            gh, gw = grid
            rows = (torch.arange(gh, dtype=torch.float32) + 0.5) / gh * 2 - 1
            cols = (torch.arange(gw, dtype=torch.float32) + 0.5) / gw * 2 - 1
            coords = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(gh * gw, 2)
            self.register_buffer("coords", coords, persistent=False)
            self.register_buffer("freqs", (2.0 ** torch.arange(self.config.position_frequencies)) * torch.pi, persistent=False)

    def _embed(self, out: PoolingOutput, soft: Tensor | None = None) -> Tensor:
        x = out.pooled
        if self.config.position_frequencies:
            if out.weights.shape[1] != self.coords.shape[0]:
                raise ValueError(f"pooling weights cover {out.weights.shape[1]} patches; the position grid has {self.coords.shape[0]}")
            weights = out.weights.to(self.coords.dtype)
            if self.config.position_weights == "mask" and soft is not None:
                soft = soft.detach().flatten(1).to(self.coords.dtype)
                total = soft.sum(dim=1, keepdim=True)
                # an all-zero mask has no centroid of its own: keep the selection's (the fallback's)
                weights = torch.where(total > 1e-6, soft / total.clamp_min(1e-6), weights)
            centroid = weights @ self.coords  # [B, 2]
            ang = centroid.unsqueeze(-1) * self.freqs  # [B, 2, F]
            pos = torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(1)  # [B, 4F]
            x = torch.cat([x, pos.to(x.dtype)], dim=-1)
        return per_sample(self.w_aff, x)

    def from_logits(self, features: Tensor, logits: Tensor) -> tuple[Tensor, PoolingOutput]:
        """r_t = W_aff(pool(P_t, G_t)) with the predicted logits."""
        out = self.pooling(features, logits)
        soft = torch.sigmoid(logits.float()) if self.config.position_weights == "mask" else None
        return self._embed(out, soft), out

    def from_mask(self, features: Tensor, mask: Tensor) -> tuple[Tensor, PoolingOutput]:
        """r_t = W_aff(region mean of P_t under a given mask)."""
        out = self.pooling.pool_mask(features, mask)
        return self._embed(out, mask.float() if self.config.position_weights == "mask" else None), out


def build_pooling(cfg: PoolingConfig) -> MaskPooling:
    """The strategy registered as ``cfg.name`` (KeyError lists valid names), given the section after
    :func:`affordvla.config.checks.check_pooling`."""
    cls = POOLING.get(cfg.name)
    check_pooling(cfg)
    return cls(cfg)


if {n: POOLING.get(n).config_class for n in POOLING.names()} != POOLING_CONFIGS:
    raise ImportError(f"pooling strategies {sorted(POOLING.names())} and their config classes differ from "
                      f"affordvla.config.schema.POOLING_CONFIGS {POOLING_CONFIGS}")

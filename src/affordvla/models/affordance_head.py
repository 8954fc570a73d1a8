"""Affordance decoder: <AFF> query states A_t + patch features P_t -> patch-level logits G_t.

Per camera view, the VLM emits K learnable <AFF> query hidden states ``A_t`` (width C_llm) and
the vision encoder gives ``N = gh * gw`` patch features ``P_t`` (width C_vis, raster order,
row-major over the gh x gw grid). :class:`TwoWayAffordanceDecoder` decodes them, SAM-style,
into affordance logits ``G_t`` of shape ``[gh, gw]``; a mask-pooling strategy
(:mod:`affordvla.models.pooling`) then turns ``(P_t, G_t)`` into the affordance embedding r_t.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from affordvla.config.checks import check_affordance_head
from affordvla.config.options import typed_section
from affordvla.config.schema import AffordanceHeadConfig

__all__ = ["sincos_2d_position_embedding", "TwoWayAffordanceDecoder"]


def sincos_2d_position_embedding(
    gh: int,
    gw: int,
    dim: int,
    *,
    temperature: float = 10000.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Fixed 2D sin-cos position embedding, ``[gh * gw, dim]`` in raster (row-major) order.

    Channels ``[0, dim/2)`` encode the row index, ``[dim/2, dim)`` the column index; each half is
    ``[sin(pos * w_i), cos(pos * w_i)]`` over ``dim/4`` frequencies ``w_i = temperature^(-i/(dim/4))``.
    ``dim`` must be divisible by 4.
    """
    if gh < 1 or gw < 1:
        raise ValueError(f"grid must be positive, got gh={gh}, gw={gw}")
    if dim % 4 != 0 or dim <= 0:
        raise ValueError(f"sin-cos 2D position embedding needs dim divisible by 4, got dim={dim}")
    quarter = dim // 4
    omega = torch.arange(quarter, device=device, dtype=torch.float64) / quarter
    omega = 1.0 / (temperature**omega)  # [dim/4]
    rows = torch.arange(gh, device=device, dtype=torch.float64)
    cols = torch.arange(gw, device=device, dtype=torch.float64)
    yy, xx = torch.meshgrid(rows, cols, indexing="ij")  # [gh, gw], raster order after flatten
    y = yy.reshape(-1, 1) * omega  # [N, dim/4]
    x = xx.reshape(-1, 1) * omega
    pe = torch.cat([y.sin(), y.cos(), x.sin(), x.cos()], dim=1)  # [N, dim]
    return pe.to(dtype)


class _MLP(nn.Sequential):
    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, out_dim))


class _TwoWayBlock(nn.Module):
    """One pre-LN two-way block: query self-attn, query->patch attn, query MLP, patch->query attn."""

    def __init__(self, dim: int, num_heads: int, mlp_dim: int) -> None:
        super().__init__()
        self.norm_self = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_q2p_q = nn.LayerNorm(dim)
        self.norm_q2p_p = nn.LayerNorm(dim)
        self.q2p_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = _MLP(dim, mlp_dim, dim)
        self.norm_p2q_p = nn.LayerNorm(dim)
        self.norm_p2q_q = nn.LayerNorm(dim)
        self.p2q_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)

    def forward(self, q: Tensor, p: Tensor, pe: Tensor) -> tuple[Tensor, Tensor]:
        # q: [B, K, dim], p: [B, N, dim], pe: [N, dim] (added to patch tokens wherever they act as keys/queries)
        h = self.norm_self(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        hq, hp = self.norm_q2p_q(q), self.norm_q2p_p(p)
        q = q + self.q2p_attn(hq, hp + pe, hp, need_weights=False)[0]
        q = q + self.mlp(self.norm_mlp(q))
        hp, hq = self.norm_p2q_p(p), self.norm_p2q_q(q)
        p = p + self.p2q_attn(hp + pe, hq, hq, need_weights=False)[0]
        return q, p


class TwoWayAffordanceDecoder(nn.Module):
    """SAM-style two-way decoder: (A_t [B, K, C_llm], P_t [B, N, C_vis]) -> G_t [B, gh, gw].

    Queries are projected ``C_llm -> dim``, patches ``C_vis -> dim``. The fixed 2D sin-cos
    position embedding is NOT folded into the patch tokens; as in SAM it is re-added to the patch
    tokens every time they enter an attention as keys (query->patch) or as queries
    (patch->query), while attention values stay position-free. Each of ``num_layers`` pre-LN
    residual blocks runs query self-attention, query->patch cross-attention, a query MLP
    (dim -> mlp_dim -> dim) and patch->query cross-attention. A final query->patch attention
    follows; the K query tokens are averaged and an MLP gives one mask embedding ``e [dim]``;
    ``G_t[n] = <e, LayerNorm(p_n)> / sqrt(dim)``.

    The position embedding is cached per ``(gh, gw, device, dtype)`` in a plain dict (never in
    the state_dict), so it follows whatever device/dtype the patch tokens have.
    """

    def __init__(self, cfg: AffordanceHeadConfig, *, query_dim: int, patch_dim: int) -> None:
        """``cfg``: the ``affordance_head`` section (``dim``, ``num_layers``, ``num_heads``,
        ``mlp_dim``; checked by :func:`affordvla.config.checks.check_affordance_head`; its
        ``num_queries`` is the backbone's); ``query_dim`` / ``patch_dim``: the widths of A_t / P_t."""
        super().__init__()
        check_affordance_head(cfg)
        # the head's settings: read from self.config, never copied onto the module
        self.config = cfg = typed_section(AffordanceHeadConfig, cfg)
        dim, num_heads = cfg.dim, cfg.num_heads
        self.query_dim = query_dim
        self.patch_dim = patch_dim
        self.query_proj = nn.Linear(query_dim, dim)
        self.patch_proj = nn.Linear(patch_dim, dim)
        self.blocks = nn.ModuleList(_TwoWayBlock(dim, num_heads, cfg.mlp_dim) for _ in range(cfg.num_layers))
        self.final_norm_q = nn.LayerNorm(dim)
        self.final_norm_p = nn.LayerNorm(dim)
        self.final_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.query_out_norm = nn.LayerNorm(dim)
        self.mask_mlp = _MLP(dim, dim, dim)
        self.patch_out_norm = nn.LayerNorm(dim)
        self._pe_cache: dict[tuple[int, int, torch.device, torch.dtype], Tensor] = {}

    def position_embedding(self, grid: tuple[int, int], device: torch.device, dtype: torch.dtype) -> Tensor:
        """Cached fixed sin-cos embedding ``[gh * gw, dim]`` on ``device`` in ``dtype``."""
        key = (int(grid[0]), int(grid[1]), torch.device(device), dtype)
        pe = self._pe_cache.get(key)
        if pe is None:
            if len(self._pe_cache) >= 16:  # bound the cache if many grids/devices are seen
                self._pe_cache.clear()
            pe = sincos_2d_position_embedding(key[0], key[1], self.config.dim, device=device, dtype=dtype)
            self._pe_cache[key] = pe
        return pe

    def forward(self, queries: Tensor, patches: Tensor, grid: tuple[int, int]) -> Tensor:
        """A_t ``queries [B, K, query_dim]``, P_t ``patches [B, N, patch_dim]`` (raster order),
        ``grid = (gh, gw)`` with ``N = gh * gw`` -> G_t logits ``[B, gh, gw]``."""
        if len(grid) != 2 or int(grid[0]) < 1 or int(grid[1]) < 1:
            raise ValueError(f"grid must be a pair of positive ints (gh, gw), got {grid!r}")
        gh, gw = int(grid[0]), int(grid[1])
        if queries.ndim != 3 or queries.shape[-1] != self.query_dim:
            raise ValueError(
                f"queries must be [B, K, {self.query_dim}] (query_dim), got {tuple(queries.shape)}"
            )
        if patches.ndim != 3 or patches.shape[-1] != self.patch_dim:
            raise ValueError(
                f"patches must be [B, N, {self.patch_dim}] (patch_dim), got {tuple(patches.shape)}"
            )
        if queries.shape[0] != patches.shape[0]:
            raise ValueError(f"batch mismatch: queries B={queries.shape[0]}, patches B={patches.shape[0]}")
        if queries.shape[1] < 1:
            raise ValueError("need at least one <AFF> query (K >= 1)")
        if patches.shape[1] != gh * gw:
            raise ValueError(f"patches has N={patches.shape[1]} tokens but grid {gh}x{gw} needs {gh * gw}")

        q = self.query_proj(queries)  # [B, K, dim]
        p = self.patch_proj(patches)  # [B, N, dim]
        pe = self.position_embedding((gh, gw), p.device, p.dtype)  # [N, dim]
        for block in self.blocks:
            q, p = block(q, p, pe)
        hq, hp = self.final_norm_q(q), self.final_norm_p(p)
        q = q + self.final_attn(hq, hp + pe, hp, need_weights=False)[0]
        e = self.mask_mlp(self.query_out_norm(q).mean(dim=1))  # [B, dim] mask embedding
        # the logits' dot product is an fp32 island: a bf16 sum over `dim` products would quantise
        # the logits that top-k ranks and the BCE reads
        logits = torch.einsum("bd,bnd->bn", e.float(), self.patch_out_norm(p).float()) / math.sqrt(self.config.dim)
        return logits.reshape(-1, gh, gw)

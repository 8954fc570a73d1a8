"""Flow-matching DiT action head (``f_act`` in Afford-VLA).

The head predicts an action chunk ``a_{t:t+H}`` (``H = chunk_size`` steps of
``action_dim`` values) from

* the condition ``Z_t`` -- VLM hidden states concatenated with the affordance
  embeddings, ``cond`` ``[B, L, cond_dim]`` with validity mask ``cond_mask``
  ``[B, L]`` (True = valid token);
* the proprioceptive state ``s_t`` -- ``state`` ``[B, state_dim]``.

Token layout inside the DiT (width ``hidden_dim``)::

    [ state token (1) | learned future tokens (num_future_tokens) | action tokens (H) ]

Blocks alternate between cross-attention to ``Z_t`` (even index) and
self-attention over the tokens (odd index); every block is modulated by AdaLN
driven by the (discretised) flow-matching time.

Flow-matching convention: ``t = 0`` is pure noise, ``t = 1`` is data,
``x_t = (1 - t) * noise + t * a`` and the network regresses the velocity
``a - noise``. Inference integrates ``dx/dt = v(x, t)`` with Euler steps from
``t = 0`` to ``t = 1``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affordvla.config.checks import check_action_head, check_noise_scale
from affordvla.config.options import typed_section
from affordvla.config.schema import ACTION_HEAD_BLOCKS, ActionHeadConfig
from affordvla.models.invariance import per_sample

__all__ = ["FlowMatchingActionHead"]


def sinusoidal_embedding(timesteps: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding of (bucketed) timesteps ``[B] -> [B, dim]``."""
    half = dim // 2
    exponent = -math.log(max_period) * torch.arange(half, device=timesteps.device, dtype=torch.float32) / max(half, 1)
    args = timesteps.float()[:, None] * torch.exp(exponent)[None, :]
    emb = torch.cat([torch.sin(args), torch.cos(args)], dim=-1)
    if dim % 2 == 1:
        emb = F.pad(emb, (0, 1))
    return emb


class _Attention(nn.Module):
    """Multi-head attention with an optional boolean key mask (True = attend)."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.dropout = dropout
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.to_out = nn.Linear(dim, dim)

    def kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """K, V ``[B, heads, M, head_dim]`` of a context: a cross-attention block's are the same at
        every Euler step of one chunk (the context does not depend on the flow time)."""
        b, m, _ = context.shape
        k, v = self.to_kv(context).view(b, m, 2, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: Tensor, context: Tensor, key_mask: Tensor | None = None,
                kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        b, n, d = x.shape
        q = self.to_q(x).view(b, n, self.num_heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(context) if kv is None else kv
        attn_mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.to_out(out.transpose(1, 2).reshape(b, n, d))


def _feed_forward(dim: int, dropout: float) -> nn.Sequential:
    """The blocks' 4x feed-forward (GELU, tanh approximation)."""
    return nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(4 * dim, dim))


class _GrootBlock(nn.Module):
    """GR00T's DiT block (the paper keeps it unchanged): the attention's pre-norm is an AdaLayerNorm,
    ``LN(x) * (1 + scale) + shift`` with ``(scale, shift) = Linear(SiLU(t_emb))`` and no gates; the
    feed-forward's pre-norm is a plain LayerNorm; both residuals are ungated."""

    name = "groot"

    def __init__(self, dim: int, num_heads: int, dropout: float, cross_attention: bool) -> None:
        super().__init__()
        self.cross_attention = cross_attention
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-5)
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.attn = _Attention(dim, num_heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-5)
        self.mlp = _feed_forward(dim, dropout)

    def forward(self, x: Tensor, temb: Tensor, context: Tensor, context_mask: Tensor, kv=None) -> Tensor:
        scale, shift = per_sample(self.adaln, temb)[:, None, :].chunk(2, dim=-1)
        h = self.norm1(x) * (1.0 + scale) + shift
        x = x + (self.attn(h, context, context_mask, kv) if self.cross_attention else self.attn(h, h, None))
        return x + self.mlp(self.norm2(x))


class _DiTBlock(nn.Module):
    """AdaLN-Zero DiT block (the DiT paper's; ``action_head.block=adaln_zero``): shift, scale and a
    zero-initialised gate for both the attention and the MLP, so the block starts as identity."""

    name = "adaln_zero"

    def __init__(self, dim: int, num_heads: int, dropout: float, cross_attention: bool) -> None:
        super().__init__()
        self.cross_attention = cross_attention
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = _Attention(dim, num_heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = _feed_forward(dim, dropout)
        # shift/scale/gate for attention and MLP; zero-init => block starts as identity.
        self.adaln = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.adaln[1].weight)
        nn.init.zeros_(self.adaln[1].bias)

    def forward(self, x: Tensor, temb: Tensor, context: Tensor, context_mask: Tensor, kv=None) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = per_sample(self.adaln, temb)[:, None, :].chunk(6, dim=-1)
        h = self.norm1(x) * (1.0 + scale1) + shift1
        if self.cross_attention:
            h = self.attn(h, context, context_mask, kv)
        else:
            h = self.attn(h, h, None)
        x = x + gate1 * h
        h = self.norm2(x) * (1.0 + scale2) + shift2
        return x + gate2 * self.mlp(h)


#: DiT block forms by name (action_head.block; the names are ACTION_HEAD_BLOCKS): ``groot``
#: (GR00T's, the paper's; the default), ``adaln_zero`` (DiT paper's)
BLOCKS = {cls.name: cls for cls in (_GrootBlock, _DiTBlock)}
if set(BLOCKS) != set(ACTION_HEAD_BLOCKS):
    raise ImportError(f"action-head blocks {sorted(BLOCKS)} != affordvla.config.schema.ACTION_HEAD_BLOCKS {ACTION_HEAD_BLOCKS}")


class FlowMatchingActionHead(nn.Module):
    """GR00T-style flow-matching DiT action head ``f_act(Z_t, s_t) -> a_{t:t+H}``.

    Shapes: ``cond`` (``Z_t``) ``[B, L, cond_dim]``, ``cond_mask`` ``[B, L]`` bool,
    ``state`` (``s_t``) ``[B, state_dim]``, actions (``a_{t:t+H}``)
    ``[B, chunk_size, action_dim]``.
    """

    def __init__(self, cfg: ActionHeadConfig, *, cond_dim: int) -> None:
        """``cfg``: the ``action_head`` section (an :class:`ActionHeadConfig` or the composed
        config's node; every field is read from it, checked by
        :func:`affordvla.config.checks.check_action_head`); ``cond_dim``: the width of ``Z_t``."""
        super().__init__()
        check_action_head(cfg)
        if int(cond_dim) < 1:
            raise ValueError(f"cond_dim must be >= 1, got {cond_dim}")
        self.cond_dim = int(cond_dim)
        # the head's settings: read from self.config, never copied onto the module
        self.config = cfg = typed_section(ActionHeadConfig, cfg)
        hidden_dim, num_heads = cfg.hidden_dim, cfg.num_heads

        # Condition Z_t: LayerNorm + projection, once per forward.
        self.cond_norm = nn.LayerNorm(cond_dim)
        self.cond_proj = nn.Linear(cond_dim, hidden_dim)

        # State s_t -> one token.
        self.state_encoder = nn.Sequential(
            nn.Linear(cfg.state_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )

        # Noisy action tokens: W1(a) ++ sin(tau) -> W2 -> SiLU -> W3.
        self.action_w1 = nn.Linear(cfg.action_dim, hidden_dim)
        self.action_w2 = nn.Linear(2 * hidden_dim, hidden_dim)
        self.action_w3 = nn.Linear(hidden_dim, hidden_dim)
        self.action_pos_emb = nn.Parameter(torch.randn(cfg.chunk_size, hidden_dim) * 0.02)
        self.future_tokens = nn.Parameter(torch.randn(cfg.num_future_tokens, hidden_dim) * 0.02)

        # Timestep embedding driving AdaLN.
        self.timestep_encoder = nn.Sequential(
            nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )

        self.blocks = nn.ModuleList(
            BLOCKS[cfg.block](hidden_dim, num_heads, cfg.dropout, cross_attention=(i % 2 == 0)) for i in range(cfg.num_layers)
        )

        # output: LN, then (shift, scale) modulation from the timestep embedding, then Linear
        self.norm_out = nn.LayerNorm(hidden_dim, elementwise_affine=False, eps=1e-6)
        self.adaln_out = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 2 * hidden_dim))
        if cfg.block == "adaln_zero":
            nn.init.zeros_(self.adaln_out[1].weight)
            nn.init.zeros_(self.adaln_out[1].bias)
        self.proj_out = nn.Linear(hidden_dim, cfg.output_dim)
        self.action_decoder = nn.Sequential(
            nn.Linear(cfg.output_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, cfg.action_dim)
        )

    # ------------------------------------------------------------------ validation
    def _check_cond(self, cond: Tensor, cond_mask: Tensor, state: Tensor) -> int:
        if not isinstance(cond, Tensor) or cond.dim() != 3 or cond.shape[-1] != self.cond_dim:
            raise ValueError(
                f"cond must have shape [B, L, cond_dim={self.cond_dim}], got {_shape(cond)}"
            )
        b, length = cond.shape[:2]
        if length < 1:
            raise ValueError("cond must have at least one token (L >= 1)")
        if not isinstance(cond_mask, Tensor) or tuple(cond_mask.shape) != (b, length):
            raise ValueError(f"cond_mask must have shape [B, L]=[{b}, {length}], got {_shape(cond_mask)}")
        if cond_mask.dtype != torch.bool:
            raise ValueError(f"cond_mask must be a bool tensor (True = valid), got dtype {cond_mask.dtype}")
        # a value check reads the mask back to the host: on an accelerator that is a sync in every
        # step, and the policy's masks always hold the instruction's tokens, so only CPU checks it
        if cond_mask.device.type == "cpu" and not bool(cond_mask.any(dim=1).all()):
            bad = (~cond_mask.any(dim=1)).nonzero().flatten().tolist()
            raise ValueError(f"cond_mask has rows with no valid condition token (batch indices {bad})")
        if not isinstance(state, Tensor) or tuple(state.shape) != (b, self.config.state_dim):
            raise ValueError(f"state must have shape [B, state_dim]=[{b}, {self.config.state_dim}], got {_shape(state)}")
        return b

    def _check_chunk(self, name: str, x: Tensor, b: int) -> None:
        expected = (b, self.config.chunk_size, self.config.action_dim)
        if not isinstance(x, Tensor) or tuple(x.shape) != expected:
            raise ValueError(
                f"{name} must have shape [B, chunk_size, action_dim]={list(expected)}, got {_shape(x)}"
            )

    # ------------------------------------------------------------------ time
    def sample_time(self, batch_size: int, device, generator: torch.Generator | None = None) -> Tensor:
        """Training times ``t = (s - Beta(alpha, beta)) / s`` clipped to [0, 1], shape ``[batch_size]``.

        With ``noise_beta_beta == 1`` the Beta draw uses the inverse CDF ``u ** (1 / alpha)``
        and honours ``generator``. For a general Beta the draw goes through
        ``torch.distributions.Beta`` and ``generator`` is ignored (global RNG).
        """
        if self.config.noise_beta_beta == 1.0:
            u = torch.rand(batch_size, device=device, generator=generator)
            beta = u.pow(1.0 / self.config.noise_beta_alpha)
        else:
            dist = torch.distributions.Beta(
                torch.tensor(self.config.noise_beta_alpha, device=device), torch.tensor(self.config.noise_beta_beta, device=device)
            )
            beta = dist.sample((batch_size,))
        t = (self.config.noise_s - beta) / self.config.noise_s
        return t.clamp(0.0, 1.0)

    def _time_buckets(self, t: Tensor) -> Tensor:
        return (t * self.config.num_timestep_buckets).floor().clamp(0, self.config.num_timestep_buckets - 1)

    # ------------------------------------------------------------------ network
    def velocity(self, noisy_actions: Tensor, t: Tensor, cond: Tensor, cond_mask: Tensor, state: Tensor) -> Tensor:
        """Predicted velocity ``v(x_t, t | Z_t, s_t)``.

        Args:
            noisy_actions: ``x_t`` ``[B, chunk_size, action_dim]``.
            t: flow time in [0, 1], ``[B]`` (or a scalar, broadcast over the batch).
            cond: ``Z_t`` ``[B, L, cond_dim]``; cond_mask ``[B, L]`` bool, True = valid.
            state: ``s_t`` ``[B, state_dim]``.

        Returns:
            ``[B, chunk_size, action_dim]``.
        """
        b = self._check_cond(cond, cond_mask, state)
        self._check_chunk("noisy_actions", noisy_actions, b)
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t, dtype=torch.float32, device=noisy_actions.device)
        if t.dim() == 0:
            t = t.expand(b)
        if tuple(t.shape) != (b,):
            raise ValueError(f"t must have shape [B]=[{b}] (or be a scalar), got {_shape(t)}")
        t = t.to(device=noisy_actions.device, dtype=torch.float32)
        context = self.condition(cond, cond_mask)
        return self._velocity(noisy_actions, t, context, cond_mask, state)

    @property
    def weight_dtype(self) -> torch.dtype:
        """The dtype the head computes in: its weights' (bf16 under DeepSpeed bf16 or bf16-true)."""
        return self.cond_proj.weight.dtype

    def condition(self, cond: Tensor, cond_mask: Tensor) -> Tensor:
        """The projected condition ``LN(Z_t) W_c`` ``[B, L, hidden]`` the cross-attention blocks read;
        it does not depend on the flow time, so :meth:`sample` computes it once per chunk."""
        # Padded condition tokens are zeroed before any computation and excluded by the
        # attention mask, so their content cannot reach the output (not even NaN/inf).
        cond = cond.to(self.weight_dtype)
        cond = torch.where(cond_mask[..., None], cond, torch.zeros((), dtype=cond.dtype, device=cond.device))
        return self.cond_proj(self.cond_norm(cond))

    def _velocity(self, noisy_actions: Tensor, t: Tensor, context: Tensor, cond_mask: Tensor, state: Tensor,
                  kv: list | None = None) -> Tensor:
        """The network on a projected ``context``; ``kv`` (from :meth:`cross_kv`) replaces each
        cross-attention block's K/V projection of the context. Inputs of any float dtype meet the
        weights in the weights' dtype; the time sinusoids are computed in fp32 (an fp32 island:
        bucket indices up to 1000 and frequencies down to 1e-4 do not survive bf16) before the cast."""
        wdtype = self.weight_dtype
        b = noisy_actions.shape[0]
        tau = sinusoidal_embedding(self._time_buckets(t.float()), self.config.hidden_dim).to(wdtype)
        temb = per_sample(self.timestep_encoder, tau)

        state_tok = per_sample(self.state_encoder, state.to(wdtype))[:, None, :]
        a = self.action_w1(noisy_actions.to(wdtype))
        a = torch.cat([a, tau[:, None, :].expand(-1, self.config.chunk_size, -1)], dim=-1)
        a = self.action_w3(F.silu(self.action_w2(a))) + self.action_pos_emb[None]
        future = self.future_tokens[None].expand(b, -1, -1)
        x = torch.cat([state_tok, future, a], dim=1)
        for i, block in enumerate(self.blocks):
            x = block(x, temb, context, cond_mask, None if kv is None else kv[i])

        shift, scale = per_sample(self.adaln_out, temb)[:, None, :].chunk(2, dim=-1)
        x = self.proj_out(self.norm_out(x) * (1.0 + scale) + shift)
        return self.action_decoder(x[:, -self.config.chunk_size :])

    # ------------------------------------------------------------------ training
    def forward(
        self,
        cond: Tensor,
        cond_mask: Tensor,
        state: Tensor,
        actions: Tensor,
        action_mask: Tensor | None = None,
        action_dim_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Scalar flow-matching loss for ground-truth ``a_{t:t+H}`` (``actions`` ``[B, H, D]``).

        ``action_mask`` ``[B, H]`` bool marks valid steps, ``action_dim_mask`` ``[B, D]`` or ``[D]``
        bool marks existing dims; both default to all-valid. Invalid entries are zeroed in the
        network input and excluded from the loss. Each sample is repeated
        ``repeated_diffusion_steps`` times with independent (noise, t) draws.
        """
        b = self._check_cond(cond, cond_mask, state)
        self._check_chunk("actions", actions, b)
        h, d = self.config.chunk_size, self.config.action_dim
        device = actions.device

        if action_mask is None:
            step_mask = torch.ones(b, h, dtype=torch.bool, device=device)
        else:
            if not isinstance(action_mask, Tensor) or tuple(action_mask.shape) != (b, h):
                raise ValueError(f"action_mask must have shape [B, chunk_size]=[{b}, {h}], got {_shape(action_mask)}")
            if action_mask.dtype != torch.bool:
                raise ValueError(f"action_mask must be a bool tensor, got dtype {action_mask.dtype}")
            step_mask = action_mask
        if action_dim_mask is None:
            dim_mask = torch.ones(b, d, dtype=torch.bool, device=device)
        else:
            if not isinstance(action_dim_mask, Tensor) or tuple(action_dim_mask.shape) not in ((b, d), (d,)):
                raise ValueError(
                    f"action_dim_mask must have shape [B, action_dim]=[{b}, {d}] or [action_dim]=[{d}], "
                    f"got {_shape(action_dim_mask)}"
                )
            if action_dim_mask.dtype != torch.bool:
                raise ValueError(f"action_dim_mask must be a bool tensor, got dtype {action_dim_mask.dtype}")
            dim_mask = action_dim_mask.expand(b, d) if action_dim_mask.dim() == 1 else action_dim_mask
        valid = step_mask[:, :, None] & dim_mask[:, None, :]  # [B, H, D]

        r = self.config.repeated_diffusion_steps
        # the condition's projection and every cross-attention block's K/V depend on the sample, not
        # on its (noise, t) draws: computed once per sample and repeated, not once per draw
        context = self.condition(cond, cond_mask)
        kv = [None if not blk.cross_attention else blk.attn.kv(context) for blk in self.blocks]
        if r > 1:
            kv = [None if x is None else (x[0].repeat_interleave(r, dim=0), x[1].repeat_interleave(r, dim=0)) for x in kv]
            context = context.repeat_interleave(r, dim=0)
            cond_mask = cond_mask.repeat_interleave(r, dim=0)
            state = state.repeat_interleave(r, dim=0)
            actions = actions.repeat_interleave(r, dim=0)
            valid = valid.repeat_interleave(r, dim=0)
        n = b * r

        # noise, times, x_t, the target and the loss are fp32 whatever the weights' dtype (fp32
        # islands: a bf16 target would carry ~0.4% error into every regression step)
        actions = actions.float()
        zero = torch.zeros((), dtype=torch.float32, device=device)
        actions = torch.where(valid, actions, zero)
        noise = torch.randn(n, h, d, device=device, dtype=torch.float32, generator=generator)
        t = self.sample_time(n, device, generator=generator).float()
        tb = t[:, None, None]
        x_t = (1.0 - tb) * noise + tb * actions
        target = actions - noise

        pred = self._velocity(x_t, t, context, cond_mask, state, kv).float()
        sq_err = torch.where(valid, (pred - target).square(), zero)
        return sq_err.sum() / valid.sum().clamp_min(1).to(sq_err.dtype)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def cross_kv(self, context: Tensor) -> list[tuple[Tensor, Tensor] | None]:
        """Per block: the cross-attention K/V of ``context`` (None for self-attention blocks)."""
        return [block.attn.kv(context) if block.cross_attention else None for block in self.blocks]

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        cond_mask: Tensor,
        state: Tensor,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        noise_scale: float | None = None,
    ) -> Tensor:
        """Euler-integrate from ``x_0 = s * eps``, ``eps ~ N(0, I)``, to an action chunk ``a_{t:t+H}``
        ``[B, H, D]`` (fp32).

        ``num_steps`` (default ``num_inference_steps``) = N; ``t_i = i / N``, ``x += v(x, t_i) / N``.
        ``noise`` ``[B, H, D]`` is ``eps`` (drawn from ``generator`` when None): a batching server
        draws each request's from that request's own generator. ``noise_scale`` (default the
        config's ``noise_scale``) = s: 1 starts from the distribution the flow was trained from, a
        smaller s samples at a lower temperature. The condition's projection
        and every cross-attention block's K/V are computed once, not once per step; ``x`` is
        integrated in fp32 while the network runs in its weights' dtype.
        The module's train/eval mode is left to the caller.
        """
        b = self._check_cond(cond, cond_mask, state)
        n_steps = self.config.num_inference_steps if num_steps is None else int(num_steps)
        if n_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        check_noise_scale(noise_scale)
        scale = self.config.noise_scale if noise_scale is None else float(noise_scale)
        if noise is None:
            x = torch.randn(b, self.config.chunk_size, self.config.action_dim, device=cond.device, dtype=torch.float32,
                            generator=generator)
        else:
            self._check_chunk("noise", noise, b)
            x = noise.to(device=cond.device, dtype=torch.float32)
        if scale != 1.0:
            x = x * scale
        context = self.condition(cond, cond_mask)
        kv = self.cross_kv(context)
        dt = 1.0 / n_steps
        for i in range(n_steps):
            t = torch.full((b,), i / n_steps, device=cond.device, dtype=torch.float32)
            x = x + dt * self._velocity(x, t, context, cond_mask, state, kv).float()
        return x


def _shape(x) -> str:
    return str(list(x.shape)) if isinstance(x, Tensor) else type(x).__name__

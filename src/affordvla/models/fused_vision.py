"""Fused forms of two Qwen3-VL vision-encoder parts, numerically the same model.

transformers' Qwen3-VL vision encoder was written for one large variable-resolution image at a
time. A VLA batch is the opposite: many small images of one size (B x V of them). Two parts then
cost far more than their arithmetic on a CPU (and, less so, on a GPU without FlashAttention):

* **attention** (``Qwen3VLVisionAttention``): for every implementation but FlashAttention it
  splits the packed sequence at ``cu_seqlens`` and calls attention once per image, so a batch of
  32 two-view samples makes 64 tiny SDPA calls per layer, forward and backward. When every image
  has the same number of patches the split is a reshape: one batched SDPA call over
  ``[num_images, heads, patches, head_dim]`` computes exactly the same attention.
* **patch embedding** (``Qwen3VLVisionPatchEmbed``): a ``Conv3d`` whose kernel equals its stride
  is a matrix product of the flattened patch rows with the flattened kernel; ``F.linear`` on the
  same weight does it without the convolution machinery (its backward was ~12% of a CPU step).
* **grid tensors** (``Qwen3VLVisionModel``): every forward rebuilds, from ``grid_thw``, the
  position-embedding interpolation taps, the rotary position ids (a Python loop over the images)
  and ``cu_seqlens``: ~3 ms of small ops per CPU step for 64 images, the same every step. When the
  backbone says its images are of one size (:func:`equal_size_images` with the grid), they are
  computed once per (count, grid, device) by transformers' own functions and handed to its
  forward through the precomputed-tensor keys it reads (``transformers.vision_utils``), so the
  values are the ones it would compute. Releases whose forward reads no such keys are left as they are.

:func:`fuse_vision_encoder` swaps these ``forward`` methods of a built model in place. No
parameter, buffer or state-dict key changes, so checkpoints are interchangeable both ways, and
the unequal-length case (or FlashAttention, already fused) falls back to transformers' own code.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import types

import torch
import torch.nn.functional as F
from torch import nn
from transformers.models.qwen3_vl import modeling_qwen3_vl as _qwen3_vl
from transformers.models.qwen3_vl.modeling_qwen3_vl import (
    Qwen3VLVisionAttention,
    Qwen3VLVisionModel,
    Qwen3VLVisionPatchEmbed,
    apply_rotary_pos_emb_vision,
)

__all__ = ["fuse_vision_encoder", "is_fused", "equal_size_images"]

_FUSED_ATTR = "_affordvla_fused"
_STATE_ATTR = "_affordvla_fused_state"


class _FusedState:
    """What the caller knows on the host about the next forward's images, shared by every fused
    attention of one encoder: ``equal_images`` = that many images, all of one size (``None``:
    unknown, so each layer checks ``cu_seqlens``, which on a GPU is a device read and, compiled,
    a graph break per block)."""

    def __init__(self) -> None:
        self.equal_images: int | None = None
        self.grid: tuple[int, int] | None = None  # (h, w) patches of each of those images, when known
        self.precomputed: dict[tuple, dict[str, object]] = {}


@contextlib.contextmanager
def equal_size_images(visual: nn.Module, count: int, grid: tuple[int, int] | None = None):
    """Within the block, the fused attentions of ``visual`` take it as known that the packed
    sequence holds ``count`` images of one size (the backbone's batches always do: one
    resolution per batch), so they read nothing back from the device; with ``grid`` (each
    image's (h, w) in patches) the encoder's grid tensors are reused from the first such forward.
    A no-op on an unfused encoder; a forward with another number of images still checks."""
    state = getattr(visual, _STATE_ATTR, None)
    if state is None:
        yield
        return
    old = state.equal_images, state.grid
    state.equal_images, state.grid = int(count), (tuple(int(x) for x in grid) if grid is not None else None)
    try:
        yield
    finally:
        state.equal_images, state.grid = old


#: the precomputed-tensor keys transformers' Qwen3-VL vision forward reads (transformers.vision_utils)
_GRID_KEYS = ("interp_indices", "interp_weights", "position_ids", "cu_seqlens", "max_seqlen")
_MAX_PRECOMPUTED = 8


@functools.lru_cache(maxsize=None)
def _reads_precomputed_grid_tensors() -> bool:
    """Whether this transformers' vision forward takes its grid tensors from its kwargs (5.2x: the
    ``get_vision_*(..., kwargs=kwargs)`` helpers); older releases compute them in methods of their own."""
    helpers = ("get_vision_interpolation_indices_and_weights", "get_vision_position_ids", "get_vision_attention_seqlens")
    if not all(hasattr(_qwen3_vl, h) for h in helpers):
        return False
    try:
        source = inspect.getsource(Qwen3VLVisionModel.forward)
    except (OSError, TypeError):  # pragma: no cover - no source shipped
        return False
    return all(f"{h}(" in source for h in helpers) and source.count("kwargs=kwargs") >= 3


def _grid_tensors(visual: nn.Module, grid_thw: torch.Tensor) -> dict[str, object]:
    """What ``Qwen3VLVisionModel.forward`` computes from ``grid_thw``, by the same functions and arguments."""
    indices, weights = _qwen3_vl.get_vision_interpolation_indices_and_weights(
        grid_thw, num_grid_per_side=visual.num_grid_per_side, mode=visual.interpolation_mode,
        align_corners=visual.interpolation_align_corners, spatial_merge_size=visual.config.spatial_merge_size)
    position_ids = _qwen3_vl.get_vision_position_ids(grid_thw, visual.spatial_merge_size)
    cu_seqlens, max_seqlen = _qwen3_vl.get_vision_attention_seqlens(grid_thw, visual.config)
    out = {"interp_indices": indices, "interp_weights": weights, "position_ids": position_ids, "cu_seqlens": cu_seqlens}
    if max_seqlen is not None:
        out["max_seqlen"] = max_seqlen
    return out


def _make_visual_forward(original):
    def forward(self, hidden_states, grid_thw, **kwargs):
        state = getattr(self, _STATE_ATTR)
        if state.grid is not None and state.equal_images == grid_thw.shape[0] and not any(k in kwargs for k in _GRID_KEYS):
            key = (state.equal_images, state.grid, grid_thw.device)
            pre = state.precomputed.get(key)
            if pre is None:
                if len(state.precomputed) >= _MAX_PRECOMPUTED:
                    state.precomputed.clear()
                pre = state.precomputed[key] = _grid_tensors(self, grid_thw)
            kwargs = {**kwargs, **pre}
        return original(hidden_states, grid_thw, **kwargs)

    return forward


def _patch_embed_forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
    w = self.proj.weight
    x = hidden_states.reshape(-1, w[0].numel()).to(w.dtype)
    return F.linear(x, w.reshape(w.shape[0], -1), self.proj.bias)


def _make_attention_forward(original):
    def forward(self, hidden_states, cu_seqlens, position_embeddings=None, max_seqlen=None, **kwargs):
        impl = getattr(self.config, "_attn_implementation", "sdpa")
        n = hidden_states.shape[0]
        lengths = cu_seqlens[1:] - cu_seqlens[:-1]
        m = lengths.numel()  # a shape: known on the host
        # The batched path is taken only for SDPA (or eager, which is the same maths) and images of
        # one size. cu_seqlens lives where grid_thw does (the GPU, for the backbone's batches), so
        # checking it is a device read per layer; the backbone says so on the host instead
        # (equal_size_images), and only a caller that did not say is checked.
        known = getattr(self, _STATE_ATTR).equal_images == m
        if impl not in ("sdpa", "eager") or m < 2 or (not known and bool((lengths != lengths[0]).any())):
            return original(hidden_states, cu_seqlens, position_embeddings=position_embeddings, max_seqlen=max_seqlen, **kwargs)
        per = n // m
        q, k, v = self.qkv(hidden_states).reshape(n, 3, self.num_heads, -1).permute(1, 0, 2, 3).unbind(0)
        cos, sin = position_embeddings
        q, k = apply_rotary_pos_emb_vision(q, k, cos, sin)
        # [n, H, d] -> [images, H, patches, d]
        q, k, v = (t.reshape(m, per, self.num_heads, -1).transpose(1, 2) for t in (q, k, v))
        out = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.attention_dropout if self.training else 0.0, scale=self.scaling
        )
        out = out.transpose(1, 2).reshape(n, -1)
        return self.proj(out)

    return forward


def fuse_vision_encoder(visual: nn.Module) -> int:
    """Swap the fused forwards into every vision attention, the patch embedding and (where this
    transformers reads precomputed grid tensors) the encoder itself of ``visual`` (a
    ``Qwen3VLVisionModel``). Idempotent; returns the number of modules changed."""
    changed = 0
    state = getattr(visual, _STATE_ATTR, None) or _FusedState()
    setattr(visual, _STATE_ATTR, state)
    for module in visual.modules():
        if getattr(module, _FUSED_ATTR, False):
            continue
        if isinstance(module, Qwen3VLVisionModel):
            if not _reads_precomputed_grid_tensors():
                continue
            setattr(module, _STATE_ATTR, state)
            module.forward = types.MethodType(_make_visual_forward(module.forward), module)
        elif isinstance(module, Qwen3VLVisionAttention):
            setattr(module, _STATE_ATTR, state)
            module.forward = types.MethodType(_make_attention_forward(module.forward), module)
        elif isinstance(module, Qwen3VLVisionPatchEmbed):
            proj = module.proj
            if tuple(proj.kernel_size) != tuple(proj.stride) or any(p != 0 for p in proj.padding):
                continue  # not a pure patchifying convolution: keep the convolution
            module.forward = types.MethodType(_patch_embed_forward, module)
        else:
            continue
        setattr(module, _FUSED_ATTR, True)
        changed += 1
    return changed


def is_fused(visual: nn.Module) -> bool:
    return any(getattr(m, _FUSED_ATTR, False) for m in visual.modules())

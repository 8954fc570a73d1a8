"""The Qwen3-VL backbone: one forward gives H_t, the <AFF> states A_t and pre-merger patch features P_t.

Built through transformers' ``Qwen3VLForConditionalGeneration`` either from an architecture
description (random init: the tiny/small presets, or the 4B architecture for dry runs) or from a
local directory (``local_files_only``; never a hub).

Sequence layout per sample (the chat format of Qwen3-VL)::

    <|im_start|>user\n [<|vision_start|> <|image_pad|>*T <|vision_end|>] * V  instruction <|im_end|>\n
    <|im_start|>assistant\n  <AFF>*(V*K)  <pad>...

The <AFF> queries sit after the instruction, in the assistant turn, view-major. Being last, they
attend to every image and text token, while no original token attends to them (causal
attention), so H_t is exactly the hidden states the same VLM gives without <AFF> tokens.
Their input embeddings are the learnable ``Q[k] + E[v]`` (shared queries + view embedding).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import nn
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration, PreTrainedTokenizerBase

from affordvla.models.fused_vision import equal_size_images
from affordvla.models.tokenizer import (
    AFF_TOKEN,
    IM_END,
    IM_START,
    IMAGE_PAD,
    VISION_END,
    VISION_START,
    special_token_ids,
)
from affordvla.models.vision_input import (
    VisionInputSpec,
    build_image_processor,
    merge_window_to_raster,
    patchify,
    preprocess_images,
)


@dataclass
class BackboneOutput:
    """``hidden`` [B, L, C_llm] (H_t at positions where ``hidden_mask``), ``hidden_mask`` [B, L] bool,
    ``aff_states`` [B, V, K, C_llm] (A_t) or None, ``patch_features`` [B, V, N, C_vis] (P_t, raster)."""

    hidden: torch.Tensor
    hidden_mask: torch.Tensor
    aff_states: torch.Tensor | None
    patch_features: torch.Tensor
    grid: tuple[int, int]


#: ``Qwen3VLConfig.text_config`` key -> the ``BackboneConfig`` field it is read from
TEXT_CONFIG_FIELDS = {
    "hidden_size": "text_hidden_size",
    "intermediate_size": "text_intermediate_size",
    "num_hidden_layers": "text_layers",
    "num_attention_heads": "text_heads",
    "num_key_value_heads": "text_kv_heads",
    "head_dim": "text_head_dim",
    "max_position_embeddings": "max_position_embeddings",
    "tie_word_embeddings": "tie_word_embeddings",
}
#: ``Qwen3VLConfig.vision_config`` key -> the ``BackboneConfig`` field it is read from
VISION_CONFIG_FIELDS = {
    "depth": "vision_depth",
    "hidden_size": "vision_hidden_size",
    "intermediate_size": "vision_intermediate_size",
    "num_heads": "vision_heads",
    "out_hidden_size": "text_hidden_size",
    "patch_size": "patch_size",
    "spatial_merge_size": "spatial_merge_size",
    "temporal_patch_size": "temporal_patch_size",
    "num_position_embeddings": "num_position_embeddings",
}


def build_qwen3vl_config(arch: dict[str, Any], token_ids: dict[str, int], vocab_size: int) -> Qwen3VLConfig:
    """A ``Qwen3VLConfig`` from the flat architecture fields of ``BackboneConfig``
    (:data:`TEXT_CONFIG_FIELDS`, :data:`VISION_CONFIG_FIELDS`, plus the rope and special tokens)."""
    head_dim = arch["text_head_dim"]
    mrope = list(arch["mrope_section"])
    if sum(mrope) != head_dim // 2:
        raise ValueError(f"backbone.mrope_section={mrope} must sum to text_head_dim/2={head_dim // 2}")
    depth = arch["vision_depth"]
    deepstack = list(arch["deepstack_visual_indexes"])
    if any(i < 0 or i >= depth for i in deepstack):
        raise ValueError(f"backbone.deepstack_visual_indexes={deepstack} must lie in [0, vision_depth={depth})")
    text = {key: arch[name] for key, name in TEXT_CONFIG_FIELDS.items()}
    text.update(
        vocab_size=vocab_size,
        rope_parameters={"rope_type": "default", "rope_theta": arch["rope_theta"], "mrope_section": mrope, "mrope_interleaved": True},
        pad_token_id=token_ids["<|endoftext|>"],
        bos_token_id=token_ids["<|im_start|>"],
        eos_token_id=token_ids["<|im_end|>"],
    )
    vision = {key: arch[name] for key, name in VISION_CONFIG_FIELDS.items()}
    vision["deepstack_visual_indexes"] = deepstack
    return Qwen3VLConfig(
        text_config=text,
        vision_config=vision,
        image_token_id=token_ids[IMAGE_PAD],
        video_token_id=token_ids["<|video_pad|>"],
        vision_start_token_id=token_ids[VISION_START],
        vision_end_token_id=token_ids[VISION_END],
        tie_word_embeddings=arch["tie_word_embeddings"],
    )


def load_qwen3vl_local(path: str | Path, attn_implementation: str, dtype: torch.dtype) -> Qwen3VLForConditionalGeneration:
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"backbone.pretrained_path={str(path)!r} has no config.json; point it at a local folder saved by "
            "save_pretrained (e.g. a downloaded Qwen3-VL-4B-Instruct snapshot)"
        )
    return Qwen3VLForConditionalGeneration.from_pretrained(
        str(path), local_files_only=True, attn_implementation=attn_implementation, dtype=dtype
    )


class Qwen3VLBackbone(nn.Module):
    """Wraps a Qwen3-VL model; builds the multimodal sequence and returns H_t, A_t and P_t in one pass."""

    def __init__(
        self,
        model: Qwen3VLForConditionalGeneration,
        tokenizer: PreTrainedTokenizerBase,
        vision: VisionInputSpec,
        num_views: int,
        num_aff_queries: int,
    ) -> None:
        super().__init__()
        vcfg = model.config.vision_config
        if vcfg.patch_size != vision.patch_size or vcfg.spatial_merge_size != vision.merge_size:
            raise ValueError(
                f"image spec (patch {vision.patch_size}, merge {vision.merge_size}) disagrees with the model "
                f"(patch {vcfg.patch_size}, merge {vcfg.spatial_merge_size})"
            )
        self.model = model
        self.tokenizer = tokenizer
        self.vision = vision
        self.num_views = num_views
        self.num_aff_queries = num_aff_queries
        #: ids of the parameters never trained (LoRA base weights, a frozen vision encoder): set by
        #: :meth:`freeze`; the policy leaves them out of every parameter group
        self.always_frozen_ids: set[int] = set()
        self.ids = special_token_ids(tokenizer)
        self.llm_dim = model.config.text_config.hidden_size
        self.vis_dim = vcfg.hidden_size
        emb_rows = model.get_input_embeddings().weight.shape[0]
        if max(self.ids.values()) >= emb_rows:
            model.resize_token_embeddings(len(tokenizer))
        if num_aff_queries > 0:
            # Q[k] (shared) + E[v] (view-aware): the <AFF> input embeddings.
            std = model.config.text_config.initializer_range
            self.aff_queries = nn.Parameter(torch.randn(num_aff_queries, self.llm_dim) * std)
            self.view_embed = nn.Parameter(torch.zeros(num_views, self.llm_dim))
        # transformers releases differ: newer ones return the vision output (pre-merger
        # ``last_hidden_state``) with the model output; for older ones a pre-hook on the merger
        # captures the same tensor inside the same forward. Either way: one vision pass.
        self._captured: torch.Tensor | None = None
        self.visual.merger.register_forward_pre_hook(self._capture_pre_merger)
        self._rope_takes_token_types = "mm_token_type_ids" in inspect.signature(model.model.get_rope_index).parameters
        self._prefix = tokenizer(f"{IM_START}user\n", add_special_tokens=False).input_ids
        self._suffix = tokenizer(f"{IM_END}\n{IM_START}assistant\n", add_special_tokens=False).input_ids
        self._token_cache: dict[str, list[int]] = {}  # instruction -> token ids (instructions repeat)

    def freeze(self, params: Sequence[nn.Parameter]) -> None:
        """Never train ``params`` (requires_grad off, listed in :attr:`always_frozen_ids`)."""
        for p in params:
            p.requires_grad_(False)
        self.always_frozen_ids.update(id(p) for p in params)

    def _capture_pre_merger(self, module: nn.Module, args: tuple) -> None:
        self._captured = args[0]

    def save_pretrained(self, path: str | Path) -> None:
        """Write a complete local Qwen3-VL folder (weights, tokenizer, image processor) that
        ``backbone.pretrained_path`` loads. The <AFF> queries live in affordvla checkpoints."""
        self.model.save_pretrained(str(path))
        self.tokenizer.save_pretrained(str(path))
        build_image_processor(self.vision).save_pretrained(str(path))

    @property
    def language_model(self) -> nn.Module:
        return self.model.model.language_model

    @property
    def visual(self) -> nn.Module:
        return self.model.model.visual

    def build_input_ids(self, instructions: Sequence[str], device: torch.device,
                        return_lengths: bool = False) -> tuple[torch.Tensor, ...]:
        """Token ids [B, L] (right-padded) and attention mask [B, L] for the layout in the module doc
        (and, with ``return_lengths``, each row's length as host ints)."""
        n_img = self.vision.num_llm_tokens
        view_block = [self.ids[VISION_START]] + [self.ids[IMAGE_PAD]] * n_img + [self.ids[VISION_END]]
        aff = [self.ids[AFF_TOKEN]] * (self.num_views * self.num_aff_queries)
        rows = []
        for text in instructions:
            if not isinstance(text, str) or not text.strip():
                raise ValueError(f"instruction must be a non-empty string, got {text!r}")
            words = self._tokenize(text)
            rows.append(self._prefix + view_block * self.num_views + words + self._suffix + aff)
        length = max(len(r) for r in rows)
        pad = self.ids["<|endoftext|>"]
        ids = torch.full((len(rows), length), pad, dtype=torch.long)
        mask = torch.zeros((len(rows), length), dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
            mask[i, : len(r)] = 1
        if return_lengths:
            return ids.to(device), mask.to(device), [len(r) for r in rows]
        return ids.to(device), mask.to(device)

    def row_length(self, instruction: str) -> int:
        """The unpadded sequence length of a sample with this instruction (the layout above)."""
        n_img = self.vision.num_llm_tokens
        return (len(self._prefix) + self.num_views * (n_img + 2) + len(self._tokenize(instruction)) + len(self._suffix)
                + self.num_views * self.num_aff_queries)

    def _rope_positions(self, input_ids, attention_mask, mm_token_type_ids, grid_thw, views: int) -> torch.Tensor:
        """3D M-RoPE position ids [3, B, L] from transformers' ``get_rope_index``, computed once per
        distinct row: a row's positions depend only on its own ids and mask (right padding) and
        its images' grids, which are the same for every image here. transformers loops over the
        batch in Python, so a batch of 32 samples with 3 instructions costs 3 rows, not 32."""
        uniq, inverse = torch.unique(input_ids, dim=0, return_inverse=True)
        # one representative per distinct row (any occurrence: they are identical)
        first = torch.zeros(len(uniq), dtype=torch.long, device=input_ids.device)
        first.scatter_(0, inverse, torch.arange(len(input_ids), device=input_ids.device))
        kw = dict(image_grid_thw=grid_thw[: len(uniq) * views], attention_mask=attention_mask[first])
        if self._rope_takes_token_types:
            kw["mm_token_type_ids"] = mm_token_type_ids[first]
        position_ids, _ = self.model.model.get_rope_index(input_ids[first], **kw)
        return position_ids[:, inverse]

    def _tokenize(self, text: str) -> list[int]:
        ids = self._token_cache.get(text)
        if ids is None:
            if len(self._token_cache) >= 4096:
                self._token_cache.clear()
            ids = self._token_cache[text] = list(self.tokenizer(text, add_special_tokens=False).input_ids)
        return ids

    def pixel_values(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[M, 3, H, W]`` images -> the vision encoder's (``pixel_values``, ``grid_thw``): resized,
        normalised, each repeated over the temporal patch and cut into merge-window-ordered patch
        rows. Its own method so that ``trainer.compile`` (part ``vision``) fuses these elementwise
        steps and the patch permutation into one kernel (the same values, bit for bit)."""
        pixels = preprocess_images(images, self.vision).to(self.visual.dtype)
        return patchify(pixels, self.vision)

    def forward(self, images: torch.Tensor, instructions: Sequence[str]) -> BackboneOutput:
        """``images`` [B, V, 3, H, W] uint8 or float in [0, 1]; ``instructions`` B strings."""
        if images.ndim != 5 or images.shape[1] != self.num_views:
            raise ValueError(f"images must be [B, V={self.num_views}, 3, H, W], got {tuple(images.shape)}")
        b, v = images.shape[:2]
        if len(instructions) != b:
            raise ValueError(f"got {len(instructions)} instructions for a batch of {b}")
        device = images.device
        pixel_values, grid_thw = self.pixel_values(images.flatten(0, 1))
        # ids, mask and M-RoPE positions are made on the host (transformers' get_rope_index loops
        # over rows with .tolist(): on device tensors, a sync per row) and copied over once
        cpu = torch.device("cpu")
        ids_cpu, mask_cpu, lengths = self.build_input_ids(instructions, cpu, return_lengths=True)
        grid_cpu = torch.tensor([[1, *self.vision.grid]] * (b * v), dtype=torch.long)
        position_ids = self._rope_positions(ids_cpu, mask_cpu, (ids_cpu == self.ids[IMAGE_PAD]).int(), grid_cpu, v)
        input_ids, attention_mask = ids_cpu.to(device, non_blocking=True), mask_cpu.to(device, non_blocking=True)
        position_ids = position_ids.to(device, non_blocking=True)
        embeds = self.model.get_input_embeddings()(input_ids)
        is_aff = input_ids == self.ids[AFF_TOKEN]
        n_aff = v * self.num_aff_queries
        if n_aff:
            # the <AFF> rows sit at the end of each row, positions known on the host: an index
            # write and gather, no boolean-mask gather (which reads the mask back: a device sync)
            aff_cols = (torch.tensor(lengths)[:, None] - n_aff + torch.arange(n_aff)[None]).to(device, non_blocking=True)
            aff_rows = torch.arange(b, device=device)[:, None].expand(b, n_aff)
            q = (self.view_embed[:, None, :] + self.aff_queries[None, :, :]).reshape(-1, self.llm_dim)
            embeds = embeds.index_put((aff_rows, aff_cols), q.to(embeds.dtype)[None].expand(b, -1, -1))
        # One pass: the model runs the vision encoder itself and returns its pre-merger output.
        # With inputs_embeds, transformers finds the image slots by matching the <|image_pad|>
        # embedding row and checks that their count equals the number of image features.
        # one resolution per batch: no device read per layer, the grid tensors built once
        with equal_size_images(self.visual, b * v, self.vision.grid):
            out = self.model.model(
                inputs_embeds=embeds,
                attention_mask=attention_mask,
                position_ids=position_ids,
                pixel_values=pixel_values,
                image_grid_thw=grid_thw,
                use_cache=False,
            )
        hidden = out.last_hidden_state
        gh, gw = self.vision.grid
        captured, self._captured = self._captured, None
        image_outputs = getattr(out, "image_outputs", None)
        pre_merger = image_outputs.last_hidden_state if image_outputs is not None else captured
        if pre_merger is None:
            raise RuntimeError("the vision encoder's pre-merger features were not captured")
        patches = pre_merger.reshape(b, v, gh * gw, self.vis_dim)
        patches = merge_window_to_raster(patches, (gh, gw), self.vision.merge_size)
        aff_states = None
        if n_aff:
            aff_states = hidden[aff_rows, aff_cols].reshape(b, v, self.num_aff_queries, self.llm_dim)
        hidden_mask = attention_mask.bool() & ~is_aff
        return BackboneOutput(hidden=hidden, hidden_mask=hidden_mask, aff_states=aff_states, patch_features=patches,
                              grid=(gh, gw))

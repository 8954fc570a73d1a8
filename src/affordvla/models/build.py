"""Config -> the policy: the only place that turns the method's config names into modules
(backbone, <AFF> queries, affordance head, pooling, affordance source, action head), and the
policy metadata stored in every checkpoint. No Lightning: inference builds policies with it."""

from __future__ import annotations

from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from transformers import Qwen3VLForConditionalGeneration

from affordvla.config.schema import BACKBONE_DTYPES
from affordvla.errors import ConfigError
from affordvla.data.normalize import Normalizer
from affordvla.models.action_head import FlowMatchingActionHead
from affordvla.models.affordance_head import TwoWayAffordanceDecoder
from affordvla.models.affordance_source import build_affordance_source
from affordvla.models.backbone import Qwen3VLBackbone, build_qwen3vl_config, load_qwen3vl_local
from affordvla.models.fused_vision import fuse_vision_encoder
from affordvla.models.policy import AffordVLAPolicy
from affordvla.models.pooling import AffordanceEmbedder
from affordvla.models.vision_input import VisionInputSpec, check_processor_config
from affordvla.models.tokenizer import build_offline_tokenizer, load_local_tokenizer, special_token_ids, tokenizer_fingerprint

#: backbone.dtype -> the torch dtype of the same name
_DTYPES = {name: getattr(torch, name) for name in BACKBONE_DTYPES}


def build_backbone(cfg: DictConfig, num_aff_queries: int) -> Qwen3VLBackbone:
    bb = cfg.backbone
    dtype = _DTYPES[bb.dtype]
    if bb.pretrained_path:
        check_processor_config(bb.pretrained_path, vision_spec(cfg))
        tok = load_local_tokenizer(bb.pretrained_path)
        model = load_qwen3vl_local(bb.pretrained_path, bb.attn_implementation, dtype)
    else:
        tok = build_offline_tokenizer(bb.tokenizer_vocab_size)
        arch = OmegaConf.to_container(bb, resolve=True)
        qcfg = build_qwen3vl_config(arch, special_token_ids(tok), max(len(tok), int(bb.embedding_rows or 0)))
        qcfg._attn_implementation = bb.attn_implementation
        model = Qwen3VLForConditionalGeneration(qcfg).to(dtype)
    if bb.fused_vision:
        fuse_vision_encoder(model.model.visual)
    if bb.gradient_checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    backbone = Qwen3VLBackbone(model, tok, vision_spec(cfg), num_views=len(cfg.data.views), num_aff_queries=num_aff_queries)
    always_frozen: list[torch.nn.Parameter] = []
    if bb.lora.enabled:
        # lazy: peft (+0.18 s) is for LoRA backbones only; loading a policy without LoRA never imports it
        from peft import LoraConfig, inject_adapter_in_model

        lcfg = LoraConfig(r=bb.lora.r, lora_alpha=bb.lora.alpha, lora_dropout=bb.lora.dropout, target_modules=list(bb.lora.target_modules))
        inject_adapter_in_model(lcfg, backbone.model.model.language_model)
        always_frozen += [p for n, p in backbone.model.named_parameters() if "lora_" not in n]
    if bb.freeze_vision_encoder:
        always_frozen += list(backbone.visual.parameters())
    backbone.freeze(always_frozen)
    return backbone


def build_policy(cfg: DictConfig, stats: dict[str, Any]) -> AffordVLAPolicy:
    """The whole Afford-VLA policy from a validated config and normalisation stats."""
    source = build_affordance_source(cfg.affordance)
    k_aff = cfg.affordance_head.num_queries if source.has_head else 0
    backbone = build_backbone(cfg, k_aff)
    head = None
    if source.has_head:
        head = TwoWayAffordanceDecoder(cfg.affordance_head, query_dim=backbone.llm_dim, patch_dim=backbone.vis_dim)
    embedder = None
    if source.conditions_action:
        embedder = AffordanceEmbedder(cfg.pooling, vis_dim=backbone.vis_dim, llm_dim=backbone.llm_dim,
                                      grid=backbone.vision.grid)
    ah = cfg.action_head
    action_head = FlowMatchingActionHead(ah, cond_dim=backbone.llm_dim)
    normalizer = Normalizer.from_stats(stats, cfg.data.normalization)
    if normalizer.action.dim != ah.action_dim or normalizer.state.dim != ah.state_dim:
        raise ValueError(
            f"normalization stats have action dim {normalizer.action.dim} / state dim {normalizer.state.dim}, "
            f"config action_head.action_dim={ah.action_dim} / state_dim={ah.state_dim}"
        )
    return AffordVLAPolicy(
        backbone=backbone,
        action_head=action_head,
        source=source,
        affordance_head=head,
        embedder=embedder,
        normalizer=normalizer,
        view_names=list(cfg.data.views),
    )


def checkpoint_meta(cfg: DictConfig, policy: AffordVLAPolicy) -> dict[str, Any]:
    return {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "tokenizer_fingerprint": tokenizer_fingerprint(policy.backbone.tokenizer),
        "view_names": list(policy.view_names),
        "format_version": 1,
    }


__all__ = ["build_policy", "checkpoint_meta", "build_backbone", "vision_spec", "CHECKPOINT_KEY"]


def vision_spec(cfg: DictConfig) -> VisionInputSpec:
    bb = cfg.backbone
    try:
        return VisionInputSpec(
            resize_to=tuple(bb.image.resize_to),
            patch_size=bb.patch_size,
            merge_size=bb.spatial_merge_size,
            temporal_patch_size=bb.temporal_patch_size,
            image_mean=tuple(bb.image.mean),
            image_std=tuple(bb.image.std),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


CHECKPOINT_KEY = "affordvla"
#: the checkpoint key of the weights' moving average (optim.ema; affordvla.training.ema writes it)
EMA_KEY = "affordvla_ema"

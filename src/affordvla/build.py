"""Config -> built parts. The only place that turns config names into objects."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from affordvla.config.validate import validate, vision_spec
from affordvla.data.normalize import Normalizer
from affordvla.models.action_head import FlowMatchingActionHead
from affordvla.models.affordance_head import TwoWayAffordanceDecoder
from affordvla.models.affordance_source import build_affordance_source
from affordvla.models.backbone import Qwen3VLBackbone, build_qwen3vl_config, load_qwen3vl_local
from affordvla.models.policy import AffordVLAPolicy
from affordvla.models.pooling import AffordanceEmbedder, build_pooling
from affordvla.models.vision_input import check_processor_config
from affordvla.models.tokenizer import build_offline_tokenizer, load_local_tokenizer, special_token_ids, tokenizer_fingerprint

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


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
        qcfg = build_qwen3vl_config(arch, special_token_ids(tok), len(tok))
        qcfg._attn_implementation = bb.attn_implementation
        from transformers import Qwen3VLForConditionalGeneration

        model = Qwen3VLForConditionalGeneration(qcfg).to(dtype)
    if bb.fused_vision:
        from affordvla.models.fused_vision import fuse_vision_encoder

        fuse_vision_encoder(model.model.visual)
    if bb.gradient_checkpointing:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    backbone = Qwen3VLBackbone(model, tok, vision_spec(cfg), num_views=len(cfg.data.views), num_aff_queries=num_aff_queries)
    always_frozen: list[torch.nn.Parameter] = []
    if bb.lora.enabled:
        from peft import LoraConfig, inject_adapter_in_model

        lcfg = LoraConfig(r=bb.lora.r, lora_alpha=bb.lora.alpha, lora_dropout=bb.lora.dropout, target_modules=list(bb.lora.target_modules))
        inject_adapter_in_model(lcfg, backbone.model.model.language_model)
        always_frozen += [p for n, p in backbone.model.named_parameters() if "lora_" not in n]
    if bb.freeze_vision_encoder:
        always_frozen += list(backbone.visual.parameters())
    for p in always_frozen:
        p.requires_grad_(False)
    backbone.always_frozen_ids = {id(p) for p in always_frozen}
    return backbone


def build_policy(cfg: DictConfig, stats: dict[str, Any]) -> AffordVLAPolicy:
    """The whole Afford-VLA policy from a validated config and normalisation stats."""
    source = build_affordance_source(cfg.affordance.source, cfg.affordance.mask_key, cfg.affordance.segmenter)
    k_aff = cfg.affordance_head.num_queries if source.has_head else 0
    backbone = build_backbone(cfg, k_aff)
    head = None
    if source.has_head:
        h = cfg.affordance_head
        head = TwoWayAffordanceDecoder(
            query_dim=backbone.llm_dim, patch_dim=backbone.vis_dim, dim=h.dim, num_layers=h.num_layers, num_heads=h.num_heads, mlp_dim=h.mlp_dim
        )
    embedder = None
    if source.conditions_action:
        p = cfg.pooling
        kwargs = {"hard": dict(threshold=p.threshold), "soft": dict(normalization=p.normalization, tau=p.tau), "topk_st": dict(k=p.k, tau=p.tau)}
        embedder = AffordanceEmbedder(pooling=build_pooling(p.name, **kwargs.get(p.name, {})), vis_dim=backbone.vis_dim,
                                      llm_dim=backbone.llm_dim, grid=backbone.vision.grid,
                                      position_frequencies=p.position_frequencies,
                                      position_weights=p.position_weights)
    ah = cfg.action_head
    action_head = FlowMatchingActionHead(
        cond_dim=backbone.llm_dim,
        state_dim=ah.state_dim,
        action_dim=ah.action_dim,
        chunk_size=ah.chunk_size,
        hidden_dim=ah.hidden_dim,
        num_layers=ah.num_layers,
        num_heads=ah.num_heads,
        output_dim=ah.output_dim,
        num_future_tokens=ah.num_future_tokens,
        num_inference_steps=ah.num_inference_steps,
        repeated_diffusion_steps=ah.repeated_diffusion_steps,
        noise_beta_alpha=ah.noise_beta_alpha,
        noise_beta_beta=ah.noise_beta_beta,
        noise_s=ah.noise_s,
        num_timestep_buckets=ah.num_timestep_buckets,
        dropout=ah.dropout,
        block=ah.block,
    )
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


def build_loggers(cfg: DictConfig, run_dir: Path, resume: dict[str, Any] | None = None) -> list:
    """The configured logger. ``resume`` (:func:`affordvla.training.resume.stored_run_info` of the
    checkpoint being resumed): the CSV log continues after the checkpoint's step, wandb reopens its run id."""
    from lightning.pytorch import loggers as pl_loggers

    name = cfg.logger.name
    if name == "none":
        return []
    resume = resume or {}
    if name == "csv":
        from affordvla.training.loggers import ResumableCSVLogger

        return [ResumableCSVLogger(save_dir=str(run_dir), name="logs", version="", resume_step=resume.get("global_step"))]
    if name == "tensorboard":
        return [pl_loggers.TensorBoardLogger(save_dir=str(run_dir), name="tb", version="")]
    import os

    offline = (not wandb_logged_in()) if cfg.logger.offline is None else bool(cfg.logger.offline)
    os.environ.setdefault("WANDB_DIR", str(run_dir))
    run_id = (resume.get("logger_ids") or {}).get("WandbLogger")
    extra: dict[str, Any] = {"id": run_id, "resume": "allow"} if run_id else {}
    if cfg.logger.entity:
        extra["entity"] = cfg.logger.entity
    return [
        pl_loggers.WandbLogger(
            project=cfg.logger.project,
            name=cfg.name,
            save_dir=str(run_dir),
            offline=offline,
            tags=list(cfg.logger.tags),
            group=cfg.logger.group or None,
            config=OmegaConf.to_container(cfg, resolve=True),
            log_model=False,
            **extra,
        )
    ]


def wandb_logged_in() -> bool:
    """A wandb API key in the environment or a ``wandb login`` entry in ~/.netrc."""
    import os

    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    try:
        return "wandb" in netrc.read_text()
    except OSError:
        return False


def build_callbacks(cfg: DictConfig, run_dir: Path, checkpointing: bool = True) -> list:
    from lightning.pytorch.callbacks import LearningRateMonitor

    from affordvla.training.resume import StepCheckpoint

    cb = cfg.callbacks
    callbacks: list = []
    if checkpointing:
        callbacks.append(StepCheckpoint(
            dirpath=str(run_dir / "checkpoints"),
            filename="step{step:07d}",
            auto_insert_metric_name=False,
            every_n_train_steps=cb.checkpoint_every_n_steps,
            save_last=cb.save_last,
            save_top_k=cb.save_top_k,
        ))
    if cb.lr_monitor and cfg.logger.name != "none":
        callbacks.append(LearningRateMonitor(logging_interval="step"))  # one curve per param group (part)
    if cfg.logger.log_images and cfg.logger.name in ("wandb", "tensorboard"):
        from affordvla.training.image_logger import MaskImageLogger

        callbacks.append(MaskImageLogger())
    from affordvla.training.progress import PhaseTimer, StageProgressBar

    from affordvla.training.resume import ExactResume

    callbacks.append(ExactResume())
    callbacks.append(PhaseTimer(run_dir))
    if cfg.trainer.enable_progress_bar:
        callbacks.append(StageProgressBar())
    if cb.sim_eval.enabled:
        from affordvla.training.sim_eval import SimEvalCallback

        callbacks.append(SimEvalCallback.from_config(cb.sim_eval, run_dir))
    return callbacks


def build_trainer(cfg: DictConfig, run_dir: Path, extra_callbacks: tuple = (), checkpointing: bool = True,
                  resume: dict[str, Any] | None = None, **overrides):
    """A Lightning Trainer from ``cfg.trainer``; ``extra_callbacks`` are appended to the configured ones."""
    import lightning as L

    t = cfg.trainer
    strategy: Any = t.strategy
    plugins: list = []
    if strategy == "deepspeed":
        from affordvla.training.strategies import build_deepspeed_strategy

        strategy = build_deepspeed_strategy(t)  # DeepSpeed writes its own (atomic, see there) checkpoint folders
    else:
        from affordvla.training.resume import AtomicCheckpointIO

        plugins.append(AtomicCheckpointIO())
        if isinstance(strategy, str) and strategy.startswith("ddp") and any(st.freeze for st in cfg.schedule.stages):
            # stages freeze parts after DDP wraps the model: frozen parameters get no gradient
            from lightning.pytorch.strategies import DDPStrategy

            start = "spawn" if "spawn" in strategy else "popen"
            strategy = DDPStrategy(find_unused_parameters=True, start_method=start)
    kwargs: dict[str, Any] = dict(
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=strategy,
        precision=t.precision,
        max_steps=t.max_steps,
        fast_dev_run=t.fast_dev_run if t.fast_dev_run else False,
        log_every_n_steps=t.log_every_n_steps,
        val_check_interval=t.val_check_interval,
        check_val_every_n_epoch=None if t.val_check_interval else 1,
        limit_val_batches=None if t.limit_val_batches == 1.0 else t.limit_val_batches,
        num_sanity_val_steps=t.num_sanity_val_steps,
        accumulate_grad_batches=t.accumulate_grad_batches,
        gradient_clip_val=t.gradient_clip_val,
        deterministic=t.deterministic,
        enable_progress_bar=t.enable_progress_bar,
        benchmark=t.benchmark,
        default_root_dir=str(run_dir),
        logger=build_loggers(cfg, run_dir, resume) or False,
        callbacks=build_callbacks(cfg, run_dir, checkpointing) + list(extra_callbacks),
        enable_checkpointing=checkpointing,
        enable_model_summary=False,
        plugins=plugins or None,
        # the data loaders split and resume their own order across ranks (affordvla.data.sampler)
        use_distributed_sampler=False,
    )
    kwargs.update(overrides)
    return L.Trainer(**kwargs)


__all__ = ["validate", "build_policy", "build_trainer", "checkpoint_meta", "build_backbone"]

"""Checks of the config's own values: each section's invariants, declared once.

Each function checks one section (or one concern of the whole config) and raises
:class:`~affordvla.errors.ConfigError` naming the key, the offending value and what would fix it.
Only values are read here: checks that need the registered components, the model's vision spec,
the resolved schedule or the data live in :mod:`affordvla.training.checks`
(:func:`~affordvla.training.checks.check_fit_config` runs all of them, in order). The components
call their section's check themselves (:class:`~affordvla.models.action_head.FlowMatchingActionHead`
runs :func:`check_action_head`), so a part built from Python without Hydra is checked by the same
code; ``key`` prefixes the messages (the section's place in the fit config).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from affordvla.config.schema import (
    ACTION_HEAD_BLOCKS,
    ATTN_IMPLEMENTATIONS,
    BACKBONE_DTYPES,
    COMPILE_MODES,
    COMPILE_PARTS,
    DATA_CACHES,
    LOGGERS,
    NORMALIZATION_MODES,
    NORMALIZATION_STATS,
    RESUME_MODES,
    check_pooling,  # noqa: F401  (declared with the pooling classes; the components import it from here)
)
from affordvla.config.options import choice
from affordvla.errors import ConfigError


def at_scale(cfg: Any, message: str) -> str:
    """A missing-weights or missing-data error, with the scale's way out (scale=paper: ``scale=cpu``)."""
    scale = cfg.get("scale")
    if scale is None or not scale.fallback:
        return message
    return f"{message} (scale={scale.name}; {scale.fallback})"


def check_run(cfg: Any) -> None:
    """The top-level choices, where to resume from, and the trainer's strategy and precision."""
    choice("backbone.dtype", cfg.backbone.dtype, BACKBONE_DTYPES)
    choice("backbone.attn_implementation", cfg.backbone.attn_implementation, ATTN_IMPLEMENTATIONS)
    choice("logger.name", cfg.logger.name, LOGGERS)
    choice("resume.mode", cfg.resume.mode, RESUME_MODES)
    if cfg.trainer.skip_nonfinite_steps < 0:
        raise ConfigError(f"trainer.skip_nonfinite_steps={cfg.trainer.skip_nonfinite_steps} must be >= 0 (0: stop at the first "
                          "non-finite loss or gradient)")
    if cfg.resume.mode == "auto" and cfg.ckpt_path:
        raise ConfigError(f"resume=auto and ckpt_path={cfg.ckpt_path!r} both say where to resume from; set only one")
    if cfg.ckpt_path and not Path(cfg.ckpt_path).exists():
        raise ConfigError(f"ckpt_path={cfg.ckpt_path!r} does not exist (resume needs a checkpoint written by affordvla.fit)")
    if cfg.ckpt_path and Path(cfg.ckpt_path).is_file():
        import zipfile

        if not zipfile.is_zipfile(cfg.ckpt_path):  # torch.save writes a zip: its central directory is at the end
            raise ConfigError(f"ckpt_path={cfg.ckpt_path!r} is not a readable checkpoint ({Path(cfg.ckpt_path).stat().st_size} "
                              "bytes, no zip directory: truncated, or not a checkpoint); resume from another one "
                              "(checkpoints/last.ckpt or an earlier step)")
    t = cfg.trainer
    if t.strategy.startswith("deepspeed"):
        if t.strategy != "deepspeed":
            raise ConfigError(f"trainer.strategy={t.strategy!r}: use trainer.strategy=deepspeed with trainer.deepspeed.stage "
                              "(or trainer=deepspeed_zero2)")
        choice("trainer.deepspeed.stage", t.deepspeed.stage, (1, 2))
        if t.precision not in ("32-true", "32", "bf16-mixed", "16-mixed"):
            raise ConfigError(f"trainer.precision={t.precision!r} with DeepSpeed: use bf16-mixed or 32-true")
        if t.accelerator == "cpu" and t.precision == "16-mixed":
            raise ConfigError("trainer.precision='16-mixed' on CPU: DeepSpeed's CPU path has no fp16; use bf16-mixed "
                              "(bf16 weights, as on a GPU; ~2.5x slower than 32-true here) or 32-true")
    if t.accumulate_grad_batches < 1:
        raise ConfigError(f"trainer.accumulate_grad_batches={t.accumulate_grad_batches} must be >= 1")


def check_backbone(cfg: Any) -> None:
    """The backbone's weights, its architecture fields, and a bf16 VLM that would train without a
    fp32 master copy. (The image size against the patch grid: the vision spec, in training.checks.)"""
    bb = cfg.backbone
    if bb.pretrained_path is None and not bb.allow_random_init:
        raise ConfigError(at_scale(cfg,
            f"backbone={bb.preset} needs weights: set backbone.pretrained_path to a local Qwen3-VL folder "
            "(or env AFFORDVLA_QWEN3VL_4B), or backbone.allow_random_init=true for a random-init dry run"
        ))
    if bb.text_head_dim % 2 or sum(bb.mrope_section) != bb.text_head_dim // 2:
        raise ConfigError(f"backbone.mrope_section={list(bb.mrope_section)} must sum to text_head_dim/2={bb.text_head_dim // 2}")
    if bb.text_heads % bb.text_kv_heads:
        raise ConfigError(f"backbone.text_heads={bb.text_heads} must be a multiple of text_kv_heads={bb.text_kv_heads}")
    bad_ds = [i for i in bb.deepstack_visual_indexes if not 0 <= i < bb.vision_depth]
    if bad_ds:
        raise ConfigError(f"backbone.deepstack_visual_indexes={list(bb.deepstack_visual_indexes)} must lie in [0, vision_depth={bb.vision_depth})")
    if bb.dtype != "float32" and not bb.lora.enabled and not cfg.trainer.fast_dev_run:
        trains_vlm = any("vlm" not in st.freeze for st in cfg.schedule.stages)
        if trains_vlm:
            raise ConfigError(
                f"backbone.dtype={bb.dtype} would train the VLM's {bb.dtype} weights with no fp32 master copy (updates "
                "below bf16 resolution are lost); keep backbone.dtype=float32 with trainer.precision=bf16-mixed, or "
                "enable backbone.lora, or freeze vlm in every stage"
            )


#: action-head keys that count something (>= 1)
_ACTION_HEAD_COUNTS = ("state_dim", "action_dim", "chunk_size", "hidden_dim", "num_layers", "num_heads", "output_dim",
                       "num_inference_steps", "repeated_diffusion_steps", "num_timestep_buckets")


def check_noise_scale(value: Any, key: str = "noise_scale") -> None:
    """The flow's starting-noise scale (``action_head.noise_scale``, or an evaluate/serve override:
    None there means the checkpoint's)."""
    if value is not None and not 0.0 <= float(value) <= 1.0:
        raise ConfigError(f"{key}={value}: must be in [0, 1] (1: the N(0, I) the flow was trained from"
                          + ("" if key.startswith("action_head") else "; null: the checkpoint's action_head.noise_scale")
                          + ")")


def check_action_head(ah: Any, key: str = "action_head") -> None:
    """The flow-matching DiT's section (:class:`~affordvla.config.schema.ActionHeadConfig`)."""
    choice(f"{key}.block", ah.block, ACTION_HEAD_BLOCKS)
    for name in _ACTION_HEAD_COUNTS:
        if int(getattr(ah, name)) < 1:
            raise ConfigError(f"{key}.{name}={getattr(ah, name)} must be >= 1")
    if ah.num_future_tokens < 0:
        raise ConfigError(f"{key}.num_future_tokens={ah.num_future_tokens} must be >= 0")
    if ah.hidden_dim % ah.num_heads:
        raise ConfigError(f"{key}.hidden_dim={ah.hidden_dim} must be divisible by {key}.num_heads={ah.num_heads}")
    check_noise_scale(ah.noise_scale, f"{key}.noise_scale")
    if ah.noise_beta_alpha <= 0 or ah.noise_beta_beta <= 0:
        raise ConfigError(f"{key}.noise_beta_alpha={ah.noise_beta_alpha} and {key}.noise_beta_beta={ah.noise_beta_beta} "
                          "must be > 0")
    if not 0.0 < ah.noise_s <= 1.0:
        raise ConfigError(f"{key}.noise_s={ah.noise_s} must lie in (0, 1]")
    if not 0.0 <= ah.dropout < 1.0:
        raise ConfigError(f"{key}.dropout={ah.dropout} must lie in [0, 1)")


def check_affordance_head(head: Any, key: str = "affordance_head") -> None:
    """The two-way decoder's section (:class:`~affordvla.config.schema.AffordanceHeadConfig`)."""
    if head.dim % head.num_heads:
        raise ConfigError(f"{key}.dim={head.dim} must be divisible by {key}.num_heads={head.num_heads}")
    if head.dim % 4:
        raise ConfigError(f"{key}.dim={head.dim} must be divisible by 4 (2D sin-cos position embedding)")
    if head.num_layers < 0:
        raise ConfigError(f"{key}.num_layers={head.num_layers} must be >= 0")


def check_optim(cfg: Any) -> None:
    """The optimizer's warmup, fused/foreach and EMA keys, and what trainer.compile compiles."""
    if cfg.optim.warmup_steps is not None and cfg.optim.warmup_ratio is not None:
        raise ConfigError("set optim.warmup_steps or optim.warmup_ratio, not both (null the other)")
    bad = [p for p in cfg.trainer.compile if p not in COMPILE_PARTS]
    if bad:
        raise ConfigError(f"trainer.compile={list(cfg.trainer.compile)}: unknown part(s) {bad}; valid: {', '.join(COMPILE_PARTS)}")
    if cfg.trainer.compile_mode is not None and cfg.trainer.compile_mode not in COMPILE_MODES:
        raise ConfigError(f"trainer.compile_mode={cfg.trainer.compile_mode!r}; valid: {', '.join(COMPILE_MODES)} (or null)")
    if cfg.optim.fused and cfg.optim.foreach:
        raise ConfigError("optim.fused=true and optim.foreach=true exclude each other; set one (null or false the other)")
    ema = cfg.optim.ema
    if ema.enabled and not 0.0 < ema.decay < 1.0:
        raise ConfigError(f"optim.ema.decay={ema.decay} must be in (0, 1), e.g. 0.999 (an average over ~1000 steps)")
    if ema.enabled and not 0 <= ema.start_step < cfg.trainer.max_steps:
        raise ConfigError(f"optim.ema.start_step={ema.start_step} must be in [0, trainer.max_steps={cfg.trainer.max_steps})")


def check_data(data: Any, recorded: bool = False) -> None:
    """The data section; ``recorded``: the dataset folders need not exist yet (fit records them
    first, or a dry run away from the data)."""
    if len(data.views) < 1:
        raise ConfigError("data.views must name at least one camera view")
    choice("data.normalization.stats", data.normalization.stats, NORMALIZATION_STATS)
    for key in ("action", "state"):
        choice(f"data.normalization.{key}", data.normalization[key], NORMALIZATION_MODES)
    if not 0.0 <= data.val_fraction < 1.0:
        raise ConfigError(f"data.val_fraction={data.val_fraction} must lie in [0, 1)")
    choice("data.cache", data.cache, DATA_CACHES)
    if not data.cache_max_gb > 0:
        raise ConfigError(f"data.cache_max_gb={data.cache_max_gb} must be > 0")
    if data.name != "lerobot":
        if data.image_size is None:
            raise ConfigError(f"data={data.name} renders images and needs data.image_size (an int)")
        return
    if not data.sources:
        raise ConfigError("data=lerobot needs data.sources, e.g. data.sources='[{root: /path/to/dataset}]'")
    for i, src in enumerate(data.sources):
        if not recorded and not Path(src.root).is_dir():
            raise ConfigError(f"data.sources[{i}].root={src.root!r} is not a directory")
        if src.weight <= 0:
            raise ConfigError(f"data.sources[{i}].weight={src.weight} must be > 0")
    if len(data.modality.cameras) != len(data.views):
        raise ConfigError(
            f"data.modality.cameras={list(data.modality.cameras)} must list one camera feature key per view in "
            f"data.views={list(data.views)}, in the same order"
        )
    unmapped = [k for k in data.mask_keys if k not in data.modality.masks]
    if unmapped:
        raise ConfigError(f"data.mask_keys {unmapped} have no column prefix in data.modality.masks ({dict(data.modality.masks)})")


def check_sim_eval(se: Any, key: str = "callbacks.sim_eval") -> None:
    """The training callback's sim evaluation (its overrides against the keys the callback sets
    itself: :func:`affordvla.training.checks.check_fit_config`)."""
    for name in ("every_n_steps", "trials", "workers", "max_concurrent"):
        if se[name] < 1:
            raise ConfigError(f"{key}.{name}={se[name]} must be >= 1")
    if se.timeout_s <= 0:
        raise ConfigError(f"{key}.timeout_s={se.timeout_s} must be > 0")
    if not se.sim:
        raise ConfigError(f"{key}.sim must name a sim task")
    if se.command is not None and len(se.command) == 0:
        raise ConfigError(f"{key}.command=[] is empty; null runs python -m affordvla.evaluate")

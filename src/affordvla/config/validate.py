"""Cross-field checks run on the composed config before any model or data is built.

Each failure names the config key, the offending value and what would fix it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from affordvla.data.datamodule import DATASETS
from affordvla.config.schema import COMPILE_MODES, COMPILE_PARTS
from affordvla.errors import ConfigError
from affordvla.models.affordance_source import AFFORDANCE_SOURCES, build_affordance_source
from affordvla.models.pooling import POOLING
from affordvla.models.build import vision_spec
from affordvla.training.schedule import TrainingSchedule

DTYPES = ("float32", "bfloat16", "float16")
ATTN = ("eager", "sdpa", "flash_attention_2")
LOGGERS = ("csv", "tensorboard", "wandb", "none")
log = logging.getLogger("affordvla")
_WARNED: set[tuple[str, str]] = set()  # one warning per process and combination


def _choice(key: str, value: str, valid) -> None:
    if value not in valid:
        raise ConfigError(f"{key}={value!r} is not a valid choice; valid choices: {', '.join(map(str, valid))}")


def validate(cfg: DictConfig, check_data_paths: bool = True) -> TrainingSchedule:
    """Raise :class:`ConfigError` on the first problem; returns the resolved schedule.
    ``check_data_paths=False`` (dry runs away from the data) skips only the dataset-folder checks."""
    _choice("pooling.name", cfg.pooling.name, POOLING.names())
    _choice("affordance.source", cfg.affordance.source, AFFORDANCE_SOURCES.names())
    _choice("data.name", cfg.data.name, DATASETS.names())
    _choice("backbone.dtype", cfg.backbone.dtype, DTYPES)
    _choice("backbone.attn_implementation", cfg.backbone.attn_implementation, ATTN)
    _choice("logger.name", cfg.logger.name, LOGGERS)
    _choice("resume", cfg.resume, ("never", "auto"))
    if cfg.resume == "auto" and cfg.ckpt_path:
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
        _choice("trainer.deepspeed.stage", t.deepspeed.stage, (1, 2))
        if t.precision not in ("32-true", "32", "bf16-mixed", "16-mixed"):
            raise ConfigError(f"trainer.precision={t.precision!r} with DeepSpeed: use bf16-mixed or 32-true")
        if t.accelerator == "cpu" and t.precision == "16-mixed":
            raise ConfigError("trainer.precision='16-mixed' on CPU: DeepSpeed's CPU path has no fp16; use bf16-mixed "
                              "(bf16 weights, as on a GPU; ~2.5x slower than 32-true here) or 32-true")
    if t.accumulate_grad_batches < 1:
        raise ConfigError(f"trainer.accumulate_grad_batches={t.accumulate_grad_batches} must be >= 1")
    if cfg.pooling.name == "soft":
        _choice("pooling.normalization", cfg.pooling.normalization, ("sigmoid", "softmax"))
    if cfg.pooling.tau <= 0:
        raise ConfigError(f"pooling.tau={cfg.pooling.tau} must be > 0")
    _choice("pooling.position_weights", cfg.pooling.position_weights, ("selection", "mask"))
    if not 0 <= cfg.pooling.position_frequencies <= 16:
        raise ConfigError(f"pooling.position_frequencies={cfg.pooling.position_frequencies} must lie in [0, 16] "
                          "(0: the paper's embedder)")

    bb = cfg.backbone
    if bb.pretrained_path is None and not bb.allow_random_init:
        raise ConfigError(_at_scale(cfg,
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
    spec = vision_spec(cfg)
    if bb.dtype != "float32" and not bb.lora.enabled and not cfg.trainer.fast_dev_run:
        trains_vlm = any("vlm" not in st.freeze for st in cfg.schedule.stages)
        if trains_vlm:
            raise ConfigError(
                f"backbone.dtype={bb.dtype} would train the VLM's {bb.dtype} weights with no fp32 master copy (updates "
                "below bf16 resolution are lost); keep backbone.dtype=float32 with trainer.precision=bf16-mixed, or "
                "enable backbone.lora, or freeze vlm in every stage"
            )

    ah = cfg.action_head
    _choice("action_head.block", ah.block, ("groot", "adaln_zero"))
    if ah.hidden_dim % ah.num_heads:
        raise ConfigError(f"action_head.hidden_dim={ah.hidden_dim} must be divisible by action_head.num_heads={ah.num_heads}")
    if ah.num_inference_steps < 1 or ah.repeated_diffusion_steps < 1:
        raise ConfigError("action_head.num_inference_steps and repeated_diffusion_steps must be >= 1")
    head = cfg.affordance_head
    if head.dim % head.num_heads:
        raise ConfigError(f"affordance_head.dim={head.dim} must be divisible by affordance_head.num_heads={head.num_heads}")
    if head.dim % 4:
        raise ConfigError(f"affordance_head.dim={head.dim} must be divisible by 4 (2D sin-cos position embedding)")

    if cfg.affordance.segmenter is not None:
        from affordvla.segmenters import SEGMENTERS

        _choice("affordance.segmenter", cfg.affordance.segmenter, SEGMENTERS.names())
        # at inference the segmenter sees only the observation: no recorded masks, no options
        _choice("affordance.segmenter (one that runs on an observation alone)", cfg.affordance.segmenter, ("color_prompt",))
        if cfg.affordance.source != "external":
            raise ConfigError(f"affordance.segmenter applies to affordance=external only, not affordance={cfg.affordance.source}")
    source = build_affordance_source(cfg.affordance.source, cfg.affordance.mask_key, cfg.affordance.segmenter)
    n_patches = spec.num_patches
    if cfg.pooling.name == "topk_st" and source.conditions_action and not 1 <= cfg.pooling.k <= n_patches:
        raise ConfigError(
            f"pooling.k={cfg.pooling.k} must lie in [1, {n_patches}]: the {spec.grid[0]}x{spec.grid[1]} patch grid of "
            f"backbone.image.resize_to={list(bb.image.resize_to)} has {n_patches} patches per view"
        )

    # fast_dev_run=N makes Lightning run exactly N steps: resolve the stages against that.
    max_steps = cfg.trainer.fast_dev_run or cfg.trainer.max_steps
    try:
        schedule = TrainingSchedule(cfg.schedule, max_steps)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    for st in schedule.stages:
        warm = schedule.warmup_steps(st, cfg.optim.warmup_steps, cfg.optim.warmup_ratio)
        if warm >= st.length:
            raise ConfigError(
                f"optim warmup ({warm} steps) is not shorter than stage {st.name!r} ({st.length} steps): the stage "
                "would never reach its peak LR; lower optim.warmup_steps / optim.warmup_ratio or lengthen the stage"
            )
    _check_schedule_name(cfg.schedule.name, schedule)
    if not source.conditions_action and (cfg.pooling.name, cfg.affordance.source) not in _WARNED:
        _WARNED.add((cfg.pooling.name, cfg.affordance.source))
        log.warning("pooling=%s has no effect: affordance.source=%s does not condition the action head on a pooled "
                    "mask (the pooling keys are carried in the config only)", cfg.pooling.name, cfg.affordance.source)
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

    if not source.has_head and len(schedule.stages) > 1:
        raise ConfigError(
            f"schedule={cfg.schedule.name} has {len(schedule.stages)} stages that switch the affordance pathway, but "
            f"affordance.source={cfg.affordance.source} has no affordance head to warm up; use schedule=one_stage_pred"
        )
    for st in schedule.stages:
        frozen_head = not source.has_head and any(f in st.freeze for f in ("affordance_head", "aff_queries"))
        if frozen_head:
            raise ConfigError(f"schedule stage {st.name!r} freezes the affordance head, which affordance.source={cfg.affordance.source} lacks")
    needed = source.required_mask_keys(schedule.pools_with_gt)
    missing = sorted(needed - set(cfg.data.mask_keys))
    if missing:
        raise ConfigError(
            f"affordance.source={cfg.affordance.source} with schedule={cfg.schedule.name} needs mask keys {missing}, "
            f"but data={cfg.data.name} provides {list(cfg.data.mask_keys) or 'no masks'} (data.mask_keys); "
            "annotate the dataset with masks or choose affordance=none"
        )
    if len(cfg.data.views) < 1:
        raise ConfigError("data.views must name at least one camera view")
    # record.enabled: fit records (or reuses) the dataset and points data.sources.0.root at it first
    try:
        _validate_data(cfg.data, recorded=bool(cfg.record.enabled) or not check_data_paths)
    except ConfigError as exc:
        raise ConfigError(_at_scale(cfg, str(exc))) from None
    if cfg.callbacks.sim_eval.enabled:
        _validate_sim_eval(cfg.callbacks.sim_eval)
    return schedule


def _at_scale(cfg: DictConfig, message: str) -> str:
    """A missing-weights or missing-data error, with the scale's way out (scale=paper: ``scale=cpu``)."""
    scale = cfg.get("scale")
    if scale is None or not scale.fallback:
        return message
    return f"{message} (scale={scale.name}; {scale.fallback})"


#: the named schedules (configs/schedule/) and the stage shapes their names promise
_SCHEDULE_SHAPES = {"one_stage_gt": ("gt",), "one_stage_pred": ("predicted",), "two_stage": ("gt", "predicted")}


def _check_schedule_name(name: str, schedule: TrainingSchedule) -> None:
    """A schedule named like one of configs/schedule/ must have that schedule's stage shape (the name
    labels runs and ablation rows); a custom stage list takes its own name (schedule.name=...)."""
    want = _SCHEDULE_SHAPES.get(name)
    got = tuple(st.pool_with for st in schedule.stages)
    if want is not None and got != want:
        raise ConfigError(
            f"schedule.name={name!r} promises stages pooling with {list(want)}, but schedule.stages pool with "
            f"{list(got)}; select the matching schedule (schedule=one_stage_gt / one_stage_pred / two_stage) or give "
            f"the custom stages their own schedule.name")


def _validate_sim_eval(se: DictConfig) -> None:
    key = "callbacks.sim_eval"
    for name in ("every_n_steps", "trials", "workers", "max_concurrent"):
        if se[name] < 1:
            raise ConfigError(f"{key}.{name}={se[name]} must be >= 1")
    if se.timeout_s <= 0:
        raise ConfigError(f"{key}.timeout_s={se.timeout_s} must be > 0")
    if not se.sim:
        raise ConfigError(f"{key}.sim must name a sim task")
    if se.command is not None and len(se.command) == 0:
        raise ConfigError(f"{key}.command=[] is empty; null runs python -m affordvla.evaluate")
    from affordvla.training.sim_eval import RESERVED_KEYS

    for o in se.overrides:
        name = str(o).split("=", 1)[0].lstrip("+~")
        if "=" not in str(o):
            raise ConfigError(f"{key}.overrides entry {o!r} is not key=value")
        if name in RESERVED_KEYS:
            fix = "they are set per evaluated step" if name in ("out", "checkpoint") else f"set {key}.{name} instead"
            raise ConfigError(f"{key}.overrides sets {name!r}, which the callback passes itself; {fix}")


def _validate_data(data: DictConfig, recorded: bool = False) -> None:
    _choice("data.normalization.stats", data.normalization.stats, ("meta", "compute"))
    for key in ("action", "state"):
        _choice(f"data.normalization.{key}", data.normalization[key], ("min_max", "mean_std", "identity"))
    if not 0.0 <= data.val_fraction < 1.0:
        raise ConfigError(f"data.val_fraction={data.val_fraction} must lie in [0, 1)")
    _choice("data.cache", data.cache, ("none", "memory"))
    if not data.cache_max_gb > 0:
        raise ConfigError(f"data.cache_max_gb={data.cache_max_gb} must be > 0")
    if data.name != "lerobot":
        if data.image_size is None:
            raise ConfigError(f"data={data.name} renders images and needs data.image_size (an int)")
        return
    if not data.sources:
        raise ConfigError("data=lerobot needs data.sources, e.g. data.sources='[{root: /path/to/dataset}]'")
    from pathlib import Path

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

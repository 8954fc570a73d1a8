"""Config -> the Lightning Trainer: loggers, callbacks (checkpoints, exact resume, progress, image
logging, sim evaluation) and the strategy (DeepSpeed ZeRO on GPU/CPU, DDP)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch import loggers as pl_loggers
from lightning.pytorch.callbacks import LearningRateMonitor
from lightning.pytorch.strategies import DDPStrategy
from omegaconf import DictConfig, OmegaConf

from affordvla.training.ema import WeightEMA
from affordvla.training.image_logger import MaskImageLogger
from affordvla.training.loggers import ResumableCSVLogger
from affordvla.training.precision import precision_plugin
from affordvla.training.preemption import Preemption
from affordvla.training.progress import PhaseTimer, StageProgressBar
from affordvla.training.resume import AtomicCheckpointIO, ExactResume, StepCheckpoint
from affordvla.training.sim_eval import SimEvalCallback
from affordvla.training.strategies import build_deepspeed_strategy


def build_loggers(cfg: DictConfig, run_dir: Path, resume: dict[str, Any] | None = None) -> list:
    """The configured logger. ``resume`` (:func:`affordvla.training.resume.stored_run_info` of the
    checkpoint being resumed): the CSV log continues after the checkpoint's step, wandb reopens its run id."""
    name = cfg.logger.name
    if name == "none":
        return []
    resume = resume or {}
    if name == "csv":
        return [ResumableCSVLogger(save_dir=str(run_dir), name="logs", version="", resume_step=resume.get("global_step"))]
    if name == "tensorboard":
        return [pl_loggers.TensorBoardLogger(save_dir=str(run_dir), name="tb", version="")]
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
    if os.environ.get("WANDB_API_KEY"):
        return True
    netrc = Path(os.environ.get("NETRC", Path.home() / ".netrc"))
    try:
        return "wandb" in netrc.read_text()
    except OSError:
        return False


def build_callbacks(cfg: DictConfig, run_dir: Path, checkpointing: bool = True) -> list:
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
            # a moved or copied run folder resumes into its own last.ckpt (not last-v1.ckpt beside a stale one)
            enable_version_counter=False,
        ))
    if cb.lr_monitor and cfg.logger.name != "none":
        callbacks.append(LearningRateMonitor(logging_interval="step"))  # one curve per param group (part)
    if cfg.logger.log_images and cfg.logger.name in ("wandb", "tensorboard"):
        callbacks.append(MaskImageLogger())
    callbacks.append(ExactResume())
    if cfg.optim.ema.enabled:
        callbacks.append(WeightEMA(cfg.optim.ema))
    callbacks.append(PhaseTimer(run_dir))
    if cfg.trainer.enable_progress_bar:
        callbacks.append(StageProgressBar())
    if cb.sim_eval.enabled:
        callbacks.append(SimEvalCallback(cb.sim_eval, run_dir))
    if checkpointing:  # a Checkpoint callback: Lightning runs it last, after StepCheckpoint
        callbacks.append(Preemption(run_dir / "checkpoints"))
    return callbacks


def build_trainer(cfg: DictConfig, run_dir: Path, extra_callbacks: tuple = (), checkpointing: bool = True,
                  resume: dict[str, Any] | None = None, **overrides):
    """A Lightning Trainer from ``cfg.trainer``; ``extra_callbacks`` are appended to the configured ones."""
    t = cfg.trainer
    strategy: Any = t.strategy
    plugins: list = []
    if strategy == "deepspeed":
        strategy = build_deepspeed_strategy(t)  # DeepSpeed writes its own (atomic, see there) checkpoint folders
    else:
        plugins.append(AtomicCheckpointIO())
        if isinstance(strategy, str) and strategy.startswith("ddp") and any(st.freeze for st in cfg.schedule.stages):
            # stages freeze parts after DDP wraps the model: frozen parameters get no gradient
            start = "spawn" if "spawn" in strategy else "popen"
            strategy = DDPStrategy(find_unused_parameters=True, start_method=start)
    precision = precision_plugin(str(t.precision), deepspeed=t.strategy == "deepspeed")
    if precision is not None:  # the batch stays fp32 (see affordvla.training.precision)
        plugins.append(precision)
    kwargs: dict[str, Any] = dict(
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=strategy,
        precision=None if precision is not None else t.precision,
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

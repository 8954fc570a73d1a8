"""One training run from a composed config: where it resumes from, the recorded data, the policy,
the Lightning fit, then :func:`affordvla.training.post_fit.finish` (metrics, report, consolidation).

The command (``python -m affordvla.fit``) lives in :mod:`affordvla.training.command`, the dry run in
:mod:`affordvla.training.dry_run`. The resolved config is written to ``<run_dir>/config.yaml`` and
into every checkpoint, with the normalisation stats (``<run_dir>/norm_stats.json``).
"""

from __future__ import annotations

import json
import logging
import os
import time
import warnings
from pathlib import Path

import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf

from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.data.record import ensure_dataset
from affordvla.errors import ConfigError
from affordvla.models.build import build_policy, checkpoint_meta
from affordvla.training.compile import compile_parts
from affordvla.training.dry_run import dry_run
from affordvla.training.module import AffordVLAModule
from affordvla.training.post_fit import finish
from affordvla.training.progress import record_phase
from affordvla.training.preemption import TrainingPreempted
from affordvla.training.resume import find_resume_checkpoint, remove_stale_checkpoint_temps, stored_run_info
from affordvla.training.resume_check import check_resume_config, check_resume_data
from affordvla.training.run_lock import run_lock
from affordvla.training.trainer import build_trainer
from affordvla.utils.io import atomic_write_text

log = logging.getLogger("affordvla")


class _DropMessages(logging.Filter):
    def __init__(self, *needles: str) -> None:
        super().__init__()
        self.needles = needles

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(n in record.getMessage() for n in self.needles)


def quiet_third_party() -> None:
    """Silence known-harmless notices from dependencies (not our own warnings)."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_DropMessages("litlogger", "LitLogger"))


def run(cfg: DictConfig, run_dir: Path | None = None, schedule=None) -> dict:
    """Train with a composed config; returns ``run_dir``, ``metrics``, ``checkpoint`` (and
    ``report``), or, when a signal stopped it (:mod:`affordvla.training.preemption`), ``run_dir``,
    ``checkpoint`` and ``preempted`` (the :class:`TrainingPreempted`). ``schedule``: the result of
    validating ``cfg`` (the command validates before the run folder exists); without it ``cfg`` is
    validated here. The run folder is locked for the run (:mod:`affordvla.training.run_lock`)."""
    quiet_third_party()
    run_dir = Path(run_dir or cfg.run_dir)
    if cfg.dry_run:
        return dry_run(cfg, run_dir)
    if schedule is None:
        schedule = check_fit_config(cfg)
    ckpt_path, run_dir = _resume_target(cfg, run_dir)
    with run_lock(run_dir):
        return _run_locked(cfg, run_dir, schedule, ckpt_path)


def _run_locked(cfg: DictConfig, run_dir: Path, schedule, ckpt_path: Path | None) -> dict:
    stored = None
    if ckpt_path is not None:
        # before anything is recorded, built or overwritten: the resumed run is the run it continues
        stored = stored_run_info(ckpt_path)
        check_resume_config(OmegaConf.to_container(cfg, resolve=True), stored.get("meta"), str(ckpt_path), schedule,
                            stored.get("global_step"))
        if rank_zero():
            remove_stale_checkpoint_temps(run_dir / "checkpoints")
    if cfg.record.enabled:
        ensure_recorded(cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    torch.set_float32_matmul_precision("high")

    datamodule = build_datamodule(cfg.data, cfg.action_head)
    datamodule.check_data()  # the data's start-up pass: every defect named with file/episode/frame
    fingerprint = datamodule.fingerprint()
    if stored is not None:
        check_resume_data((stored.get("meta") or {}).get("data_fingerprint"), fingerprint, list(cfg.resume.allow_changes),
                          str(ckpt_path), ", ".join(str(s.root) for s in cfg.data.get("sources") or []) or cfg.data.name)
    stats = datamodule.stats()
    atomic_write_text(run_dir / "norm_stats.json", json.dumps(stats, indent=1))
    policy = build_policy(cfg, stats)
    if cfg.trainer.compile:
        log.info("torch.compile for training: %s (mode %s)", ", ".join(compile_parts(
            policy, list(cfg.trainer.compile), cfg.trainer.compile_mode)), cfg.trainer.compile_mode or "default")
    meta = {**checkpoint_meta(cfg, policy), "data_fingerprint": fingerprint}
    module = AffordVLAModule(policy, schedule, cfg.optim, meta, skip_nonfinite_steps=cfg.trainer.skip_nonfinite_steps)
    n_params = sum(p.numel() for p in policy.parameters())
    log.info("run dir %s | %.2fM parameters | schedule %s", run_dir, n_params / 1e6,
             ", ".join(f"{s.name}[{s.start}:{s.end}] pool={s.pool_with}" for s in schedule.stages))
    trainer = build_trainer(cfg, run_dir, resume=stored)
    if trainer.is_global_zero:
        _print_batch_plan(cfg, trainer, ckpt_path)
    try:
        # weights_only: a checkpoint holds tensors and plain containers only; nothing arbitrary is unpickled
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
    except TrainingPreempted as stop:
        log.warning("%s", stop.message())
        return {"run_dir": str(run_dir), "checkpoint": stop.checkpoint, "preempted": stop, "metrics": None}
    return finish(cfg, run_dir, trainer, module, datamodule, schedule)


def rank_zero() -> bool:
    """This process is (local) rank 0 of a launched job, or the only one."""
    return int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")) or 0) == 0


def _resume_target(cfg: DictConfig, run_dir: Path) -> tuple[Path | None, Path]:
    """(checkpoint to resume from or None, run dir to write into). ``resume=auto`` continues the
    newest earlier run of the same name in its own folder."""
    if cfg.ckpt_path:
        path = Path(cfg.ckpt_path)
        if not path.exists():
            raise ConfigError(f"ckpt_path={cfg.ckpt_path!r} does not exist")
        return path, run_dir
    if cfg.resume.mode != "auto":
        return None, run_dir
    found = find_resume_checkpoint(run_dir, cfg.name)
    if found is None:
        log.info("resume=auto: no earlier checkpoint of %r; starting fresh in %s", cfg.name, run_dir)
        return None, run_dir
    target = found.parent.parent
    if target != run_dir:
        log.info("resume=auto: continuing %s from %s", target, found)
        print(f"[affordvla] resume=auto: continuing {target} from {found.name}", flush=True)
    return found, target


def _print_batch_plan(cfg: DictConfig, trainer, ckpt_path: Path | None) -> None:
    per_device = cfg.data.batch_size
    world = trainer.world_size
    accum = trainer.accumulate_grad_batches
    msg = (f"[affordvla] effective batch size {per_device * world * accum} = {per_device} per device x {world} "
           f"device(s) x {accum} accumulation step(s); strategy {type(trainer.strategy).__name__}, "
           f"precision {cfg.trainer.precision}")
    if ckpt_path is not None:
        msg += f"; resuming from {ckpt_path}"
    print(msg, flush=True)


def ensure_recorded(cfg: DictConfig, run_dir: Path | None = None) -> None:
    """``record.enabled``: record or reuse the sim task's dataset, and train on it (``cfg.data``'s
    source root is set to it); with ``run_dir``, the phase's time goes to its phase log."""
    if cfg.data.name != "lerobot" or len(cfg.data.sources) != 1:
        raise ConfigError(f"record.enabled trains on the recorded dataset: it needs data.name=lerobot with one "
                          f"source (e.g. data=pick_cube), got data.name={cfg.data.name!r} with {len(cfg.data.sources)} sources")
    rec = OmegaConf.to_container(cfg.record, resolve=True)
    rec.pop("enabled")
    if not rec.get("out"):
        rec.pop("out", None)
    t0 = time.perf_counter()
    lines: list[str] = []

    def say(msg: str) -> None:
        lines.append(msg)
        print(msg, flush=True)

    try:
        root = ensure_dataset(rec, log=say)
    except ConfigError as exc:
        raise ConfigError(f"record: {exc}") from None
    cfg.data.sources[0].root = str(root)
    if run_dir is None:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    meta_path = Path(root) / "meta" / "affordvla_record.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    record_phase(run_dir, "record", time.perf_counter() - t0, dataset=str(root),
                 reused=any("dataset: reusing" in ln for ln in lines),
                 episodes=meta.get("episodes_kept"), expert_success=(meta.get("expert_success") or {}).get("rate"))

"""What a run does after ``trainer.fit``: the metrics (with the frames skipped and the compile
time), the final validation and the report on the weight average when there is one, ``metrics.json``
and, under DeepSpeed, the consolidated checkpoint."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from affordvla.inference.checkpoint import consolidate
from affordvla.reporting.report import write_report
from affordvla.training.compile import compile_seconds
from affordvla.training.ema import WeightEMA
from affordvla.training.progress import record_phase
from affordvla.utils.io import atomic_write_text

log = logging.getLogger("affordvla")


def finish(cfg: DictConfig, run_dir: Path, trainer, module, datamodule, schedule) -> dict:
    """The run's result: ``run_dir``, ``metrics``, ``checkpoint`` (the last one, consolidated under
    DeepSpeed) and ``report`` when one was written. Collective steps run on every rank."""
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    skipped = getattr(datamodule, "bad_frames_skipped", lambda: 0)()
    if skipped:
        metrics["data/bad_frames_skipped"] = float(skipped)
        log.warning("%d frame(s) failed to decode during training and were skipped (data.skip_bad_frames=true; "
                    "each is named in the log above)", skipped)
    result: dict = {"run_dir": str(run_dir)}
    if cfg.trainer.compile and trainer.is_global_zero:
        record_phase(run_dir, "compile", compile_seconds(), parts=list(cfg.trainer.compile),
                     note="inside train (the first steps of each graph), not added to it")
    for cb in trainer.callbacks:
        if isinstance(cb, WeightEMA):  # the final validation, the report and metrics.json: the average
            cb.hold(module)
    if cfg.report.enabled:
        # every rank: trainer.validate is collective under DDP/DeepSpeed (rank 0 alone would hang)
        metrics.update(final_validation(trainer, module, datamodule))
        if trainer.is_global_zero:
            result["report"] = str(report(cfg, run_dir, module, datamodule, metrics, schedule))
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=1, sort_keys=True))
    ckpt_dir = run_dir / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    if last.is_dir() and cfg.trainer.deepspeed.consolidate_at_end:
        trainer.strategy.barrier("affordvla_before_consolidate")
        if trainer.is_global_zero:
            consolidate(last, ckpt_dir / "last.consolidated.ckpt")
        trainer.strategy.barrier("affordvla_after_consolidate")
        last = ckpt_dir / "last.consolidated.ckpt"
    result.update(metrics=metrics, checkpoint=str(last) if last.exists() else None)
    return result


def final_validation(trainer, module, datamodule) -> dict[str, float]:
    """Held-out metrics of the final weights (the report's mask IoU per view, action MSE)."""
    out = trainer.validate(module, datamodule=datamodule, verbose=False)
    return {k: float(v) for k, v in (out[0] if out else {}).items()}


def report(cfg: DictConfig, run_dir: Path, module, datamodule, metrics: dict, schedule) -> Path:
    """``<run_dir>/report``: the final metrics, the schedule, a validation batch's masks and the
    sim evaluation's result (the newest successful one), against ``cfg.report.targets``."""
    sim_result, sim_status = None, None
    lines = run_dir / "sim_eval" / "results.jsonl"
    if lines.exists():
        entries = [json.loads(x) for x in lines.read_text().splitlines() if x.strip()]
        if entries:
            sim_status = max(entries, key=lambda e: (e.get("step", -1), e.get("status") == "ok"))
            ok = [e for e in entries if e.get("status") == "ok"]
            if ok:
                last = max(ok, key=lambda e: e.get("step", -1))
                res_path = Path(last["out"]) / "results.json"
                if res_path.exists():
                    sim_result = json.loads(res_path.read_text())
                    sim_result["out"] = str(res_path.parent)
                    record_phase(run_dir, "sim_eval", last.get("wall_s") or sim_result.get("wall_s", 0.0),
                                 step=sim_result.get("global_step"),
                                 episodes=sim_result.get("episodes"), workers=sim_result.get("workers"))
    elif cfg.callbacks.sim_eval.enabled:
        sim_status = {"status": "no evaluation finished"}
    val_batch = None
    try:
        val_batch = next(iter(datamodule.val_dataloader()))
    except StopIteration:
        pass
    module.policy.eval()
    with torch.inference_mode():
        path = write_report(run_dir, final_metrics=metrics, stages=[s.__dict__ for s in schedule.stages],
                            views=list(cfg.data.views), policy=module.policy, val_batch=val_batch,
                            sim_result=sim_result, sim_status=sim_status,
                            targets=OmegaConf.to_container(cfg.report.targets), title=f"affordvla report: {cfg.name}")
    return path

"""AdamW with LR groups (VLM / action head / rest) and a per-stage warmup + cosine schedule."""

from __future__ import annotations

import math

import torch
from torch import nn

from affordvla.config.schema import OptimConfig
from affordvla.training.schedule import TrainingSchedule

GROUP_LR = {"vlm": "lr_vlm", "action_head": "lr_action_head", "rest": "lr_rest"}


def lr_groups(parts: dict[str, list[nn.Parameter]], cfg: OptimConfig) -> list[dict]:
    """Param groups named ``vlm``, ``action_head``, ``rest`` (W_aff, affordance head, <AFF> queries)."""
    buckets = {
        "vlm": parts["vlm"],
        "action_head": parts["action_head"],
        "rest": parts["w_aff"] + parts["affordance_head"] + parts["aff_queries"],
    }
    return [
        {"name": name, "params": params, "lr": getattr(cfg, GROUP_LR[name]), "initial_lr": getattr(cfg, GROUP_LR[name])}
        for name, params in buckets.items()
        if params
    ]


def lr_factor(step: int, peak: float, cfg: OptimConfig, schedule: TrainingSchedule) -> float:
    """Multiplier of ``peak`` at global ``step``: linear warmup, then cosine to ``min_lr``, per stage."""
    stage = schedule.stage_at(step)
    local = step - stage.start
    warmup = schedule.warmup_steps(stage, cfg.warmup_steps, cfg.warmup_ratio)
    if local < warmup:
        return (local + 1) / warmup
    # the stage's last step reaches min_lr exactly
    progress = min(1.0, (local - warmup) / max(1, stage.length - warmup - 1))
    floor = min(cfg.min_lr, peak) / peak
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_optimizer(parts: dict[str, list[nn.Parameter]], cfg: OptimConfig, schedule: TrainingSchedule):
    groups = lr_groups(parts, cfg)
    if len(cfg.betas) != 2:
        raise ValueError(f"optim.betas={list(cfg.betas)} must have two values")
    opt = torch.optim.AdamW(groups, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay)
    lambdas = [lambda step, peak=g["lr"]: lr_factor(step, peak, cfg, schedule) for g in groups]
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambdas)
    return opt, sched

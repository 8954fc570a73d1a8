"""AdamW with one param group per freezable part and a per-stage warmup + cosine schedule.

LRs: ``vlm`` -> ``optim.lr_vlm``, ``action_head`` -> ``optim.lr_action_head``, the rest (``w_aff``,
``affordance_head``, ``aff_queries``) -> ``optim.lr_rest``. A part a stage freezes also has LR 0 in
that stage: with plain optimizers its parameters get no gradient anyway, but a sharded optimizer
(DeepSpeed ZeRO) fills missing gradients with zeros, and AdamW's decoupled weight decay would then
move "frozen" weights. LR 0 keeps them exactly where they are under every strategy.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from affordvla.config.schema import OptimConfig
from affordvla.training.schedule import TrainingSchedule

GROUP_LR = {"vlm": "lr_vlm", "action_head": "lr_action_head", "w_aff": "lr_rest", "affordance_head": "lr_rest",
            "aff_queries": "lr_rest"}


def lr_groups(parts: dict[str, list[nn.Parameter]], cfg: OptimConfig) -> list[dict]:
    """One param group per part (``vlm``, ``action_head``, ``w_aff``, ``affordance_head``, ``aff_queries``)."""
    return [
        {"name": name, "params": parts[name], "lr": getattr(cfg, key), "initial_lr": getattr(cfg, key)}
        for name, key in GROUP_LR.items()
        if parts.get(name)
    ]


def lr_factor(step: int, peak: float, cfg: OptimConfig, schedule: TrainingSchedule, part: str | None = None) -> float:
    """Multiplier of ``peak`` at global ``step``: linear warmup, then cosine to ``min_lr``, per
    stage; 0 for a ``part`` the stage freezes."""
    stage = schedule.stage_at(step)
    if part is not None and part in stage.freeze:
        return 0.0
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
    opt = torch.optim.AdamW(groups, betas=tuple(cfg.betas), eps=cfg.eps, weight_decay=cfg.weight_decay,
                            foreach=cfg.foreach, fused=cfg.fused or None)
    lambdas = [lambda step, peak=g["lr"], part=g["name"]: lr_factor(step, peak, cfg, schedule, part) for g in groups]
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambdas)
    return opt, sched

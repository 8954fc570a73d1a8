"""The composed fit config's checks, run before any model or data is built (``fit``, ``validate``,
dry runs, the ablation and benchmark drivers).

:func:`check_fit_config` runs the config's own checks (:mod:`affordvla.config.checks`) and the
checks across components that need more than the config: the registered pooling strategies,
affordance sources, datasets and segmenters, the backbone's patch grid, the resolved training
schedule and the keys the sim-evaluation callback sets itself. Each failure is a
:class:`~affordvla.errors.ConfigError` naming the key, the offending value and what would fix it.
"""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from affordvla.config.checks import (
    at_scale,
    check_action_head,
    check_affordance_head,
    check_backbone,
    check_data,
    check_optim,
    check_pooling,
    check_run,
    check_sim_eval,
    choice,
)
from affordvla.data.datamodule import DATASETS
from affordvla.errors import ConfigError
from affordvla.models.affordance_source import AFFORDANCE_SOURCES, build_affordance_source
from affordvla.models.build import vision_spec
from affordvla.models.pooling import POOLING
from affordvla.segmenters import SEGMENTERS
from affordvla.training.schedule import TrainingSchedule
from affordvla.training.sim_eval import RESERVED_KEYS

log = logging.getLogger("affordvla")
_WARNED: set[tuple[str, str]] = set()  # one warning per process and combination

#: the named schedules (configs/schedule/) and the stage shapes their names promise
_SCHEDULE_SHAPES = {"one_stage_gt": ("gt",), "one_stage_pred": ("predicted",), "two_stage": ("gt", "predicted")}


def check_fit_config(cfg: DictConfig, check_data_paths: bool = True) -> TrainingSchedule:
    """Raise :class:`ConfigError` on the first problem; returns the resolved schedule.
    ``check_data_paths=False`` (dry runs away from the data) skips only the dataset-folder checks."""
    choice("pooling.name", cfg.pooling.name, POOLING.names())
    choice("affordance.source", cfg.affordance.source, AFFORDANCE_SOURCES.names())
    choice("data.name", cfg.data.name, DATASETS.names())
    check_run(cfg)
    check_pooling(cfg.pooling)
    check_backbone(cfg)
    spec = vision_spec(cfg)
    check_action_head(cfg.action_head)
    check_affordance_head(cfg.affordance_head)

    if cfg.affordance.segmenter is not None:
        choice("affordance.segmenter", cfg.affordance.segmenter, SEGMENTERS.names())
        # at inference the segmenter sees only the observation: no recorded masks, no options
        choice("affordance.segmenter (one that runs on an observation alone)", cfg.affordance.segmenter, ("color_prompt",))
        if cfg.affordance.source != "external":
            raise ConfigError(f"affordance.segmenter applies to affordance=external only, not affordance={cfg.affordance.source}")
    source = build_affordance_source(cfg.affordance)
    n_patches = spec.num_patches
    if cfg.pooling.name == "topk_st" and source.conditions_action and not 1 <= cfg.pooling.k <= n_patches:
        raise ConfigError(
            f"pooling.k={cfg.pooling.k} must lie in [1, {n_patches}]: the {spec.grid[0]}x{spec.grid[1]} patch grid of "
            f"backbone.image.resize_to={list(cfg.backbone.image.resize_to)} has {n_patches} patches per view"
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
    check_optim(cfg)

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
    # record.enabled: fit records (or reuses) the dataset and points data.sources.0.root at it first
    try:
        check_data(cfg.data, recorded=bool(cfg.record.enabled) or not check_data_paths)
    except ConfigError as exc:
        raise ConfigError(at_scale(cfg, str(exc))) from None
    if cfg.callbacks.sim_eval.enabled:
        check_sim_eval(cfg.callbacks.sim_eval)
        _check_sim_eval_overrides(cfg.callbacks.sim_eval)
    return schedule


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


def _check_sim_eval_overrides(se: DictConfig, key: str = "callbacks.sim_eval") -> None:
    """Extra evaluator arguments must be key=value and leave the callback's own keys alone."""
    for o in se.overrides:
        name = str(o).split("=", 1)[0].lstrip("+~")
        if "=" not in str(o):
            raise ConfigError(f"{key}.overrides entry {o!r} is not key=value")
        if name in RESERVED_KEYS:
            fix = "they are set per evaluated step" if name in ("out", "checkpoint") else f"set {key}.{name} instead"
            raise ConfigError(f"{key}.overrides sets {name!r}, which the callback passes itself; {fix}")

"""Training schedules as components: a list of stages resolved against ``trainer.max_steps``.

``one_stage_gt`` / ``one_stage_pred`` have one stage; ``two_stage`` warms up the affordance path
with GT pooling (VLM, action head and W_aff frozen) and then trains everything with predicted
pooling. The stage is a pure function of the global step, so it survives checkpoint/resume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from affordvla.config.schema import FREEZABLE, POOL_WITH, ScheduleConfig


@dataclass(frozen=True)
class Stage:
    index: int
    name: str
    start: int  # first global step of the stage
    end: int  # one past its last step
    pool_with: str
    freeze: tuple[str, ...]
    act_loss_weight: float
    aff_loss_weight: float
    warmup_steps: int | None = None  # this stage's LR warmup (overrides optim.warmup_steps / warmup_ratio)

    @property
    def length(self) -> int:
        return self.end - self.start


class TrainingSchedule:
    def __init__(self, cfg: ScheduleConfig, max_steps: int) -> None:
        if max_steps <= 0:
            raise ValueError(f"trainer.max_steps={max_steps} must be positive for schedule {cfg.name!r}")
        if not cfg.stages:
            raise ValueError(f"schedule {cfg.name!r} has no stages")
        self.name = cfg.name
        self.max_steps = max_steps
        stages: list[Stage] = []
        start = 0
        for i, st in enumerate(cfg.stages):
            where = f"schedule.stages[{i}] ({st.name!r})"
            last = i == len(cfg.stages) - 1
            if st.steps is not None and st.fraction is not None:
                raise ValueError(f"{where}: set steps or fraction, not both")
            if st.steps is not None:
                length = int(st.steps)
            elif st.fraction is not None:
                if not 0.0 < st.fraction < 1.0:
                    raise ValueError(f"{where}: fraction={st.fraction} must lie in (0, 1)")
                length = max(1, round(st.fraction * max_steps))
            elif last:
                length = max_steps - start
            else:
                raise ValueError(f"{where}: only the last stage may omit both steps and fraction")
            if length <= 0:
                raise ValueError(
                    f"{where} would have {length} steps: the stages before it use {start} of "
                    f"trainer.max_steps={max_steps}; raise trainer.max_steps or shorten earlier stages"
                )
            if st.pool_with not in POOL_WITH:
                raise ValueError(f"{where}: pool_with={st.pool_with!r}; valid: {', '.join(POOL_WITH)}")
            bad = [f for f in st.freeze if f not in FREEZABLE]
            if bad:
                raise ValueError(f"{where}: unknown freeze targets {bad}; valid: {', '.join(FREEZABLE)}")
            if st.act_loss_weight < 0 or st.aff_loss_weight < 0:
                raise ValueError(f"{where}: loss weights must be >= 0")
            warm = st.get("warmup_steps") if hasattr(st, "get") else getattr(st, "warmup_steps", None)
            if warm is not None and warm < 0:
                raise ValueError(f"{where}: warmup_steps={warm} must be >= 0")
            stages.append(Stage(i, st.name, start, start + length, st.pool_with, tuple(st.freeze), st.act_loss_weight,
                                st.aff_loss_weight, None if warm is None else int(warm)))
            start += length
        if start > max_steps:
            raise ValueError(
                f"schedule {cfg.name!r} needs {start} steps but trainer.max_steps={max_steps}; "
                f"stage lengths: {[(s.name, s.length) for s in stages]}"
            )
        self.stages = stages

    def stage_at(self, step: int) -> Stage:
        for st in self.stages:
            if step < st.end:
                return st
        return self.stages[-1]

    @property
    def pools_with_gt(self) -> bool:
        return any(s.pool_with == "gt" for s in self.stages)

    def warmup_steps(self, stage: Stage, warmup_steps: int | None, warmup_ratio: float | None) -> int:
        if stage.warmup_steps is not None:
            return stage.warmup_steps
        if warmup_steps is not None:
            return int(warmup_steps)
        return int(math.floor((warmup_ratio or 0.0) * stage.length))

    def describe(self) -> list[dict]:
        return [s.__dict__ | {"freeze": list(s.freeze)} for s in self.stages]

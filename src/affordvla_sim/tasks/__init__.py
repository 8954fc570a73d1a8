"""Task registry: name -> (spec dataclass, task class, expert class), importable without a simulator."""
from __future__ import annotations

import dataclasses
from typing import Any

from .libero import LiberoSpec, LiberoTask
from .libero_expert import LiberoPickPlaceExpert
from .libero_plus import LiberoPlusExpert, LiberoPlusSpec, LiberoPlusTask
from .maniskill import ManiSkillExpert, ManiSkillSpec, ManiSkillTask, SimplerBridgeSpec, SimplerBridgeTask
from .pick_cube import PickCubeExpert, PickCubeSpec, PickCubeTask

TASKS: dict[str, tuple[type, type, type]] = {
    "pick_cube": (PickCubeSpec, PickCubeTask, PickCubeExpert),
    "libero": (LiberoSpec, LiberoTask, LiberoPickPlaceExpert),  # the LIBERO venv (tools/setup_libero_venv.sh)
    "libero_plus": (LiberoPlusSpec, LiberoPlusTask, LiberoPlusExpert),  # LIBERO-Plus, in the LIBERO venv too
    # ManiSkill3 (tools/setup_maniskill_venv.sh): the SimplerEnv WidowX/Bridge tasks (hub assets) and an asset-free one
    "simpler_bridge": (SimplerBridgeSpec, SimplerBridgeTask, ManiSkillExpert),
    "maniskill_pickcube": (ManiSkillSpec, ManiSkillTask, ManiSkillExpert),
}


def task_names(recordable: bool = False) -> list[str]:
    """Every task, or (``recordable``) those with a scripted expert, which ``affordvla.record`` needs."""
    return sorted(n for n, (_, _, expert) in TASKS.items() if not recordable or getattr(expert, "scripted", True))


def make_spec(name: str, overrides: dict[str, Any] | None = None):
    """The task's spec with ``overrides`` applied; unknown tasks and keys fail naming the options."""
    if name not in TASKS:
        raise ValueError(f"unknown sim task {name!r}; known tasks: {', '.join(task_names())}")
    spec_cls = TASKS[name][0]
    fields = {f.name: f for f in dataclasses.fields(spec_cls)}
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"task {name!r}: unknown spec keys {unknown}; known keys: {sorted(fields)}")
    values = {}
    for key, value in overrides.items():
        default = getattr(spec_cls, key, None) if not isinstance(fields[key].default, dataclasses._MISSING_TYPE) else None
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        values[key] = value
    return spec_cls(**values)


def spec_to_dict(spec) -> dict[str, Any]:
    """JSON-safe (tuples become lists)."""
    return json_safe(dataclasses.asdict(spec))


def json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def make_task(name: str, spec=None, **kwargs):
    """Build the simulator environment (imports the simulator)."""
    spec_cls, task_cls, _ = TASKS[name]
    return task_cls(spec if spec is not None else spec_cls(), **kwargs)


def make_expert(name: str, task, **kwargs):
    return TASKS[name][2](task, **kwargs)

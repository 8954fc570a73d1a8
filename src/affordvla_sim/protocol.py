"""The contract every sim task and expert keeps (pick_cube, LIBERO, LIBERO-Plus, ManiSkill's
PickCube and SimplerEnv's Bridge tasks): what the worker (``affordvla_sim.worker``) calls during
evaluation and recording, and nothing more. ``tests/evaluation/test_task_protocol.py`` checks every
registered task and expert class against it, without a simulator.

A task is built from its spec (``make_task(name, spec, render_size=...)``) and then, per episode::

    task.reset(seed, **scene)        # scene: the planner's episode keys (suite, task_id, init_state, env_id, ...)
    task.render(cameras) -> {camera: HxWx3 uint8};  task.state() -> float vector of state_dim
    task.instruction                 # the episode's language instruction
    task.step(action)                # one control step, action of action_dim (last: gripper)
    task.success() -> bool;  task.episode_info() -> dict (extra per-episode facts, JSON-safe)
    task.close()

Recording (a task whose expert is ``scripted``) also uses ``task.target_masks(cameras)`` and the
expert's ``reset()`` / ``act()``.
"""
from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class SimTask(Protocol):
    #: the action vector's width (position, rotation, gripper last)
    action_dim: ClassVar[int]
    #: the proprioceptive state's width
    state_dim: ClassVar[int]
    #: the spec dataclass the task was built from
    spec: Any
    #: the rendered side in pixels
    size: int
    #: the current episode's instruction
    instruction: str

    def reset(self, seed: int, **scene: Any) -> dict[str, Any]: ...

    def step(self, action: np.ndarray) -> None: ...

    def state(self) -> np.ndarray: ...

    def render(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]: ...

    def success(self) -> bool: ...

    def episode_info(self) -> dict[str, Any]: ...

    def metadata(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


@runtime_checkable
class RecordableTask(SimTask, Protocol):
    """A task with ground-truth masks, which ``affordvla.record`` writes beside the frames."""

    def target_masks(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]: ...


@runtime_checkable
class Expert(Protocol):
    """``scripted = False`` on the class (absent: True) marks a task without a scripted expert:
    it cannot be recorded (its demonstrations are datasets) and its expert's constructor says so."""

    def reset(self) -> None: ...

    def act(self) -> np.ndarray: ...


#: the methods a task class must define, with the parameters the worker passes
TASK_METHODS = {"reset": ("seed",), "step": ("action",), "state": (), "render": ("views",), "success": (),
                "episode_info": (), "metadata": (), "close": ()}
EXPERT_METHODS = {"reset": (), "act": ()}

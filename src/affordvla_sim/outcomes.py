"""Failure analysis of evaluation episodes, on privileged simulator state (never sent to the policy).

An outcome tracker follows one episode: ``outcome_tracker(task)`` after the reset (None where the
task has none), ``tracker.step(action)`` after each executed action, ``tracker.info(success)`` at
the end, a map the worker adds to the episode's result. Recording never calls it, so nothing here
is part of a recorded dataset's fingerprint.

LIBERO (``libero``, ``libero_plus``), for pick-and-place goals ``(On obj target)`` /
``(In obj region)`` (LIBERO-Spatial, LIBERO-Object; other goals get no outcome):

- ``success``: LIBERO's predicate held;
- ``not_placed``: the goal object rose >= 2 cm but the goal never held (dropped, or out of steps);
- ``wrong_object``: the goal object did not rise, another object did (on Spatial: the other black
  bowl, or a neighbour);
- ``missed_grasp``: the gripper closed and no object rose;
- ``never_closed``: the gripper never closed.

``lifted_cm`` lists every object that rose: a grasp can carry a neighbour along (the scripted
expert's rim grasp on LIBERO-Spatial's "next to the ramekin" scenes lifts the ramekin with the bowl).

and, where the gripper closed, ``closed_near_target``: whether the goal object was the movable
object nearest to the gripper (horizontally) when it first closed; ``grasp_xy_err_cm``: that
distance to the goal object.
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: outcome classes of LIBERO episodes (``episode_info()["outcome"]``)
LIBERO_OUTCOMES = ("success", "not_placed", "wrong_object", "missed_grasp", "never_closed")
#: rise of an object's body (m) that counts as lifted
LIFT_M = 0.02


class LiberoOutcome:
    """One LIBERO episode's outcome (module docstring), from the env's body positions."""

    def __init__(self, task, target: str | None = None) -> None:
        from .tasks.libero_expert import goal_objects

        env = task.env.env
        self._task = task
        self._data = task.env.sim.data
        self.target = target or goal_objects(env)[1]
        # the task's objects (not its fixtures: table, cabinet, stove)
        names = list(getattr(env, "objects_dict", {}) or env.obj_body_id)
        self.bodies = {n: int(env.obj_body_id[n]) for n in names if n in env.obj_body_id}
        if self.target not in self.bodies:
            raise ValueError(f"goal object {self.target!r} is not among the task's objects {sorted(self.bodies)}")
        self.start_z = {n: float(self._data.body_xpos[b][2]) for n, b in self.bodies.items()}
        self.max_lift = dict.fromkeys(self.bodies, 0.0)
        self.closed = False
        self.close_step: int | None = None
        self.nearest_at_close: str | None = None
        self.grasp_xy_err_cm: float | None = None
        self.steps = 0

    def step(self, action: np.ndarray) -> None:
        """After the env executed ``action`` (LIBERO's gripper command: > 0 closes)."""
        self.steps += 1
        xpos = self._data.body_xpos
        for n, b in self.bodies.items():
            self.max_lift[n] = max(self.max_lift[n], float(xpos[b][2]) - self.start_z[n])
        if float(action[-1]) > 0 and not self.closed:
            self.closed, self.close_step = True, self.steps
            eef = np.asarray(self._task._obs["robot0_eef_pos"], dtype=np.float64)
            dist = {n: float(np.linalg.norm(xpos[b][:2] - eef[:2])) for n, b in self.bodies.items()}
            self.nearest_at_close = min(dist, key=dist.get)
            self.grasp_xy_err_cm = round(100.0 * dist[self.target], 2)

    def outcome(self, success: bool) -> str:
        if success:
            return "success"
        if self.max_lift[self.target] >= LIFT_M:
            return "not_placed"
        if any(v >= LIFT_M for n, v in self.max_lift.items() if n != self.target):
            return "wrong_object"
        return "missed_grasp" if self.closed else "never_closed"

    def info(self, success: bool) -> dict[str, Any]:
        lifted = {n: round(100.0 * v, 2) for n, v in self.max_lift.items() if v >= LIFT_M}
        out: dict[str, Any] = {"outcome": self.outcome(success), "goal_object": self.target,
                               "close_step": self.close_step, "lifted_cm": lifted}
        if self.closed:
            out.update(nearest_object_at_close=self.nearest_at_close,
                       closed_near_target=self.nearest_at_close == self.target,
                       grasp_xy_err_cm=self.grasp_xy_err_cm)
        return out


def outcome_tracker(task) -> LiberoOutcome | None:
    """The task's outcome tracker for this episode, or None (no tracker for this task or goal)."""
    if getattr(task, "name", "") not in ("libero", "libero_plus"):
        return None
    try:
        return LiberoOutcome(task)
    except ValueError:  # a goal other than one (On a b) / (In a b): no outcome classes
        return None

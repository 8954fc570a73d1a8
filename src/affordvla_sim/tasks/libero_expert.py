"""A scripted pick-and-place expert for LIBERO's tasks, on privileged simulator state.

It reads the task's BDDL goal (``(On obj target)`` in LIBERO-Spatial, ``(In obj target_region)``
in LIBERO-Object), finds the object to move and where it goes, and drives LIBERO's own OSC_POSE
controller (delta pose, one action unit = 5 cm / 0.5 rad per 20 Hz step) through the phases
above -> descend -> close -> lift -> carry -> lower -> release -> retreat.

Geometry comes from the objects' collision geoms (MuJoCo geom group 0; the visual meshes'
bounding boxes are loose): the horizontal footprint in the object's own frame gives the grasp
yaw (fingers across the narrow side) and, for bowls (hollow, wider than the open gripper), a
grasp on the rim wall. The gripper closes along its site's x axis (world y at LIBERO's home pose).

This module imports numpy only; it reads ``task.env`` (an ``OffScreenRenderEnv``) at run time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: objects grasped on the rim wall (hollow and wider than the open gripper)
RIM_GRASP = ("bowl", "ramekin", "mug", "cup")
#: the Panda's fingers open to ~8 cm; an object narrower than this is grasped across its body
MAX_GRASP_WIDTH = 0.07


def subtree_geoms(model, root: int) -> np.ndarray:
    """Ids of the geoms whose body lies in the subtree of body ``root``."""
    bodies = np.arange(model.nbody)
    inside = bodies == root
    for b in bodies:  # parents come before children in MuJoCo's body order
        if b and inside[model.body_parentid[b]]:
            inside[b] = True
    return np.flatnonzero(inside[model.geom_bodyid])


def geom_corners(model, data, geoms: np.ndarray) -> np.ndarray:
    """World coordinates of the 8 corners of each geom's local bounding box, [N*8, 3]."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    out = []
    for g in geoms:
        c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        rot = data.geom_xmat[g].reshape(3, 3)
        out.append(data.geom_xpos[g] + (c + signs * h) @ rot.T)
    return np.concatenate(out) if out else np.zeros((0, 3))


@dataclass
class Footprint:
    """An object's collision extent now: centre, bottom/top z, horizontal axes and half-sizes."""

    center: np.ndarray  # horizontal centre of the footprint (x, y) and body z
    bottom: float
    top: float
    axes: np.ndarray  # [2, 2]: the body's x and y axes projected on the table, unit length
    half: np.ndarray  # half-size along each axis


def footprint(model, data, body: int) -> Footprint:
    geoms = subtree_geoms(model, body)
    col = geoms[model.geom_group[geoms] == 0]
    pts = geom_corners(model, data, col if len(col) else geoms)
    rot = data.xmat[body].reshape(3, 3)
    axes = []
    for k in (0, 1):
        a = rot[:2, k]
        n = np.linalg.norm(a)
        axes.append(a / n if n > 1e-6 else np.eye(2)[k])
    axes = np.array(axes)
    origin = data.xpos[body][:2]
    proj = (pts[:, :2] - origin) @ axes.T  # [N, 2] coordinates along the body's horizontal axes
    lo, hi = proj.min(0), proj.max(0)
    mid = (lo + hi) / 2
    center = np.r_[origin + mid @ axes, data.xpos[body][2]]
    return Footprint(center=center, bottom=float(pts[:, 2].min()), top=float(pts[:, 2].max()),
                     axes=axes, half=(hi - lo) / 2)


def goal_objects(env) -> tuple[str, str, str]:
    """(predicate, object to move, where it goes) from the BDDL goal: ``on`` / ``in`` only."""
    goal = env.parsed_problem["goal_state"]
    if len(goal) != 1 or goal[0][0].lower() not in ("on", "in"):
        raise ValueError(f"the LIBERO expert handles one (On a b) or (In a b) goal; this task's is {goal}")
    pred, obj, target = goal[0][0].lower(), goal[0][1], goal[0][2]
    return pred, obj, target


def _wrap_half_turn(a: float) -> float:
    """An angle modulo pi, in [-pi/2, pi/2) (a gripper is symmetric under a half turn)."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


class LiberoPickPlaceExpert:
    """Scripted pick-and-place on privileged state for (On obj target) / (In obj region) goals."""

    scripted = True

    def __init__(self, task, gain: float = 1.0, **_):
        from .libero import RECORDABLE_SUITES

        if getattr(task, "suite", None) not in RECORDABLE_SUITES:
            raise ValueError(f"the LIBERO expert records {', '.join(RECORDABLE_SUITES)}; "
                             f"got suite {getattr(task, 'suite', None)!r}")
        self.task = task
        self.gain = gain
        self.reset()

    def reset(self) -> None:
        """Plan for the task's current scene (call after ``task.reset``)."""
        env = self.task.env.env
        self.pred, self.obj_name, self.target_name = goal_objects(env)
        self.obj_body = env.obj_body_id[self.obj_name]
        self.target_body = self._target_body(env, self.target_name)
        self.phase, self.t_phase = "above", 0
        self.plan: dict[str, np.ndarray | float] = {}
        self.reasons: list[str] = []
        self._plan_grasp()

    # ---- scene ---------------------------------------------------------------------------
    @staticmethod
    def _target_body(env, name: str) -> int:
        """The body of the place target: an object, or the object owning a region (``basket_1_contain_region``)."""
        if name in env.obj_body_id:
            return env.obj_body_id[name]
        for obj in sorted(env.obj_body_id, key=len, reverse=True):
            if name.startswith(obj + "_"):
                return env.obj_body_id[obj]
        raise ValueError(f"the LIBERO expert cannot find the place target {name!r} among {sorted(env.obj_body_id)}")

    @property
    def sim(self):
        return self.task.env.env.sim  # a hard reset builds a new MjSim: never cache it

    def _fp(self, body: int) -> Footprint:
        return footprint(self.sim.model._model, self.sim.data._data, body)

    def eef(self) -> np.ndarray:
        return np.array(self.task._obs["robot0_eef_pos"], dtype=float)

    def _closing_axis_angle(self) -> float:
        """World yaw of the gripper's closing axis (its grip site's x axis)."""
        site = self.sim.model.site_name2id("gripper0_grip_site")
        x_axis = self.sim.data.site_xmat[site].reshape(3, 3)[:, 0]
        return float(np.arctan2(x_axis[1], x_axis[0]))

    def _plan_grasp(self) -> None:
        fp = self._fp(self.obj_body)
        rim = any(k in self.obj_name for k in RIM_GRASP)
        height = fp.top - fp.bottom
        if rim:
            # fingers across the wall, closing radially: keep the home pose's closing axis and
            # grasp the rim point on it that is nearer the gripper
            yaw = _wrap_half_turn(self._closing_axis_angle())
            if fp.bottom > self._support_height() + 0.08:
                # raised inside a fixture (a drawer): close along x, on the rim point facing the robot,
                # so the hand's long side stays clear of the drawer's walls
                yaw = 0.0
            closing = np.array([np.cos(yaw), np.sin(yaw)])
            side = 1.0 if float((self.eef()[:2] - fp.center[:2]) @ closing) >= 0 else -1.0
            offset = side * closing * (float(fp.half.max()) - 0.012)
            grasp_z = fp.top - 0.022
        else:
            narrow = int(np.argmin(fp.half))
            if fp.half[narrow] * 2 > MAX_GRASP_WIDTH:
                self.reasons.append(f"{self.obj_name} is {2 * fp.half[narrow]:.3f} m across its narrow side")
            ax = fp.axes[narrow]
            yaw = _wrap_half_turn(float(np.arctan2(ax[1], ax[0])))
            offset = np.zeros(2)
            grasp_z = max(fp.bottom + 0.012, fp.top - 0.035) if height > 0.05 else fp.bottom + 0.5 * height
        self.plan = {"yaw": yaw, "offset": offset, "grasp_z": grasp_z, "height": height,
                     "bottom_below_grasp": grasp_z - fp.bottom}

    def _support_height(self) -> float:
        """The lowest bottom among the task's objects: the table (or floor) height."""
        return min(self._fp(b).bottom for b in self.task.env.env.obj_body_id.values())

    # ---- control -------------------------------------------------------------------------
    def _goto(self, goal: np.ndarray, grip: float, speed: float = 1.0, yaw: float | None = None) -> np.ndarray:
        a = np.zeros(7)
        a[:3] = np.clip((goal - self.eef()) / 0.05 * self.gain, -speed, speed)
        if yaw is not None:
            err = _wrap_half_turn(yaw - self._closing_axis_angle())
            a[5] = np.clip(err / 0.5, -0.5, 0.5)
        a[6] = grip
        return np.clip(a, -1.0, 1.0)

    def _next(self, phase: str) -> None:
        self.phase, self.t_phase = phase, 0

    def act(self) -> np.ndarray:
        self.t_phase += 1
        p = self.plan
        eef = self.eef()
        obj = self._fp(self.obj_body)
        grasp = np.r_[obj.center[:2] + p["offset"], p["grasp_z"]]
        if self.phase == "above":
            goal = grasp + np.array([0, 0, 0.10])
            yaw_err = abs(_wrap_half_turn(p["yaw"] - self._closing_axis_angle()))
            if np.linalg.norm((goal - eef)[:2]) < 0.008 and abs(goal[2] - eef[2]) < 0.03 and yaw_err < 0.05:
                self._next("descend")
            if self.t_phase > 120:
                self.reasons.append("never reached the pre-grasp pose")
                self._next("descend")
            return self._goto(goal, -1.0, yaw=p["yaw"])
        if self.phase == "descend":
            if abs(grasp[2] - eef[2]) < 0.006 or self.t_phase > 40:
                self._next("close")
            return self._goto(grasp, -1.0, speed=0.6, yaw=p["yaw"])
        if self.phase == "close":
            if self.t_phase >= 12:
                self.plan["lift_from"] = eef.copy()
                self.plan["hold_offset"] = eef[:2] - obj.center[:2]
                self._next("lift")
            return self._goto(grasp, 1.0, speed=0.3, yaw=p["yaw"])
        tgt = self._fp(self.target_body)
        carry_z = max(tgt.top, self.plan["lift_from"][2]) + 0.06 + p["bottom_below_grasp"]
        place_xy = tgt.center[:2] + self.plan["hold_offset"]
        if self.phase == "lift":
            goal = np.r_[self.plan["lift_from"][:2], carry_z]
            if eef[2] > carry_z - 0.02 or self.t_phase > 60:
                self._next("carry")
            return self._goto(goal, 1.0, speed=0.6, yaw=p["yaw"])
        if self.phase == "carry":
            goal = np.r_[place_xy, carry_z]
            if np.linalg.norm((goal - eef)[:2]) < 0.01 or self.t_phase > 120:
                self._next("lower")
            return self._goto(goal, 1.0, yaw=p["yaw"])
        if self.phase == "lower":
            rest = (tgt.top if self.pred == "on" else tgt.bottom + 0.6 * (tgt.top - tgt.bottom))
            goal = np.r_[place_xy, rest + p["bottom_below_grasp"] + 0.015]
            if abs(goal[2] - eef[2]) < 0.01 or self.t_phase > 60:
                self._next("release")
            return self._goto(goal, 1.0, speed=0.4, yaw=p["yaw"])
        if self.phase == "release":
            if self.t_phase >= 10:
                self._next("retreat")
            return self._goto(eef, -1.0, speed=0.2)
        return self._goto(eef + np.array([0, 0, 0.05]), -1.0, speed=0.5)

"""The built-in task: pick up the cube the instruction names, among distractor cubes.

Real MuJoCo physics and rendering through robosuite (Panda arm, OSC_POSE delta control, like
LIBERO). Randomised placements; the instruction names the target's colour; success is the
simulator's own predicate (target lifted above the table); ground-truth affordance masks come
from MuJoCo's segmentation render of the target's geoms, per camera.

This module imports numpy and robosuite only: it runs in the sim venv.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1),
    "green": (0.1, 0.7, 0.15),
    "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.55, 0.15, 0.75),
}


@dataclasses.dataclass
class PickCubeSpec:
    """Task settings; every field is written into recorded datasets and evaluation results."""

    num_objects: int = 3
    colours: tuple[str, ...] = ("red", "green", "blue")
    cube_half_size: float = 0.024
    x_range: tuple[float, float] = (-0.10, 0.10)
    y_range: tuple[float, float] = (-0.16, 0.16)
    yaw_range: float = 0.4
    min_separation: float = 0.09
    lift_height: float = 0.05
    control_freq: int = 10
    horizon: int = 80
    image_size: int = 128
    cameras: tuple[str, ...] = ("primary", "wrist")

    def __post_init__(self) -> None:
        unknown = [c for c in self.colours if c not in COLOURS]
        if unknown:
            raise ValueError(f"pick_cube: unknown colours {unknown}; known: {sorted(COLOURS)}")
        if not 1 <= self.num_objects <= len(self.colours):
            raise ValueError(
                f"pick_cube: num_objects={self.num_objects} must be between 1 and the number of "
                f"colours ({len(self.colours)}), since each cube has its own colour"
            )
        bad = [c for c in self.cameras if c not in CAMERA_NAMES]
        if bad:
            raise ValueError(f"pick_cube: unknown cameras {bad}; known: {sorted(CAMERA_NAMES)}")


# Our view name -> robosuite camera name.
CAMERA_NAMES = {"primary": "primary", "wrist": "robot0_eye_in_hand"}
# A camera in front of and above the table, framing the whole placement region.
PRIMARY_CAMERA_POS = (0.56, 0.0, 1.26)
PRIMARY_CAMERA_QUAT = (0.6532815, 0.2705981, 0.2705981, 0.6532815)  # w, x, y, z: 45 deg down
PRIMARY_CAMERA_FOVY = 42


def _make_env_class():
    from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
    from robosuite.models.arenas import TableArena
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask

    class PickCubeEnv(ManipulationEnv):
        def __init__(self, spec: PickCubeSpec, **kwargs):
            self.spec = spec
            self.table_full_size = (0.8, 0.8, 0.05)
            self.table_offset = np.array((0.0, 0.0, 0.8))
            self.placements: list[tuple[np.ndarray, float]] = []
            super().__init__(**kwargs)

        def reward(self, action=None):
            return float(self._check_success())

        def _load_model(self):
            super()._load_model()
            xpos = self.robots[0].robot_model.base_xpos_offset["table"](self.table_full_size[0])
            self.robots[0].robot_model.set_base_xpos(xpos)
            arena = TableArena(table_full_size=self.table_full_size, table_offset=self.table_offset)
            arena.set_origin([0, 0, 0])
            arena.set_camera("primary", PRIMARY_CAMERA_POS, PRIMARY_CAMERA_QUAT,
                             camera_attribs={"fovy": str(PRIMARY_CAMERA_FOVY)})
            h = self.spec.cube_half_size
            self.cubes = [
                BoxObject(name=f"cube_{c}", size=[h, h, h], rgba=[*COLOURS[c], 1.0],
                          density=300.0, friction=(1.5, 0.005, 0.0001))
                for c in self.spec.colours
            ]
            self.model = ManipulationTask(
                mujoco_arena=arena,
                mujoco_robots=[r.robot_model for r in self.robots],
                mujoco_objects=self.cubes,
            )

        def _setup_references(self):
            super()._setup_references()
            self.cube_body_ids = [self.sim.model.body_name2id(c.root_body) for c in self.cubes]
            self.cube_geom_ids = [
                np.array([self.sim.model.geom_name2id(g) for g in c.contact_geoms + c.visual_geoms])
                for c in self.cubes
            ]

        def _reset_internal(self):
            super()._reset_internal()
            for (pos, yaw), cube in zip(self.placements, self.cubes):
                quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])  # w x y z
                self.sim.data.set_joint_qpos(cube.joints[0], np.concatenate([pos, quat]))

        def _check_success(self):
            return False  # the task wrapper owns the predicate (it knows the target)

    return PickCubeEnv


class PickCubeTask:
    """One environment instance; `reset(seed)` draws a scene, `step(action)` advances it."""

    name = "pick_cube"
    action_dim = 7
    state_dim = 8

    def __init__(self, spec: PickCubeSpec | None = None, render_size: int | None = None):
        import robosuite

        self.spec = spec or PickCubeSpec()
        self.size = render_size or self.spec.image_size
        controller = robosuite.load_composite_controller_config(controller="BASIC", robot="Panda")
        env_cls = _make_env_class()
        self.env = env_cls(
            self.spec,
            robots="Panda",
            controller_configs=controller,
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=False,
            control_freq=self.spec.control_freq,
            horizon=10_000,
            ignore_done=True,
            hard_reset=False,
        )
        self._renderer = None
        self._scene_option = None
        self.target = 0
        self.instruction = ""
        self.steps = 0
        self._obs: dict[str, Any] = {}

    # ---- scene sampling ------------------------------------------------------------------
    def _sample_scene(self, rng: np.random.Generator) -> tuple[list[int], list[tuple[np.ndarray, float]]]:
        s = self.spec
        chosen = list(rng.choice(len(s.colours), size=s.num_objects, replace=False))
        placements: list[tuple[np.ndarray, float]] = [
            (np.array([0.0, 0.0, -5.0 - i]), 0.0) for i in range(len(s.colours))
        ]  # unused cubes parked below the floor, out of view
        xy: list[np.ndarray] = []
        for _ in range(s.num_objects):
            for _attempt in range(1000):
                p = np.array([rng.uniform(*s.x_range), rng.uniform(*s.y_range)])
                if all(np.linalg.norm(p - q) >= s.min_separation for q in xy):
                    break
            else:
                raise RuntimeError("pick_cube: could not place the cubes apart; widen x_range/y_range")
            xy.append(p)
        z = self.env.table_offset[2] + s.cube_half_size + 0.001
        for idx, p in zip(chosen, xy):
            placements[idx] = (np.array([p[0], p[1], z]), float(rng.uniform(-s.yaw_range, s.yaw_range)))
        return chosen, placements

    def reset(self, seed: int) -> dict[str, Any]:
        rng = np.random.default_rng(seed)
        chosen, self.env.placements = self._sample_scene(rng)
        self.target = int(chosen[int(rng.integers(len(chosen)))])
        self.present = chosen
        self.instruction = f"pick up the {self.spec.colours[self.target]} cube"
        self._obs = self.env.reset()
        self.steps = 0
        self._diag = {"closed": False, "close_step": None, "grasp_xy_err_cm": None, "grasp_z_above_cm": None,
                      "nearest_cube_at_close": None, "max_lift_cm": {}}
        return self._obs

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"pick_cube: action must have {self.action_dim} values, got {action.shape}")
        if action[-1] > 0 and not self._diag["closed"]:
            self._note_close()
        self._obs, _, _, _ = self.env.step(np.clip(action, -1.0, 1.0))
        self.steps += 1
        rest = self.env.table_offset[2] + self.spec.cube_half_size
        lifts = self._diag["max_lift_cm"]
        for i in self.present:
            lifts[i] = max(lifts.get(i, 0.0), 100.0 * float(self.cube_pos(i)[2] - rest))

    # ---- diagnostics (privileged; for failure analysis only, never sent to the policy) ---------
    def _note_close(self) -> None:
        """Where the gripper was, relative to the target, when the policy first closed it."""
        eef = self.eef_pos()
        d = self._diag
        d.update(closed=True, close_step=self.steps)
        err = eef - self.cube_pos()
        d["grasp_xy_err_cm"] = round(100.0 * float(np.linalg.norm(err[:2])), 2)
        d["grasp_z_above_cm"] = round(100.0 * float(err[2]), 2)
        dist = {i: float(np.linalg.norm((eef - self.cube_pos(i))[:2])) for i in self.present}
        d["nearest_cube_at_close"] = self.spec.colours[min(dist, key=dist.get)]

    def episode_info(self) -> dict[str, Any]:
        """The episode's outcome class and grasp geometry (see :func:`outcome`)."""
        d = self._diag
        lifts = {self.spec.colours[i]: round(v, 2) for i, v in d["max_lift_cm"].items()}
        target = self.spec.colours[self.target]
        return {"outcome": outcome(self.success(), d["closed"], lifts, target),
                "close_step": d["close_step"], "grasp_xy_err_cm": d["grasp_xy_err_cm"],
                "grasp_z_above_cm": d["grasp_z_above_cm"], "nearest_cube_at_close": d["nearest_cube_at_close"],
                "max_lift_cm": lifts}

    # ---- observations --------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """eef position (3), eef orientation as axis-angle (3), gripper finger qpos (2): LIBERO's layout."""
        o = self._obs
        return np.concatenate(
            [o["robot0_eef_pos"], _quat_to_axis_angle(o["robot0_eef_quat"]), o["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def _get_renderer(self):
        """Our own offscreen renderer: no MSAA and no table reflection, which halves the cost of a
        frame on Mesa's CPU rasteriser (28 vs 77 ms at 128x128) and changes nothing the policy needs."""
        import mujoco

        if self._renderer is None:
            model = self.env.sim.model._model
            model.vis.quality.offsamples = 0
            self._renderer = mujoco.Renderer(model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            # geom group 0 holds robosuite's coloured collision geoms; draw the visual meshes only
            self._scene_option = mujoco.MjvOption()
            self._scene_option.geomgroup[0] = 0
        return self._renderer

    def render(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per view, a uint8 HxWx3 image, top row first."""
        r = self._get_renderer()
        out = {}
        for v in views or self.spec.cameras:
            r.update_scene(self.env.sim.data._data, camera=CAMERA_NAMES[v], scene_option=self._scene_option)
            out[v] = r.render().copy()
        return out

    def target_masks(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per view, a bool HxW mask of the target cube's pixels (MuJoCo segmentation render)."""
        import mujoco

        ids = self.env.cube_geom_ids[self.target]
        r = self._get_renderer()
        out = {}
        r.enable_segmentation_rendering()
        try:
            for v in views or self.spec.cameras:
                r.update_scene(self.env.sim.data._data, camera=CAMERA_NAMES[v], scene_option=self._scene_option)
                seg = r.render()  # [..., 0] object id, [..., 1] object type
                geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
                out[v] = geom & np.isin(seg[..., 0], ids)
        finally:
            r.disable_segmentation_rendering()
        return out

    # ---- privileged state (expert, success) ----------------------------------------------
    def cube_pos(self, index: int | None = None) -> np.ndarray:
        i = self.target if index is None else index
        return np.array(self.env.sim.data.body_xpos[self.env.cube_body_ids[i]])

    def cube_yaw(self, index: int | None = None) -> float:
        i = self.target if index is None else index
        w, x, y, z = self.env.sim.data.body_xquat[self.env.cube_body_ids[i]]
        return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    def eef_pos(self) -> np.ndarray:
        return np.array(self._obs["robot0_eef_pos"])

    def success(self) -> bool:
        """The target is lifted `lift_height` above its resting height and no other cube is."""
        rest = self.env.table_offset[2] + self.spec.cube_half_size
        lifted = [self.cube_pos(i)[2] > rest + self.spec.lift_height for i in self.present]
        return bool(lifted[self.present.index(self.target)] and sum(lifted) == 1)  # a Python bool (JSON)

    def metadata(self) -> dict[str, Any]:
        return {"task": self.name, "spec": dataclasses.asdict(self.spec), "action_dim": self.action_dim,
                "state_dim": self.state_dim, "control_freq": self.spec.control_freq}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


#: episode outcome classes (``episode_info()["outcome"]``), the failure analysis' categories
OUTCOMES = ("success", "wrong_cube", "never_closed", "missed_grasp", "lifted_too_low")


def outcome(success: bool, closed: bool, max_lift_cm: dict[str, float], target: str) -> str:
    """``success``; ``wrong_cube`` (another cube rose >= 1 cm); ``never_closed`` (the gripper never
    closed); ``missed_grasp`` (closed, the target rose < 1 cm); ``lifted_too_low`` (the target rose,
    but not to the success height: it slipped, or the episode ran out)."""
    if success:
        return "success"
    if any(v >= 1.0 for c, v in max_lift_cm.items() if c != target):
        return "wrong_cube"
    if not closed:
        return "never_closed"
    if max_lift_cm.get(target, 0.0) < 1.0:
        return "missed_grasp"
    return "lifted_too_low"


def _quat_to_axis_angle(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in q_xyzw)
    w = max(-1.0, min(1.0, w))
    den = np.sqrt(max(1.0 - w * w, 0.0))
    if den < 1e-8:
        return np.zeros(3)
    angle = 2.0 * np.arccos(w)
    return np.array([x, y, z]) / den * angle


class PickCubeExpert:
    """Scripted expert on privileged state: above the target, down, close, lift.

    Proportional OSC_POSE delta commands (one action unit = 5 cm or 0.5 rad per step)."""

    def __init__(self, task: PickCubeTask, gain: float = 1.0, noise: float = 0.0,
                 rng: np.random.Generator | None = None):
        self.task = task
        self.gain = gain
        self.noise = noise
        self.rng = rng or np.random.default_rng(0)
        self.phase = "approach"
        self.t_phase = 0

    def reset(self) -> None:
        self.phase, self.t_phase = "approach", 0

    def _goto(self, goal: np.ndarray, grip: float, yaw_err: float = 0.0) -> np.ndarray:
        delta = (goal - self.task.eef_pos()) / 0.05 * self.gain
        a = np.zeros(7)
        a[:3] = np.clip(delta, -1.0, 1.0)
        a[5] = np.clip(-yaw_err / 0.5, -1.0, 1.0)
        a[6] = grip
        if self.noise > 0:
            a[:3] += self.rng.normal(0.0, self.noise, 3)
        return np.clip(a, -1.0, 1.0)

    def act(self) -> np.ndarray:
        cube = self.task.cube_pos()
        eef = self.task.eef_pos()
        above = cube + np.array([0.0, 0.0, 0.10])
        grasp = cube + np.array([0.0, 0.0, 0.0])
        self.t_phase += 1
        if self.phase == "approach":
            if np.linalg.norm((above - eef)[:2]) < 0.01 and abs(above[2] - eef[2]) < 0.03:
                self.phase, self.t_phase = "descend", 0
            return self._goto(above, -1.0)
        if self.phase == "descend":
            if abs(grasp[2] - eef[2]) < 0.008 or self.t_phase > 20:
                self.phase, self.t_phase = "close", 0
            return self._goto(grasp, -1.0)
        if self.phase == "close":
            if self.t_phase >= 4:
                self.phase, self.t_phase = "lift", 0
            return self._goto(grasp, 1.0)
        return self._goto(grasp + np.array([0.0, 0.0, 0.15]), 1.0)

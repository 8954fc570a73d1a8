"""LIBERO through its own benchmark API: the suites' BDDL tasks, fixed init states and predicates.

An episode is (suite, task id, init-state index): ``reset(seed, suite=, task_id=, init_state=)``
builds ``libero.libero.envs.OffScreenRenderEnv`` for the suite's task (kept while the next episode
is the same task), resets it and loads the suite's fixed init state with ``set_init_state``, as
the reference evaluation does. Success is the env's own predicate (``done`` of the last step,
which LIBERO sets to ``check_success()``). Observations are LIBERO's: camera images as its
sensors render them (bottom row first: the protocol's ``rotate_180`` turns them the way the
LeRobot LIBERO datasets store them), state = eef position (3) + eef orientation as axis-angle
(3) + gripper finger qpos (2), the LeRobot LIBERO convention, and the task's language
instruction from the benchmark.

Speed: LIBERO renders both cameras after every control step (~100-200 ms a frame on Mesa's CPU
rasteriser, 20x the physics), while the policy looks only every ``execute_steps``. The adapter
swaps each camera sensor for a gate: ``observe_next_step()`` (called by the worker before the
step whose observation the policy will see) lets the real sensor run in that step, every other
step gets a placeholder. The sensors' sampling clocks run as usual, so the frames the policy
gets are exactly the ones the env would have produced with every frame rendered.

This module imports numpy only at import time (the training side reads ``SUITES`` and the spec to
validate a config); ``libero`` (which imports torch and robosuite 1.4) is imported when the task
is built, in the LIBERO venv (``tools/setup_libero_venv.sh``).
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from .pick_cube import _quat_to_axis_angle  # robosuite's quat2axisangle, (x, y, z, w) in

os.environ.setdefault("MUJOCO_GL", "egl")

#: suite -> number of tasks (each has 50 fixed init states), in LIBERO's task order 0
SUITES: dict[str, int] = {
    "libero_spatial": 10,
    "libero_object": 10,
    "libero_goal": 10,
    "libero_10": 10,
    "libero_90": 90,
}
#: what ``suite=all`` means: the four suites the LIBERO results are reported on
STANDARD_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
INIT_STATES_PER_TASK = 50
CAMERAS = ("agentview", "robot0_eye_in_hand")
RENDERERS = ("libero", "fast")
#: the suites the scripted expert (affordvla_sim.tasks.libero_expert) records: one (On a b) / (In a b) goal each
RECORDABLE_SUITES = ("libero_spatial", "libero_object")
#: recorded datasets: camera -> (policy view: mask column ``affordance_mask.<view>``, dataset camera key
#: ``observation.images.<key>``), the LeRobot LIBERO layout (shared/SPEC.md)
RECORD_VIEWS = {"agentview": ("primary", "image"), "robot0_eye_in_hand": ("wrist", "wrist_image")}


@dataclasses.dataclass
class LiberoSpec:
    """Env settings shared by every episode of a job (written into every result)."""

    camera_size: int = 256      # rendered side (the LeRobot LIBERO datasets are 256x256 renders)
    cameras: tuple[str, ...] = CAMERAS
    control_freq: int = 20      # LIBERO's default
    env_seed: int = 0           # env.seed() once per built env, as the reference evaluation does
    render_every_step: bool = False  # true: no sensor gating (LIBERO's own cost; for checking)
    # "libero": LIBERO's camera sensors (MSAA, reflections: the look of the LeRobot LIBERO datasets);
    # "fast": camera observables off and our own MuJoCo renderer without MSAA or reflections, the
    # visual meshes only (~4x cheaper a frame on Mesa's CPU rasteriser). Recording and evaluation
    # of one policy must use the same one (the CPU-scale experiments set "fast" on both sides).
    renderer: str = "libero"
    wait_steps: int = 10     # recording: no-op steps before the first recorded frame (the protocol's)
    record_horizon: int = 300  # recording: steps before an expert episode counts as failed

    def __post_init__(self) -> None:
        bad = [c for c in self.cameras if c not in CAMERAS]
        if bad:
            raise ValueError(f"libero: unknown cameras {bad}; known: {list(CAMERAS)}")
        if self.renderer not in RENDERERS:
            raise ValueError(f"libero: renderer={self.renderer!r}; options: {', '.join(RENDERERS)}")
        if self.camera_size < 16:
            raise ValueError(f"libero: camera_size={self.camera_size} is too small")


def resolve_suites(suite: Any) -> list[str]:
    """``all`` / a name / a list of names -> suite names; unknown names fail naming the options."""
    if suite is None:
        raise ValueError(f"libero needs suite=NAME, a list, or all; suites: {', '.join(SUITES)}")
    names = [suite] if isinstance(suite, str) else list(suite)
    out: list[str] = []
    for n in names:
        for s in (STANDARD_SUITES if n == "all" else (n,)):
            if s not in SUITES:
                raise ValueError(f"unknown LIBERO suite {s!r}; suites: {', '.join(SUITES)} (or all = "
                                 f"{', '.join(STANDARD_SUITES)})")
            if s not in out:
                out.append(s)
    return out


def libero_config_path() -> Path:
    """Where the setup script wrote LIBERO's config.yaml: $LIBERO_CONFIG_PATH, else <venv>/libero."""
    return Path(os.environ.get("LIBERO_CONFIG_PATH") or Path(sys.prefix) / "libero")


def _import_libero():
    cfg = libero_config_path()
    if not (cfg / "config.yaml").is_file():
        raise RuntimeError(f"no LIBERO config at {cfg}/config.yaml (LIBERO would prompt or write "
                           "~/.libero): run `bash tools/setup_libero_venv.sh`")
    os.environ["LIBERO_CONFIG_PATH"] = str(cfg)
    from libero.libero import benchmark
    from libero.libero.envs import OffScreenRenderEnv

    return benchmark, OffScreenRenderEnv


class _GatedSensor:
    """Runs the real camera sensor only while ``open``; otherwise returns a placeholder frame."""

    def __init__(self, sensor, shape: tuple[int, ...]):
        self.sensor = sensor
        self.placeholder = np.zeros(shape, np.uint8)
        self.open = True
        self.__name__ = getattr(sensor, "__name__", "camera_rgb")
        self.__modality__ = getattr(sensor, "__modality__", "image")  # robosuite's Observable reads it

    def __call__(self, obs_cache):
        if self.open:
            return self.sensor(obs_cache)
        return self.placeholder


class LiberoTask:
    """One worker's LIBERO env; rebuilt when an episode asks for another (suite, task)."""

    name = "libero"
    action_dim = 7
    state_dim = 8
    record_views = RECORD_VIEWS
    record_rotate_180 = True  # the LeRobot LIBERO datasets hold the frames turned 180 degrees

    def __init__(self, spec: LiberoSpec | None = None, render_size: int | None = None):
        self.spec = spec or LiberoSpec()
        self.size = render_size or self.spec.camera_size
        self._benchmark, self._env_cls = self._import_benchmark()
        self._suites: dict[str, Any] = {}
        self._init_states: dict[tuple[str, int], np.ndarray] = {}
        self.env = None
        self.key: tuple[str, int] | None = None
        self.suite = ""
        self.task_id = -1
        self.task_name = ""
        self.instruction = ""
        self.steps = 0
        self._obs: dict[str, Any] = {}
        self._done = False
        self._gates: dict[str, _GatedSensor] = {}
        self._observe_next = False
        self._fresh = False
        self.timing: dict[str, float] = {}
        self._renderer = None
        self._renderer_model = None
        self._scene_option = None
        self.placement_seed: int | None = None
        self.init_state: int | None = None

    @staticmethod
    def _import_benchmark():
        """(benchmark module, env class) of the LIBERO package this task runs."""
        return _import_libero()

    # ---- episodes ------------------------------------------------------------------------
    def _suite(self, suite: str):
        if suite not in self._suites:
            if suite not in SUITES:
                raise ValueError(f"unknown LIBERO suite {suite!r}; suites: {', '.join(SUITES)}")
            self._suites[suite] = self._benchmark.get_benchmark_dict()[suite]()
        return self._suites[suite]

    def init_states(self, suite: str, task_id: int) -> np.ndarray:
        key = (suite, task_id)
        if key not in self._init_states:
            self._init_states[key] = np.asarray(self._suite(suite).get_task_init_states(task_id))
        return self._init_states[key]

    def _build(self, suite: str, task_id: int) -> None:
        bench = self._suite(suite)
        if not 0 <= task_id < bench.n_tasks:
            raise ValueError(f"{suite} has tasks 0..{bench.n_tasks - 1}, got task_id={task_id}")
        self.close_env()
        t0 = time.perf_counter()
        task = bench.get_task(task_id)
        extra = {"use_camera_obs": False} if self._fast else {}
        self.env = self._env_cls(bddl_file_name=bench.get_task_bddl_file_path(task_id),
                                 camera_names=list(CAMERAS), camera_heights=self.spec.camera_size,
                                 camera_widths=self.spec.camera_size, control_freq=self.spec.control_freq,
                                 **extra)
        self.env.seed(self.spec.env_seed)
        self.key, self.suite, self.task_id, self.task_name = (suite, task_id), suite, task_id, task.name
        self.instruction = str(task.language)
        self.timing["env_build_s"] = time.perf_counter() - t0

    @property
    def _fast(self) -> bool:
        return getattr(self.spec, "renderer", "libero") == "fast"

    def _gate_sensors(self) -> None:
        """(Re)wrap the camera sensors: a hard reset installs fresh ones."""
        self._gates = {}
        if self.spec.render_every_step or self._fast:
            return
        env = self.env.env
        for cam in CAMERAS:
            name = f"{cam}_image"
            obs = env._observables[name]
            sensor = obs._sensor
            if not isinstance(sensor, _GatedSensor):
                sensor = _GatedSensor(sensor, (self.spec.camera_size, self.spec.camera_size, 3))
                obs._sensor = sensor  # set_sensor() would re-run the sensor to check it: not needed
            self._gates[cam] = sensor

    def _set_gates(self, open_: bool) -> None:
        for g in self._gates.values():
            g.open = open_

    def reset(self, seed: int, suite: str | None = None, task_id: int | None = None,
              init_state: int | None = None, placement_seed: int | None = None) -> dict[str, Any]:
        """An episode of ``suite``'s task ``task_id``: from its fixed init state ``init_state``
        (default: ``seed``), as the benchmark evaluates; or, with ``placement_seed``, from a scene
        LIBERO's own placement samplers draw (its BDDL regions) with numpy's global generator
        seeded by it, as the recorder starts its demonstrations (disjoint from the fixed ones)."""
        if suite is None or task_id is None:
            raise ValueError("a LIBERO episode needs suite and task_id (and init_state; default: seed)")
        task_id = int(task_id)
        self.timing = {}
        self.placement_seed = None if placement_seed is None else int(placement_seed)
        if self.placement_seed is None:
            init_state = int(seed if init_state is None else init_state)
            states = self.init_states(suite, task_id)
            if not 0 <= init_state < len(states):
                raise ValueError(f"{suite} task {task_id} has init states 0..{len(states) - 1}, got {init_state}")
        if self.key != (suite, task_id):
            self._build(suite, task_id)
        t0 = time.perf_counter()
        self._set_gates(True)
        if self.placement_seed is not None:
            np.random.seed(self.placement_seed % 2**32)  # robosuite's placement samplers draw from it
            self._obs = self.env.reset()
            self.init_state = None
        else:
            self.env.reset()
            self._gate_sensors()
            self._set_gates(True)
            self._obs = self.env.set_init_state(states[init_state])  # forces every observable: real frames
            self.init_state = init_state
        self._set_gates(False)
        self._fresh = not self._fast
        self._observe_next = False
        self._done = bool(self.env.check_success())
        self.steps = 0
        self.timing["env_reset_s"] = time.perf_counter() - t0
        return self._obs

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel), the layout of LIBERO's init states."""
        return np.asarray(self.env.sim.get_state().flatten())

    def observe_next_step(self) -> None:
        """The policy will see the observation after the next step: render it (real sensors)."""
        self._observe_next = True

    def step(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.action_dim,):
            raise ValueError(f"libero: action must have {self.action_dim} values, got {action.shape}")
        observe = (self._observe_next or not self._gates) and not self._fast
        self._set_gates(observe)
        try:
            self._obs, _, done, _ = self.env.step(action)
        finally:
            self._set_gates(False)
        self._fresh, self._observe_next = observe, False
        self._done = bool(done)  # LIBERO's step sets done = check_success()
        self.steps += 1

    # ---- observations --------------------------------------------------------------------
    def state(self) -> np.ndarray:
        """eef position (3), eef orientation as axis-angle (3), gripper finger qpos (2)."""
        o = self._obs
        return np.concatenate(
            [o["robot0_eef_pos"], _quat_to_axis_angle(o["robot0_eef_quat"]), o["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def render(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per camera, a uint8 HxWx3 image as LIBERO's observation has it (bottom row first).

        After a step that was announced with ``observe_next_step`` (and after reset) these are the
        env's own sensor frames; otherwise the current state is rendered the same way (the frames
        saved for videos)."""
        out = {}
        for v in views or self.spec.cameras:
            if v not in CAMERAS:
                raise ValueError(f"libero: unknown camera {v!r}; known: {list(CAMERAS)}")
            if self._fast:
                out[v] = self._render_fast(v, segmentation=False)
            elif self._fresh:
                out[v] = np.array(self._obs[f"{v}_image"], dtype=np.uint8)
            else:
                out[v] = np.array(self.env.sim.render(camera_name=v, width=self.size, height=self.size),
                                  dtype=np.uint8)
        return out

    def _get_renderer(self):
        import mujoco

        model = self.env.sim.model._model
        if self._renderer is None or self._renderer_model is not model:  # a hard reset builds a new model
            if self._renderer is not None:
                self._renderer.close()
            model.vis.quality.offsamples = 0
            self._renderer = mujoco.Renderer(model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self._renderer_model = model
            self._scene_option = mujoco.MjvOption()
            self._scene_option.geomgroup[0] = 0  # collision geoms hidden: the visual meshes only
        return self._renderer

    def _render_fast(self, camera: str, segmentation: bool) -> np.ndarray:
        """One frame from our renderer, bottom row first like LIBERO's sensors (or the segmentation)."""
        r = self._get_renderer()
        r.update_scene(self.env.sim.data._data, camera=camera, scene_option=self._scene_option)
        if segmentation:
            r.enable_segmentation_rendering()
            try:
                return r.render()[::-1].copy()
            finally:
                r.disable_segmentation_rendering()
        return r.render()[::-1].copy()

    def target_masks(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per camera, a bool HxW mask (bottom row first, like the frames) of the pixels of the
        object the task's goal moves (for LIBERO-Spatial: the bowl the instruction names),
        from MuJoCo's segmentation render of that object's geoms."""
        import mujoco

        from .libero_expert import goal_objects, subtree_geoms

        _, obj, _ = goal_objects(self.env.env)
        geoms = subtree_geoms(self.env.sim.model._model, self.env.env.obj_body_id[obj])
        out = {}
        for v in views or self.spec.cameras:
            seg = self._render_fast(v, segmentation=True)  # [..., 0] object id, [..., 1] object type
            out[v] = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], geoms)
        return out

    def success(self) -> bool:
        return bool(self._done)

    def check_success(self) -> bool:
        """LIBERO's predicate evaluated now (the goal state of the task's BDDL file)."""
        return bool(self.env.check_success())

    def metadata(self) -> dict[str, Any]:
        return {"task": self.name, "spec": dataclasses.asdict(self.spec), "suite": self.suite,
                "task_id": self.task_id, "task_name": self.task_name, "action_dim": self.action_dim,
                "state_dim": self.state_dim, "control_freq": self.spec.control_freq}

    def episode_info(self) -> dict[str, Any]:
        """Added to each episode's result by the worker."""
        return {"suite": self.suite, "task_id": self.task_id, "task_name": self.task_name,
                "init_state": self.init_state,
                **({"placement_seed": self.placement_seed} if self.placement_seed is not None else {}), **{k: round(v, 3) for k, v in self.timing.items()}}

    def close_env(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.env is not None:
            self._set_gates(True)
            try:
                self.env.close()
            finally:
                self.env, self.key, self._gates = None, None, {}

    def close(self) -> None:
        self.close_env()

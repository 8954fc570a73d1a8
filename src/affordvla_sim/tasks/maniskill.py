"""ManiSkill3 envs through the task interface: the SimplerEnv WidowX/Bridge digital twins, and an
asset-free ManiSkill task (PickCube-v1) that tests the same path on any machine.

Two registry entries (``affordvla_sim.tasks.TASKS``):

``simpler_bridge``  the four SimplerEnv WidowX/Bridge "visual matching" tasks of the paper's
    table, by their ManiSkill3 env ids (``BRIDGE_TASKS``). One worker serves all four: an
    episode names its env (``reset(seed, env_id=..., episode_id=...)``; the env is rebuilt when
    the next episode needs another one). ``episode_id`` picks one of the env's fixed scene
    configurations (object positions x orientations), as ManiSkill's own Bridge evaluation does.
    They need ManiSkill's Bridge assets (``bridge_v2_real2sim`` + the ``widowx250s`` robot), a hub
    download: without them the task fails at build with :class:`MissingAssetsError`, which names
    the command that fetches them on a networked machine.
``maniskill_pickcube``  ``PickCube-v1`` with a Panda that carries a wrist camera
    (``panda_wristcam``; ManiSkill warns that PickCube lists only ``panda``, and it works), whose
    assets ship inside the mani-skill wheel.

The interface (as :mod:`affordvla_sim.tasks.pick_cube`): ``reset(seed, **scene)``, ``step(a)``
with a 7-dim action, ``render(cameras)`` -> uint8 HxWx3 per ManiSkill camera (the protocol's
``views`` map policy views to these camera names), ``state()``, ``instruction``, ``success()``
= the env's own ``info["success"]``, ``episode_info()``, ``close()``.

Action mapping (``step``): ``a[:6]`` is the end-effector delta the env's ManiSkill controller
takes, ``a[6]`` the gripper.

- simpler_bridge: control mode ``arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos`` (the
  only one the Bridge robots define; SimplerEnv's). Its arm takes *unnormalised* deltas: metres
  for ``a[:3]``, and an axis-angle vector in radians; ``a[3:6]`` arrive as BridgeData V2's
  roll/pitch/yaw deltas and are converted (``rotation="euler_to_axangle"``, transforms3d's
  ``euler2axangle``, static xyz axes) as SimplerEnv's policy adapters do. The gripper controller
  maps -1..1 to finger positions closed..open; ``a[6]`` is BridgeData V2's gripper command
  (1 open, 0 closed) and is binarised at 0.5 to +1 / -1 (``gripper="open01"``, SimplerEnv's
  ``2 * (g > 0.5) - 1``). Keep ``protocol.gripper`` unset (none) for this task: the mapping is
  done here.
- maniskill_pickcube: ``pd_ee_delta_pose``, normalised: ``a[:3]`` in [-1, 1] is +-0.1 m,
  ``a[3:6]`` +-0.1 rad (axis-angle), per control step (20 Hz). ``a[6]`` follows this project's
  convention (pick_cube, LIBERO, the worker's no-op): -1 open, +1 closed
  (``gripper="close_positive"``), negated for ManiSkill, whose +1 opens.

State (``state()``), computed from the robot's links in the robot base frame:

- maniskill_pickcube (8): EE position (3), EE orientation as axis-angle (3), finger joint
  positions (2): the pick_cube / LIBERO layout.
- simpler_bridge (7): EE position (3), roll/pitch/yaw (3) of the EE rotation expressed in
  BridgeData V2's gripper frame (``R_ee @ BRIDGE_DEFAULT_ROT.T``, SimplerEnv's convention for
  WidowX proprio), gripper opening in [0, 1] (1 open). Match it to the training conversion's
  ``observation.state`` (``python -m affordvla.validate``).

Rendering: by default the env is stepped without rendering (ManiSkill's own ``_step_action`` +
``get_info``, i.e. ``env.step`` minus its observation) and the observation is taken with the
env's public ``get_obs(info)`` only when ``render()`` asks for it: the same frames ``env.step``
would have returned (``tests/evaluation/test_maniskill.py`` checks it), at a fraction of the cost on a CPU
renderer (~95 ms a 128x128 camera with lavapipe, physics ~6 ms a step). ``render_every_step=true``
steps through ``env.step`` instead. The digital twins' green-screening (real background images)
is part of their ``get_obs``, so it applies either way.

Imports only numpy at import time (the training side reads the specs and ``plan_episodes`` to
validate a config and list episodes); ManiSkill3 (torch, sapien, gymnasium) is imported when a
task is built, in the ManiSkill venv (``tools/setup_maniskill_venv.sh``).
"""
from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

#: short name (the paper's column: "put spoon on towel", ...) -> ManiSkill3 env id
BRIDGE_TASKS: dict[str, str] = {
    "put_spoon_on_towel": "PutSpoonOnTableClothInScene-v1",
    "put_carrot_on_plate": "PutCarrotOnPlateInScene-v1",
    "stack_green_block_on_yellow_block": "StackGreenCubeOnYellowCubeBakedTexInScene-v1",
    "put_eggplant_in_yellow_basket": "PutEggplantInBasketScene-v1",
}
#: the envs' registered max_episode_steps (SimplerEnv's horizons at 5 Hz); checked at build
BRIDGE_MAX_STEPS: dict[str, int] = {
    "put_spoon_on_towel": 60,
    "put_carrot_on_plate": 60,
    "stack_green_block_on_yellow_block": 60,
    "put_eggplant_in_yellow_basket": 120,
}
#: distinct scene configurations ``episode_id`` cycles through (positions x orientations, from
#: the envs' xyz_configs / quat_configs): 24 = SimplerEnv's usual trials per task
BRIDGE_SCENE_CONFIGS: dict[str, int] = {
    "put_spoon_on_towel": 24,
    "put_carrot_on_plate": 24,
    "stack_green_block_on_yellow_block": 24,
    "put_eggplant_in_yellow_basket": 64,
}
#: the robot agent each Bridge env loads (its assets are a separate download: widowx250s)
BRIDGE_AGENTS: dict[str, str] = {
    "put_spoon_on_towel": "widowx250s_bridgedataset_flat_table",
    "put_carrot_on_plate": "widowx250s_bridgedataset_flat_table",
    "stack_green_block_on_yellow_block": "widowx250s_bridgedataset_flat_table",
    "put_eggplant_in_yellow_basket": "widowx250s_bridgedataset_sink",
}
BRIDGE_CONTROL_MODE = "arm_pd_ee_target_delta_pose_align2_gripper_pd_joint_pos"
#: BridgeData V2's gripper frame relative to ManiSkill's WidowX ee_gripper_link (SimplerEnv)
BRIDGE_DEFAULT_ROT = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

ROTATIONS = ("none", "euler_to_axangle")
GRIPPERS = ("close_positive", "open_positive", "open01")
STATES = ("pos_axangle_fingers", "bridge")
STATE_DIMS = {"pos_axangle_fingers": 8, "bridge": 7}


class MissingAssetsError(RuntimeError):
    """A ManiSkill env's downloadable assets are not on this machine."""


@dataclasses.dataclass
class ManiSkillSpec:
    """Settings of one ManiSkill env (every field is written into each evaluation result)."""

    env_id: str = "PickCube-v1"
    #: the text sent to the policy; null: the env's own get_language_instruction()
    instruction: str | None = "pick up the red cube and move it to the goal"
    robot_uids: str | None = "panda_wristcam"   # null: the env's default robot
    control_mode: str = "pd_ee_delta_pose"
    obs_mode: str = "rgb"
    cameras: tuple[str, ...] = ("base_camera", "hand_camera")
    camera_size: int | None = 128     # render side (ManiSkill sensor_configs); null: the env's own
    image_size: int | None = None     # square side the images are resized to; null: as rendered
    rotation: str = "none"            # how a[3:6] reach the controller: none | euler_to_axangle
    gripper: str = "close_positive"   # how a[6] is read: close_positive | open_positive | open01
    state: str = "pos_axangle_fingers"
    control_freq: int = 20            # the env's control rate (checked at build; video fps)
    sim_backend: str = "cpu"
    render_backend: str = "auto"      # auto: gpu where torch sees CUDA, else cpu (lavapipe)
    render_every_step: bool = False
    asset_dir: str | None = None      # MS_ASSET_DIR for ManiSkill's downloaded assets; null: env/default

    def __post_init__(self) -> None:
        _check_choice("rotation", self.rotation, ROTATIONS)
        _check_choice("gripper", self.gripper, GRIPPERS)
        _check_choice("state", self.state, STATES)
        for key in ("camera_size", "image_size"):
            v = getattr(self, key)
            if v is not None and int(v) < 16:
                raise ValueError(f"maniskill: {key}={v} is too small (>= 16 or null)")
        if not self.cameras:
            raise ValueError("maniskill: cameras must name at least one ManiSkill camera")


@dataclasses.dataclass
class SimplerBridgeSpec(ManiSkillSpec):
    """The SimplerEnv WidowX/Bridge tasks (``tasks``: short names of ``BRIDGE_TASKS``)."""

    tasks: tuple[str, ...] = tuple(BRIDGE_TASKS)
    env_id: str = ""                  # unused: episodes name their env (see plan_episodes)
    instruction: str | None = None    # each env's own
    robot_uids: str | None = None     # each env loads its tuned WidowX
    control_mode: str = BRIDGE_CONTROL_MODE
    obs_mode: str = "rgb+segmentation"  # the only mode the Bridge envs support (green-screening)
    cameras: tuple[str, ...] = ("3rd_view_camera",)
    camera_size: int | None = None    # native 640x480 with the real camera's intrinsics
    image_size: int | None = 256      # BridgeData V2's stored frames are 256x256 (squashed 4:3)
    rotation: str = "euler_to_axangle"
    gripper: str = "open01"
    state: str = "bridge"
    control_freq: int = 5

    def __post_init__(self) -> None:
        super().__post_init__()
        bad = [t for t in self.tasks if t not in BRIDGE_TASKS]
        if bad or not self.tasks:
            raise ValueError(f"simpler_bridge: unknown tasks {bad or '[]'}; known: {list(BRIDGE_TASKS)}")
        if self.cameras != ("3rd_view_camera",):
            raise ValueError(f"simpler_bridge: the Bridge envs have one camera, 3rd_view_camera; got {list(self.cameras)}")


def _check_choice(key: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ValueError(f"maniskill: {key}={value!r}; options: {', '.join(options)}")


# ---- ManiSkill imports and assets --------------------------------------------------------------
def _import_maniskill(asset_dir: str | None):
    """Import gymnasium + ManiSkill3 (registers its envs); ``asset_dir`` becomes MS_ASSET_DIR,
    which ManiSkill reads once, at its first import."""
    if asset_dir:
        root = str(Path(asset_dir).expanduser().absolute())
        if "mani_skill" in sys.modules and os.environ.get("MS_ASSET_DIR") != root:
            raise RuntimeError(f"maniskill: asset_dir={root} must be set before mani_skill is first imported "
                               f"(it was imported with MS_ASSET_DIR={os.environ.get('MS_ASSET_DIR')})")
        os.environ["MS_ASSET_DIR"] = root
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the envs, and their asset groups)

    return gym


def asset_root() -> Path:
    """Where ManiSkill looks for downloaded assets ($MS_ASSET_DIR/data, default ~/.maniskill/data)."""
    from mani_skill import ASSET_DIR

    return Path(ASSET_DIR)


def missing_assets(env_id: str, agent_uids: tuple[str, ...] = ()) -> list[tuple[str, Path]]:
    """(data source id, expected path) of each asset ``env_id`` (and the robots) needs and lacks,
    from ManiSkill's own registry (the env's asset_download_ids, the agents' data groups)."""
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        raise ValueError(f"maniskill: no env {env_id!r} in ManiSkill {_maniskill_version()}")
    wanted: list[str] = []
    for gid in [*(REGISTERED_ENVS[env_id].asset_download_ids or []), *agent_uids]:
        if gid in assets.DATA_GROUPS:
            wanted += assets.expand_data_group_into_individual_data_source_ids(gid)
        elif gid in assets.DATA_SOURCES:
            wanted.append(gid)
    out = []
    for sid in sorted(set(wanted)):
        if not assets.is_data_source_downloaded(sid):
            src = assets.DATA_SOURCES[sid]
            out.append((sid, Path(src.output_dir) / src.target_path))
    return out


def download_command(source_ids: list[str]) -> str:
    """The one shell line that fetches ``source_ids`` with ManiSkill's own downloader
    (``mani_skill.utils.download_asset UID -y`` takes one id per run)."""
    root = os.environ.get("MS_ASSET_DIR") or "~/.maniskill"
    return " && ".join(f"MS_ASSET_DIR={root} python -m mani_skill.utils.download_asset {sid} -y" for sid in source_ids)


def require_assets(env_id: str, agent_uids: tuple[str, ...] = ()) -> None:
    missing = missing_assets(env_id, agent_uids)
    if missing:
        raise MissingAssetsError(_missing_message(env_id, missing))


def _missing_message(env_id: str, missing: list[tuple[str, Path]]) -> str:
    what = "; ".join(f"{sid} (expected at {path})" for sid, path in missing)
    return (f"ManiSkill3 env {env_id} needs assets that are not on this machine: {what}. They come "
            f"from a download hub (this adapter never downloads). Fetch them on a machine with network "
            f"access, with the ManiSkill venv's python (.venv-maniskill/bin/python):\n"
            f"    {download_command([sid for sid, _ in missing])}\n"
            f"and copy the resulting data/ folder to {asset_root()} here (or point spec.asset_dir / "
            f"MS_ASSET_DIR at a copy)")


def _maniskill_version() -> str:
    import mani_skill

    return getattr(mani_skill, "__version__", "?")


# ---- rotations -------------------------------------------------------------------------------
def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n if n > 0 else 0.0
    return np.array([
        [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
        [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
        [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
    ])


def _quat_wxyz_to_axis_angle(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    if w < 0:  # the shorter rotation (q and -q are the same)
        w, x, y, z = -w, -x, -y, -z
    w = min(1.0, w)
    den = np.sqrt(max(1.0 - w * w, 0.0))
    if den < 1e-8:
        return np.zeros(3)
    return np.array([x, y, z]) / den * (2.0 * np.arccos(w))


def euler_to_axis_angle(rpy: np.ndarray) -> np.ndarray:
    """roll/pitch/yaw (static xyz axes) -> axis * angle, with transforms3d (SimplerEnv's)."""
    from transforms3d.euler import euler2axangle

    axis, angle = euler2axangle(float(rpy[0]), float(rpy[1]), float(rpy[2]))
    return np.asarray(axis, dtype=np.float64) * float(angle)


# ---- tasks -----------------------------------------------------------------------------------
class ManiSkillTask:
    """One worker's ManiSkill env (a single env id): ``maniskill_pickcube``."""

    name = "maniskill_pickcube"
    action_dim = 7
    state_dim = 8

    def __init__(self, spec: ManiSkillSpec | None = None, render_size: int | None = None):
        self.spec = spec or ManiSkillSpec()
        if STATE_DIMS[self.spec.state] != self.state_dim:
            raise ValueError(f"{self.name}: state={self.spec.state!r} has {STATE_DIMS[self.spec.state]} dims; "
                             f"this task's policies take {self.state_dim}")
        self.size = int(render_size or self.spec.image_size or self.spec.camera_size or 128)
        self._gym = _import_maniskill(self.spec.asset_dir)
        for env_id, agents in self._env_assets():
            require_assets(env_id, agents)  # every env of the job, before anything is built
        self.env = None
        self.env_id = ""
        self.instruction = ""
        self.steps = 0
        self.episode_id: int | None = None
        self._obs: dict[str, Any] | None = None
        self._info: dict[str, Any] = {}
        self.timing: dict[str, float] = {}
        self._build_s: float | None = None  # reported with the next episode (evaluate: env_build_s_mean)
        self._build(self._default_env_id())

    # ---- which envs ------------------------------------------------------------------------
    def _env_assets(self) -> list[tuple[str, tuple[str, ...]]]:
        return [(self.spec.env_id, (self.spec.robot_uids,) if self.spec.robot_uids else ())]

    def _default_env_id(self) -> str:
        return self.spec.env_id

    def _env_ids(self) -> list[str]:
        return [e for e, _ in self._env_assets()]

    # ---- building --------------------------------------------------------------------------
    def _render_backend(self) -> str:
        rb = self.spec.render_backend
        if rb == "auto":
            import torch

            rb = "gpu" if torch.cuda.is_available() else "cpu"
        return rb

    def _build(self, env_id: str) -> None:
        self.close_env()
        t0 = time.perf_counter()
        kwargs: dict[str, Any] = dict(obs_mode=self.spec.obs_mode, control_mode=self.spec.control_mode,
                                      sim_backend=self.spec.sim_backend, render_backend=self._render_backend(),
                                      num_envs=1, reward_mode="none")
        if self.spec.robot_uids:
            kwargs["robot_uids"] = self.spec.robot_uids
        if self.spec.camera_size:
            kwargs["sensor_configs"] = dict(width=int(self.spec.camera_size), height=int(self.spec.camera_size))
        try:
            env = self._gym.make(env_id, **kwargs)
        except FileNotFoundError as exc:  # a partial asset download
            raise MissingAssetsError(f"{exc}\n" + _missing_message(env_id, missing_assets(env_id) or [
                ("(a file inside a downloaded asset)", Path(getattr(exc, "filename", "") or "?"))])) from exc
        u = env.unwrapped
        if int(round(u.control_freq)) != int(self.spec.control_freq):
            env.close()
            raise ValueError(f"maniskill: {env_id} runs at {u.control_freq} Hz; spec.control_freq={self.spec.control_freq}")
        sensors = set(u._sensors) if hasattr(u, "_sensors") else set()
        bad = [c for c in self.spec.cameras if sensors and c not in sensors]
        if bad:
            env.close()
            raise ValueError(f"maniskill: {env_id} has cameras {sorted(sensors)}; spec.cameras asks for {bad}")
        self.env, self.env_id = env, env_id
        arm = u.agent.controller.controllers["arm"].config
        grip = u.agent.controller.controllers["gripper"].config
        self._ee_link = u.agent.robot.links_map[arm.ee_link]
        idx = u.agent.controller.controllers["gripper"].active_joint_indices  # into get_qpos()
        self._grip_joints = [int(i) for i in np.asarray(idx.cpu() if hasattr(idx, "cpu") else idx).reshape(-1)]
        self._grip_range = (float(np.min(grip.lower)), float(np.max(grip.upper)))
        self._build_s = time.perf_counter() - t0

    # ---- episodes --------------------------------------------------------------------------
    def reset(self, seed: int, env_id: str | None = None, episode_id: int | None = None) -> dict[str, Any]:
        env_id = env_id or self._default_env_id()
        if env_id not in self._env_ids():
            raise ValueError(f"{self.name}: env {env_id!r} is not one of this job's envs {self._env_ids()}")
        self.timing = {}
        if env_id != self.env_id:
            self._build(env_id)
        if self._build_s is not None:
            self.timing["env_build_s"], self._build_s = self._build_s, None
        t0 = time.perf_counter()
        options = {} if episode_id is None else {"episode_id": int(episode_id)}
        obs, info = self.env.reset(seed=int(seed), options=options)
        self.episode_id = None if episode_id is None else int(episode_id)
        self._obs, self._info = obs, info
        self.steps = 0
        self.instruction = self._instruction()
        self.timing["env_reset_s"] = time.perf_counter() - t0
        return obs

    def _instruction(self) -> str:
        if self.spec.instruction is not None:
            return str(self.spec.instruction)
        u = self.env.unwrapped
        if not hasattr(u, "get_language_instruction"):
            raise ValueError(f"maniskill: {self.env_id} has no language instruction; set spec.instruction")
        text = u.get_language_instruction()
        return str(text[0] if isinstance(text, (list, tuple)) else text)

    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        """The 7-dim policy action -> the ManiSkill controller's action (see the module doc)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"{self.name}: action must have {self.action_dim} values, got {a.shape}")
        out = a.copy()
        if self.spec.rotation == "euler_to_axangle":
            out[3:6] = euler_to_axis_angle(a[3:6])
        g = a[6]
        if self.spec.gripper == "close_positive":
            out[6] = -g
        elif self.spec.gripper == "open01":
            out[6] = 1.0 if g > 0.5 else -1.0
        return out.astype(np.float32)

    def step(self, action: np.ndarray) -> None:
        import torch

        a = self.to_env_action(action)
        if self.spec.render_every_step:
            obs, _, _, _, info = self.env.step(a)
            self._obs, self._info = obs, info
        else:
            # env.step without its observation (rendering): ManiSkill 3.0.1's step is exactly
            # _step_action + _elapsed_steps += 1 + get_info + get_obs(info) (+ reward, "none" here);
            # render() takes get_obs(info) of this same info when the frames are wanted
            u = self.env.unwrapped
            u._step_action(torch.as_tensor(a))
            u._elapsed_steps += 1
            self._info = u.get_info()
            self._obs = None
        self.steps += 1

    # ---- observations ----------------------------------------------------------------------
    def _observation(self) -> dict[str, Any]:
        if self._obs is None:
            self._obs = self.env.unwrapped.get_obs(self._info)
        return self._obs

    def render(self, views: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Per ManiSkill camera, a uint8 HxWx3 image (top row first) of the current state."""
        data = self._observation()["sensor_data"]
        out = {}
        for cam in views or self.spec.cameras:
            if cam not in data:
                raise ValueError(f"maniskill: {self.env_id} has cameras {sorted(data)}; asked for {cam!r}")
            img = data[cam]["rgb"][0].cpu().numpy()
            out[cam] = _resize(np.ascontiguousarray(img[..., :3].astype(np.uint8)), self.spec.image_size)
        return out

    def _ee_pose_in_base(self) -> tuple[np.ndarray, np.ndarray]:
        """The controller's EE link pose in the robot base frame: position, quaternion (w, x, y, z)."""
        u = self.env.unwrapped
        pose = u.agent.robot.pose.inv() * self._ee_link.pose
        return pose.p[0].cpu().numpy().astype(np.float64), pose.q[0].cpu().numpy().astype(np.float64)

    def _finger_qpos(self) -> np.ndarray:
        qpos = self.env.unwrapped.agent.robot.get_qpos()[0].cpu().numpy()
        return qpos[self._grip_joints].astype(np.float64)

    def state(self) -> np.ndarray:
        p, q = self._ee_pose_in_base()
        fingers = self._finger_qpos()
        if self.spec.state == "pos_axangle_fingers":
            return np.concatenate([p, _quat_wxyz_to_axis_angle(q), fingers[:2]]).astype(np.float32)
        from transforms3d.euler import mat2euler

        rpy = np.asarray(mat2euler(_quat_wxyz_to_matrix(q) @ BRIDGE_DEFAULT_ROT.T), dtype=np.float64)
        lo, hi = self._grip_range
        opening = float(np.clip((fingers[0] - lo) / max(hi - lo, 1e-9), 0.0, 1.0))
        return np.concatenate([p, rpy, [opening]]).astype(np.float32)

    def success(self) -> bool:
        s = self._info.get("success")
        if s is None:
            return False
        return bool(np.asarray(s.cpu() if hasattr(s, "cpu") else s).reshape(-1)[0])

    def metadata(self) -> dict[str, Any]:
        return {"task": self.name, "spec": dataclasses.asdict(self.spec), "env_id": self.env_id,
                "action_dim": self.action_dim, "state_dim": self.state_dim,
                "control_freq": self.spec.control_freq, "maniskill": _maniskill_version()}

    def episode_info(self) -> dict[str, Any]:
        """Added to each episode's result by the worker."""
        info = {"env_id": self.env_id, "episode_id": self.episode_id}
        info.update({k: round(v, 3) for k, v in self.timing.items()})
        return info

    def close_env(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            finally:
                self.env, self.env_id = None, ""

    def close(self) -> None:
        self.close_env()


class SimplerBridgeTask(ManiSkillTask):
    """The SimplerEnv WidowX/Bridge tasks; one env at a time, rebuilt when the env id changes."""

    name = "simpler_bridge"
    action_dim = 7
    state_dim = 7
    spec: SimplerBridgeSpec

    def __init__(self, spec: SimplerBridgeSpec | None = None, render_size: int | None = None):
        super().__init__(spec or SimplerBridgeSpec(), render_size)
        from mani_skill.utils.registration import REGISTERED_ENVS

        for short in self.spec.tasks:
            registered = REGISTERED_ENVS[BRIDGE_TASKS[short]].max_episode_steps
            if registered != BRIDGE_MAX_STEPS[short]:
                print(f"simpler_bridge: {BRIDGE_TASKS[short]} registers max_episode_steps={registered}, "
                      f"BRIDGE_MAX_STEPS has {BRIDGE_MAX_STEPS[short]}", file=sys.stderr)

    def _env_assets(self) -> list[tuple[str, tuple[str, ...]]]:
        return [(BRIDGE_TASKS[t], (BRIDGE_AGENTS[t],)) for t in self.spec.tasks]

    def _default_env_id(self) -> str:
        return BRIDGE_TASKS[self.spec.tasks[0]]

    def episode_info(self) -> dict[str, Any]:
        info = super().episode_info()
        info["bridge_task"] = next((k for k, v in BRIDGE_TASKS.items() if v == self.env_id), None)
        return info

    @staticmethod
    def plan_episodes(spec: dict[str, Any], trials: int, seed: int,
                      max_steps: int | None = None) -> list[dict[str, Any]]:
        """The evaluation's episodes: for each task in ``spec["tasks"]`` (in order), ``trials``
        episodes with ``episode_id`` 0..trials-1 (the env's fixed scene configurations, cycling)
        and ``max_steps`` the env's registered horizon (``BRIDGE_MAX_STEPS``; ``max_steps``
        overrides it for all, for smoke runs); episode i has seed ``seed + i``. Pure Python: the
        training side calls it (no ManiSkill import)."""
        tasks = list(spec.get("tasks") or BRIDGE_TASKS)
        override = max_steps
        episodes = []
        for short in tasks:
            if short not in BRIDGE_TASKS:
                raise ValueError(f"simpler_bridge: unknown task {short!r}; known: {list(BRIDGE_TASKS)}")
            for k in range(int(trials)):
                i = len(episodes)
                episodes.append({"id": i, "seed": int(seed) + i, "env_id": BRIDGE_TASKS[short], "episode_id": k,
                                 "max_steps": int(override or BRIDGE_MAX_STEPS[short])})
        return episodes


def _resize(img: np.ndarray, size: int | None) -> np.ndarray:
    """Square ``size`` with PIL's bilinear filter (antialiased when shrinking); unchanged if equal."""
    if not size or img.shape[0] == img.shape[1] == int(size):
        return img
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((int(size), int(size)), Image.BILINEAR))


class ManiSkillExpert:
    """No scripted expert for ManiSkill tasks here (record mode): evaluation only."""

    scripted = False  # affordvla.record lists only tasks with a scripted expert

    def __init__(self, task, **_):
        raise ValueError(f"task {getattr(task, 'name', 'maniskill')!r} has no scripted expert (record mode); "
                         "it is for evaluation")

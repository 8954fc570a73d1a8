"""ManiSkill3 (the SimplerEnv WidowX/Bridge adapter, affordvla_sim.tasks.maniskill): the asset-free
task end to end in a real sim worker (the ManiSkill venv's python) driven by the tiny checkpoint
through the policy server; the Bridge tasks' missing-assets error; the lazy observation against
ManiSkill's own env.step; the action mapping; the episode plan and the configs."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from affordvla_sim.tasks import TASKS, make_spec, spec_to_dict
from affordvla_sim.tasks.maniskill import (BRIDGE_MAX_STEPS, BRIDGE_TASKS, ManiSkillSpec, SimplerBridgeTask,
                                           download_command)

MANISKILL_ENV = "AFFORDVLA_MANISKILL_PYTHON"


def require_maniskill_python() -> Path:
    """The ManiSkill venv's python: $AFFORDVLA_MANISKILL_PYTHON, else <project root>/.venv-maniskill
    (`bash tools/setup_maniskill_venv.sh`); a missing one fails under CI and skips elsewhere."""
    from affordvla.config.store import project_root

    env = os.environ.get(MANISKILL_ENV)
    path = Path(env) if env else project_root() / ".venv-maniskill" / "bin" / "python"
    if not path.exists():
        msg = (f"no ManiSkill venv python at {path}: run `bash tools/setup_maniskill_venv.sh`, "
               f"or set {MANISKILL_ENV}")
        if os.environ.get("CI"):
            pytest.fail(f"CI needs the ManiSkill venv: {msg}")
        pytest.skip(msg)
    return path


def _env(**extra: str) -> dict[str, str]:
    from affordvla.simulation.workers import sim_env

    env = sim_env()
    env.update(extra)
    return env


def _run_worker(job: dict, job_path: Path, timeout: float, **env: str) -> subprocess.CompletedProcess:
    job_path.write_text(json.dumps(job))
    return subprocess.run([str(require_maniskill_python()), "-m", "affordvla_sim.worker", str(job_path)],
                          env=_env(**env), cwd=str(job_path.parent), stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=timeout)


# ---- no simulator needed ------------------------------------------------------------------------
def test_bridge_plan_specs_and_registry_need_no_maniskill():
    assert "mani_skill" not in sys.modules
    spec = spec_to_dict(make_spec("simpler_bridge"))
    assert spec["tasks"] == list(BRIDGE_TASKS) and spec["cameras"] == ["3rd_view_camera"]
    eps = SimplerBridgeTask.plan_episodes(spec, 24, 1_000_000)
    assert len(eps) == 96 and [e["id"] for e in eps] == list(range(96))
    assert [e["seed"] for e in eps] == [1_000_000 + i for i in range(96)]
    by_env = {}
    for e in eps:
        by_env.setdefault(e["env_id"], []).append(e)
    assert sorted(by_env) == sorted(BRIDGE_TASKS.values())
    for short, env_id in BRIDGE_TASKS.items():
        assert [e["episode_id"] for e in by_env[env_id]] == list(range(24))
        assert {e["max_steps"] for e in by_env[env_id]} == {BRIDGE_MAX_STEPS[short]}
    assert BRIDGE_MAX_STEPS["put_eggplant_in_yellow_basket"] == 120
    one = SimplerBridgeTask.plan_episodes({"tasks": ["put_carrot_on_plate"]}, 2, 7, max_steps=5)
    assert one == [{"id": 0, "seed": 7, "env_id": "PutCarrotOnPlateInScene-v1", "episode_id": 0, "max_steps": 5},
                   {"id": 1, "seed": 8, "env_id": "PutCarrotOnPlateInScene-v1", "episode_id": 1, "max_steps": 5}]
    assert (TASKS["simpler_bridge"][1].state_dim, TASKS["simpler_bridge"][1].action_dim) == (7, 7)
    assert (TASKS["maniskill_pickcube"][1].state_dim, TASKS["maniskill_pickcube"][1].action_dim) == (8, 7)
    with pytest.raises(ValueError, match="unknown tasks"):
        make_spec("simpler_bridge", {"tasks": ["put_spoon_in_cup"]})
    with pytest.raises(ValueError, match="one camera, 3rd_view_camera"):
        make_spec("simpler_bridge", {"cameras": ["wrist"]})
    with pytest.raises(ValueError, match="gripper='flip'"):
        ManiSkillSpec(gripper="flip")
    assert download_command(["a", "b"]).count("python -m mani_skill.utils.download_asset") == 2


def test_sim_configs_route_to_the_maniskill_venv(tiny_checkpoint):
    from affordvla.inference.checkpoint import checkpoint_config, read_checkpoint
    from affordvla.evaluation.runner import compose_eval_config, check_eval_config

    cfg = compose_eval_config(["checkpoint=x", "sim=simpler_bridge"])
    check_eval_config(cfg)
    p = cfg.protocol
    assert (cfg.task, cfg.venv, cfg.trials, p.wait_steps, p.execute_steps, p.gripper) == \
        ("simpler_bridge", "maniskill", 24, 0, 4, "none")
    assert dict(p.views) == {"primary": "3rd_view_camera"} and list(cfg.spec.tasks) == list(BRIDGE_TASKS)
    cfg = compose_eval_config([f"checkpoint={tiny_checkpoint}", "sim=maniskill_pickcube"])
    check_eval_config(cfg, checkpoint_config(read_checkpoint(tiny_checkpoint)))  # views, state/action dims match
    assert cfg.venv == "maniskill" and dict(cfg.protocol.views) == {"primary": "base_camera", "wrist": "hand_camera"}


# ---- in the ManiSkill venv ----------------------------------------------------------------------
PROBE = r"""
import json, sys
import numpy as np
from affordvla_sim.tasks import make_spec, make_task
from affordvla_sim.tasks.maniskill import BRIDGE_TASKS, MissingAssetsError

out = {}
task = make_task("maniskill_pickcube", make_spec("maniskill_pickcube"))
actions = [np.array([0.6, -0.3, -0.8, 0.1, 0.0, 0.2, 1.0 if i > 3 else -1.0]) for i in range(7)]
runs = {}
for every in (True, False):  # ManiSkill's env.step, then the lazy path, from the same seed
    task.spec.render_every_step = every
    task.reset(5)
    for a in actions:
        task.step(a)
    runs[every] = (task.state(), task.render(), task.success(), task.env.unwrapped.elapsed_steps.item())
(s1, f1, ok1, n1), (s2, f2, ok2, n2) = runs[True], runs[False]
out["lazy"] = {"state_diff": float(np.abs(s1 - s2).max()), "steps": [n1, n2], "success": [ok1, ok2],
               "frames_equal": {k: bool(np.array_equal(f1[k], f2[k])) for k in f1},
               "frame_std": {k: float(f1[k].std()) for k in f1}, "shapes": {k: list(f1[k].shape) for k in f1},
               "state_dim": len(s1), "fingers_closed": [float(v) for v in s1[6:]]}
m = task.to_env_action(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0]))
out["pickcube_action"] = [float(v) for v in m]
task.spec.rotation, task.spec.gripper = "euler_to_axangle", "open01"
out["bridge_action"] = [[float(v) for v in task.to_env_action(np.array([0.01, 0, 0, 0, 0, yaw, g]))] for yaw, g in ((0.3, 0.9), (-0.2, 0.2))]
task.close()
out["missing"] = {}
for short in BRIDGE_TASKS:
    try:
        make_task("simpler_bridge", make_spec("simpler_bridge", {"tasks": [short]}))
        out["missing"][short] = None
    except MissingAssetsError as exc:
        out["missing"][short] = str(exc)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    """One ManiSkill-venv process (ManiSkill's import and the first CPU frame cost ~15 s): with an
    empty asset folder, so the Bridge tasks' assets are missing whatever this machine has."""
    python = require_maniskill_python()
    assets = tmp_path_factory.mktemp("no_maniskill_assets")
    proc = subprocess.run([str(python), "-c", textwrap.dedent(PROBE)], env=_env(MS_ASSET_DIR=str(assets)),
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1]), assets


def test_lazy_observation_equals_maniskill_env_step(probe):
    lazy = probe[0]["lazy"]
    assert lazy["steps"] == [7, 7] and lazy["state_diff"] < 1e-6 and lazy["success"][0] == lazy["success"][1]
    assert lazy["frames_equal"] == {"base_camera": True, "hand_camera": True}
    assert lazy["shapes"] == {"base_camera": [128, 128, 3], "hand_camera": [128, 128, 3]}
    assert min(lazy["frame_std"].values()) > 1.0 and lazy["state_dim"] == 8
    assert max(lazy["fingers_closed"]) < 0.03  # +1 closed the gripper (ManiSkill's -1)


def test_action_mapping(probe):
    a = probe[0]["pickcube_action"]
    assert np.allclose(a[:6], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]) and a[6] == -1.0  # ours +1 closed -> ManiSkill -1
    (yaw_a, yaw_b) = probe[0]["bridge_action"]
    assert np.allclose(yaw_a[:6], [0.01, 0, 0, 0, 0, 0.3], atol=1e-6) and yaw_a[6] == 1.0  # 0.9 -> open
    assert np.allclose(yaw_b[3:6], [0, 0, -0.2], atol=1e-6) and yaw_b[6] == -1.0  # 0.2 -> closed


def test_bridge_tasks_without_assets_name_the_download_command(probe):
    missing, assets = probe
    for short, env_id in BRIDGE_TASKS.items():
        msg = missing["missing"][short]
        assert msg is not None, f"{short}: built without assets?"
        assert f"ManiSkill3 env {env_id} needs assets" in msg
        assert f"MS_ASSET_DIR={assets} python -m mani_skill.utils.download_asset bridge_v2_real2sim -y" in msg
        assert "python -m mani_skill.utils.download_asset widowx250s -y" in msg
        assert "tasks/bridge_v2_real2sim_dataset" in msg and "robots/widowx" in msg


def test_bridge_worker_without_assets_fails_at_start_with_the_clear_error(tmp_path):
    empty = tmp_path / "assets"
    empty.mkdir()
    job = {"mode": "eval", "task": "simpler_bridge", "spec": spec_to_dict(make_spec("simpler_bridge")),
           "episodes": [{"id": 0, "seed": 0, "env_id": "PutCarrotOnPlateInScene-v1", "episode_id": 0}],
           "out_dir": str(tmp_path / "out"), "server": "ws://127.0.0.1:9", "rollouts": [],
           "protocol": {"max_steps": 60, "execute_steps": 4, "views": {"primary": "3rd_view_camera"}}}
    t0 = time.perf_counter()
    proc = _run_worker(job, tmp_path / "job.json", timeout=120, MS_ASSET_DIR=str(empty))
    assert proc.returncode != 0 and time.perf_counter() - t0 < 90
    last = proc.stderr.strip().splitlines()
    err = "\n".join(last[-6:])
    assert "MissingAssetsError: ManiSkill3 env PutSpoonOnTableClothInScene-v1 needs assets" in err, proc.stderr[-3000:]
    assert "download_asset bridge_v2_real2sim -y" in err and "download_asset widowx250s -y" in err
    assert "(y|n)" not in proc.stdout  # ManiSkill's download prompt was never reached
    assert not list((tmp_path / "out" / "episodes").glob("*.json"))


def test_worker_runs_a_pickcube_episode_against_the_policy_server(tiny_checkpoint, tmp_path):
    from affordvla.inference.server import server_from_checkpoint

    python = require_maniskill_python()
    assert python.exists()
    out = tmp_path / "out"
    server = server_from_checkpoint(tiny_checkpoint, port=0).start()
    job = {"mode": "eval", "task": "maniskill_pickcube", "spec": spec_to_dict(make_spec("maniskill_pickcube")),
           "episodes": [{"id": 0, "seed": 11}], "out_dir": str(out), "server": server.url, "rollouts": [0],
           "protocol": {"max_steps": 12, "wait_steps": 0, "execute_steps": 4,
                        "views": {"primary": "base_camera", "wrist": "hand_camera"}}}
    t0 = time.perf_counter()
    try:
        proc = _run_worker(job, tmp_path / "job.json", timeout=240)
    finally:
        server.stop()
    wall = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    r = json.loads((out / "episodes" / "000000.json").read_text())
    assert line == {"episode": 0, "success": r["success"], "steps": r["steps"]}
    assert r["steps"] == 12 or r["success"]  # a failed episode ran to max_steps
    assert r["policy_calls"] == -(-r["steps"] // 4)
    assert r["instruction"] == "pick up the red cube and move it to the goal" and r["env_id"] == "PickCube-v1"
    assert r["task"] == "maniskill_pickcube" and r["infer_ms_mean"] > 0
    assert r["env_build_s"] > 0 and r["env_reset_s"] > 0 and r["episode_id"] is None
    with np.load(out / "episodes" / "000000.npz") as z:
        video, frames = z["video"], z["query_frames"]
        aff = {k for k in z.files if k.startswith("aff_probs.")}
    assert video.shape == (r["steps"], 128, 128, 3) and video.dtype == np.uint8 and video.std() > 1.0
    assert frames.shape == (r["policy_calls"], 2, 128, 128, 3)  # primary + wrist, as the policy saw them
    assert aff == {"aff_probs.primary", "aff_probs.wrist"}
    print(f"\nmaniskill_pickcube episode: {r['steps']} steps in {r['wall_s']:.1f}s "
          f"(worker process {wall:.1f}s incl. ManiSkill import and env build)")


def test_simpler_results_render_the_papers_simplerenv_table():
    """The SimplerEnv columns come from the episodes' ManiSkill env ids (render check on counts;
    the Bridge episodes themselves need the hub assets)."""
    from affordvla.evaluation.benchmarks import benchmark_for
    from affordvla.reporting.tables import simpler_table

    envs = ["PutSpoonOnTableClothInScene-v1", "PutCarrotOnPlateInScene-v1", "StackGreenCubeOnYellowCubeBakedTexInScene-v1"]
    episodes = [{"id": i, "env_id": envs[i % 3]} for i in range(6)]
    results = {i: {"id": i, "success": i in (0, 1)} for i in range(6)}
    entries = benchmark_for("simpler_bridge").entries({}, episodes, results)["simpler"]
    assert {k: (v["successes"], v["n"]) for k, v in entries.items()} == {"put_spoon": (1, 2), "put_carrot": (1, 2),
                                                                         "stack_block": (0, 2)}
    ours = [line for line in simpler_table(entries).splitlines() if line.startswith("| **Ours")][0]
    assert ours.count("50.0 [9.5, 90.5] (n=2)") == 2 and "0.0 [0.0, 65.8] (n=2)" in ours
    assert "not evaluated" in ours and "mean of 3/4" in ours  # put_eggplant has no result: marked, not invented

"""Checkpoint evaluation in sim workers: config errors, statistics, a real run, and worker failures."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from affordvla.evaluation.runner import compose_eval_config, main, check_eval_config
from affordvla.evaluation.summary import markdown, summarise
from affordvla.utils.stats import wilson_interval
from tests.conftest import require_sim_python


def test_wilson_interval_known_values():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(10, 20)
    assert abs(lo - 0.2993) < 1e-3 and abs(hi - 0.7007) < 1e-3
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and abs(lo - 0.8389) < 1e-3
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and abs(hi - 0.1611) < 1e-3


def test_summary_counts_only_finished_episodes():
    results = {0: {"success": True, "instruction": "a", "steps": 10},
               1: {"success": False, "instruction": "a", "steps": 60},
               3: {"success": True, "instruction": "b", "steps": 12}}
    s = summarise(results, [0, 1, 2, 3])
    assert (s["episodes"], s["successes"], s["lost_episodes"]) == (3, 2, [2])
    assert s["per_task"]["a"]["success_rate"] == 0.5 and s["per_task"]["b"]["n"] == 1
    md = markdown(s, "t")
    assert "| **all** | **2** | **3** | **66.7%**" in md and "episodes [2]" in md


def test_pick_cube_outcome_classes():
    from affordvla_sim.tasks.pick_cube import OUTCOMES, outcome

    lifts = {"red": 0.0, "green": 0.0, "blue": 0.0}
    assert outcome(True, True, {**lifts, "red": 9.0}, "red") == "success"
    assert outcome(False, True, {**lifts, "green": 3.0}, "red") == "wrong_cube"
    assert outcome(False, False, lifts, "red") == "never_closed"
    assert outcome(False, True, {**lifts, "red": 0.4}, "red") == "missed_grasp"
    assert outcome(False, True, {**lifts, "red": 2.5}, "red") == "lifted_too_low"
    assert set(OUTCOMES) == {"success", "wrong_cube", "never_closed", "missed_grasp", "lifted_too_low"}


def test_summary_reports_failure_outcomes_and_grasp_offsets():
    results = {0: {"success": True, "instruction": "pick up the red cube", "steps": 20, "outcome": "success",
                   "grasp_xy_err_cm": 0.5, "nearest_cube_at_close": "red"},
               1: {"success": False, "instruction": "pick up the red cube", "steps": 60, "outcome": "missed_grasp",
                   "grasp_xy_err_cm": 2.0, "nearest_cube_at_close": "red"},
               2: {"success": False, "instruction": "pick up the blue cube", "steps": 60, "outcome": "missed_grasp",
                   "grasp_xy_err_cm": 3.0, "nearest_cube_at_close": "green"},
               3: {"success": False, "instruction": "pick up the blue cube", "steps": 60, "outcome": "never_closed",
                   "grasp_xy_err_cm": None, "nearest_cube_at_close": None}}
    oc = summarise(results, [0, 1, 2, 3])["outcomes"]
    assert oc["counts"] == {"missed_grasp": 2, "success": 1, "never_closed": 1}
    assert oc["grasp_xy_err_cm_median"] == {"missed_grasp": 2.5, "success": 0.5}
    assert oc["closed_nearest_to_another_cube"] == 1
    md = markdown(summarise(results, [0, 1, 2, 3]), "t")
    assert "| missed_grasp | 2 | 2.50 |" in md and "| never_closed | 1 | n/a |" in md
    assert "outcomes" not in summarise({0: {"success": True, "instruction": "a", "steps": 3}}, [0])


def test_summary_reports_libero_outcomes_per_task_and_grasps_near_another_object():
    """LIBERO episodes (affordvla_sim.outcomes): outcome counts overall and per task, and how often
    the gripper first closed nearer another object than the goal object."""
    def ep(task_id, outcome, near=None):
        r = {"success": outcome == "success", "instruction": f"task {task_id}", "steps": 50, "suite": "libero_spatial",
             "task_id": task_id, "outcome": outcome}
        if near is not None:
            r.update(closed_near_target=near, grasp_xy_err_cm=1.0 if near else 9.0)
        return r

    results = dict(enumerate([ep(0, "success", True), ep(0, "wrong_object", False), ep(1, "not_placed", True),
                              ep(1, "never_closed"), ep(1, "wrong_object", False)]))
    s = summarise(results, list(results))
    oc = s["outcomes"]
    assert oc["counts"] == {"wrong_object": 2, "success": 1, "not_placed": 1, "never_closed": 1}
    assert (oc["closed"], oc["closed_nearest_to_another_object"]) == (4, 2)
    assert oc["grasp_xy_err_cm_median"]["wrong_object"] == 9.0
    assert s["per_task"]["libero_spatial/00"]["outcomes"] == {"success": 1, "wrong_object": 1}
    assert s["per_task"]["libero_spatial/01"]["outcomes"] == {"not_placed": 1, "never_closed": 1, "wrong_object": 1}
    md = markdown(s, "t")
    assert "nearer another object than the goal object in 2 of the 4 episodes" in md
    assert "| libero_spatial/01 | 1 | 0 | 1 | 1 |" in md


@pytest.mark.parametrize("args, needle", [
    (["checkpoint=x", "trails=3"], "trails"),
    (["checkpoint=x", "sim=pick_cubes"], "sim='pick_cubes' is not a valid choice"),
    (["checkpoint=x", "spec.colour=red"], "unknown spec keys ['colour']"),
    (["checkpoint=x", "trials=0"], "trials=0"),
    (["checkpoint=x", "noise_scale=1.5"], "noise_scale=1.5: must be in [0, 1]"),
    (["checkpoint=x", "num_steps=0"], "num_steps=0"),
    (["checkpoint=x", "protocol.views.primary=sideview"], "cameras {'primary': 'sideview'}"),
    (["checkpoint=x", "protocol.max_step=3"], "max_step"),
    (["trials=3"], "checkpoint"),
    (["checkpoint=/no/such.ckpt"], "does not exist"),
])
def test_config_errors_exit_2_before_any_work(args, needle, capsys):
    t0 = time.perf_counter()
    assert main(args) == 2
    assert needle in capsys.readouterr().err
    assert time.perf_counter() - t0 < 10


def test_checkpoint_mismatch_is_caught(tiny_checkpoint):
    from affordvla.inference.checkpoint import checkpoint_config, read_checkpoint
    from affordvla.errors import ConfigError as EvalConfigError

    pcfg = checkpoint_config(read_checkpoint(tiny_checkpoint))
    cfg = compose_eval_config([f"checkpoint={tiny_checkpoint}", "protocol.execute_steps=99"])
    with pytest.raises(EvalConfigError, match="exceeds the policy's chunk_size"):
        check_eval_config(cfg, pcfg)
    cfg = compose_eval_config([f"checkpoint={tiny_checkpoint}", "protocol.views.top=primary"])
    with pytest.raises(EvalConfigError, match="uses views"):
        check_eval_config(cfg, pcfg)


def test_evaluate_a_checkpoint_end_to_end(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    require_sim_python()
    import av

    out = tmp_path / "eval"
    rc = main([f"checkpoint={tiny_checkpoint}", "trials=2", "workers=1", "videos=1", f"out={out}",
               "protocol.max_steps=10", "protocol.execute_steps=5"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| **all** |" in printed and str(out) in printed
    r = json.loads((out / "results.json").read_text())
    assert r["episodes"] == 2 and r["lost_episodes"] == [] and r["worker_failures"] == []
    assert r["global_step"] == 2 and r["protocol"]["max_steps"] == 10 and r["seeds"] == [1_000_000, 1_000_001]
    assert 0 <= r["success_ci95"][0] <= r["success_ci95"][1] <= 1
    assert r["config"]["trials"] == 2 and r["spec"]["num_objects"] == 3
    episodes = [json.loads((out / "episodes" / f"{i:06d}.json").read_text()) for i in range(2)]
    for e in episodes:
        assert e["steps"] == 10 or e["success"]  # a failed episode ran to max_steps
        assert e["policy_calls"] == -(-e["steps"] // 5)  # re-queried every 5 executed actions
    assert sum(t["n"] for t in r["per_task"].values()) == 2
    with av.open(str(out / r["media"]["videos"][0])) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == episodes[0]["steps"]
    from PIL import Image

    grid = np.asarray(Image.open(out / r["media"]["overlays"][0]))
    assert grid.shape[0] == 2 * 128 and grid.shape[1] % 128 == 0  # a row per view, 128 px frames
    # the same seeds draw the same scenes: a second run (out relative to the cwd) shows the same instructions
    monkeypatch.chdir(tmp_path)
    out2 = tmp_path / "eval2"
    assert main([f"checkpoint={tiny_checkpoint}", "trials=2", "videos=0", "out=eval2", "protocol.max_steps=1"]) == 0
    again = [json.loads((out2 / "episodes" / f"{i:06d}.json").read_text())["instruction"] for i in range(2)]
    assert again == [e["instruction"] for e in episodes]


def _pool_run(tmp_path, tiny_checkpoint, action, **pool_kw):
    """Run 3 eval episodes in one worker; `action(pid)` is applied to the worker once its first
    episode has finished."""
    from affordvla.inference.server import server_from_checkpoint
    from affordvla.simulation.workers import EpisodeJob, WorkerPool

    python = require_sim_python()
    out = tmp_path / "pool"
    server = server_from_checkpoint(tiny_checkpoint, port=0).start()
    job = EpisodeJob(mode="eval", task="pick_cube", spec={}, episodes=[{"id": i, "seed": 50 + i} for i in range(3)],
                     extra={"server": server.url, "rollouts": [],
                            "protocol": {"max_steps": 8, "execute_steps": 8, "views": {"primary": "primary", "wrist": "wrist"}}})
    pool = WorkerPool(out, workers=1, python=python, **pool_kw)
    hit = []

    def on_episode(r):
        if not hit:
            hit.append(r["worker_pid"])
            action(r["worker_pid"])

    try:
        results = pool.run(job, on_episode=on_episode)
    finally:
        server.stop()
    return pool, results, hit


def test_a_killed_worker_is_survived(tiny_checkpoint, tmp_path):
    pool, results, hit = _pool_run(tmp_path, tiny_checkpoint, lambda pid: os.kill(pid, signal.SIGKILL))
    assert sorted(results) == [0, 1, 2]
    assert len(pool.failures) == 1
    f = pool.failures[0]
    assert f.returncode == -signal.SIGKILL and "exited with code" in f.reason
    assert "built pick_cube" in f.log_tail and f.requeued and 0 not in f.requeued
    assert {r["worker_pid"] for r in results.values()} - {hit[0]}, "the rest ran in a new worker"


def test_a_hung_worker_is_killed_and_its_episodes_rerun(tiny_checkpoint, tmp_path):
    def freeze(pid):
        os.kill(pid, signal.SIGSTOP)

    pool, results, hit = _pool_run(tmp_path, tiny_checkpoint, freeze, episode_timeout_s=8, startup_timeout_s=60)
    assert sorted(results) == [0, 1, 2]
    assert len(pool.failures) == 1 and "no episode finished within 8s" in pool.failures[0].reason
    with pytest.raises(ProcessLookupError):
        for _ in range(50):
            os.kill(hit[0], 0)  # gone (killed and reaped)
            time.sleep(0.1)


def test_hard_pooling_rollouts_with_varying_selection_sizes(tmp_path_factory):
    """Hard pooling selects a different number of patches at each query; rollouts still save."""
    require_sim_python()
    import torch

    from affordvla.config.store import compose_config
    from affordvla.training.fit import run
    from tests.conftest import TEST_SCALE

    run_dir = tmp_path_factory.mktemp("hard_run")
    cfg = compose_config([*TEST_SCALE, "experiment=synthetic_afford_vla", "pooling=hard", "trainer.max_steps=2",
                          "trainer.val_check_interval=2", "trainer.limit_val_batches=1"])
    torch.set_num_threads(1)
    run(cfg, run_dir)
    out = tmp_path_factory.mktemp("hard_eval")
    assert main([f"checkpoint={run_dir / 'checkpoints' / 'last.ckpt'}", "trials=1", "videos=1", f"out={out}", "overwrite=true",
                 "protocol.max_steps=12", "protocol.execute_steps=2"]) == 0
    r = json.loads((out / "results.json").read_text())
    assert r["episodes"] == 1 and r["worker_failures"] == [] and r["media"]["overlays"]
    with np.load(out / "episodes" / "000000.npz") as z:
        sel, probs = z["aff_selected.primary"], z["aff_probs.primary"]
    assert sel.dtype == bool and sel.shape[0] == probs.shape[0] == 6 and sel.shape[1] == probs[0].size

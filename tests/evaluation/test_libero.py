"""LIBERO evaluation: real LIBERO episodes (hf-libero's benchmark API, its fixed init states and
predicates) in sim workers running the LIBERO venv's python (.venv-libero,
`bash tools/setup_libero_venv.sh`), driven by the tiny checkpoint through the policy server."""
from __future__ import annotations

import json
import os
import subprocess
import textwrap

import numpy as np
import pytest

from affordvla.errors import ConfigError as EvalConfigError
from affordvla.evaluation.benchmarks import benchmark_for
from affordvla.evaluation.runner import compose_eval_config, main, check_eval_config

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


def require_libero_python():
    """The LIBERO venv's python; a missing one fails under CI and skips elsewhere."""
    from affordvla.simulation.workers import sim_python

    try:
        return sim_python("libero")
    except FileNotFoundError as exc:
        if os.environ.get("CI"):
            pytest.fail(f"CI needs the LIBERO venv: {exc}")
        pytest.skip(str(exc))


def _in_libero_venv(code: str, timeout: float = 240) -> str:
    from affordvla.simulation.workers import sim_env

    proc = subprocess.run([str(require_libero_python()), "-c", textwrap.dedent(code)], env=sim_env(),
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


# ---- no simulator needed ------------------------------------------------------------------------
def test_protocol_config_and_suite_plan():
    cfg = compose_eval_config(["checkpoint=x", "sim=libero"])
    check_eval_config(cfg)
    p = cfg.protocol
    assert (cfg.venv, cfg.trials, p.wait_steps, p.execute_steps, p.rotate_180, p.gripper) == \
        ("libero", 50, 10, 8, True, "binarize_01")
    plan = benchmark_for("libero").plan(cfg)
    assert [(s, len(t), m) for s, t, m in plan] == [("libero_spatial", 10, 220), ("libero_object", 10, 280),
                                                   ("libero_goal", 10, 300), ("libero_10", 10, 520)]
    cfg = compose_eval_config(["checkpoint=x", "sim=libero", "suite=[libero_90,libero_goal]", "tasks=[0,3]", "max_steps=7"])
    assert benchmark_for("libero").plan(cfg) == [("libero_90", [0, 3], 7), ("libero_goal", [0, 3], 7)]
    assert benchmark_for("libero").plan(compose_eval_config(["checkpoint=x", "sim=libero", "suite=libero_90"]))[0][2] == 400


@pytest.mark.parametrize("args, needle", [
    (["suite=libero_100"], "unknown LIBERO suite 'libero_100'"),
    (["tasks=[10]"], "libero_spatial has tasks 0..9"),
    (["trials=51"], "50 fixed init states"),
    (["protocol.gripper=flip"], "protocol.gripper='flip'"),
    (["protocol.image_size=big"], "protocol.image_size='big'"),
    (["venv=conda"], "venv='conda'"),
])
def test_libero_config_errors(args, needle):
    with pytest.raises(EvalConfigError, match=needle.replace("(", r"\(").replace("[", r"\[")):
        check_eval_config(compose_eval_config(["checkpoint=x", "sim=libero", *args]))  # a bad choice fails at composition


def test_gripper_mapping_and_resize():
    from affordvla_sim.worker import _resize, map_gripper

    a = np.array([0.1, 0, 0, 0, 0, 0.2, 0.7])
    assert map_gripper(a, "binarize_01")[-1] == 1.0 and map_gripper(a, "binarize_01")[0] == 0.1
    assert map_gripper(np.r_[a[:6], 0.3], "binarize_01")[-1] == -1.0
    assert map_gripper(np.r_[a[:6], -0.2], "binarize_pm1")[-1] == -1.0
    assert map_gripper(a, "none") is a and a[-1] == 0.7
    img = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    assert _resize(img, 224).shape == (224, 224, 3) and _resize(img, None) is img and _resize(img, 256) is img


def test_worker_resize_matches_the_training_loader():
    """The worker resizes with PIL (no torch in the sim venvs); the loader with torch's antialiased
    bilinear: the same image within one intensity level."""
    import torch

    from affordvla.data.lerobot.samples import _resize as loader_resize
    from affordvla_sim.worker import _resize

    yy, xx = np.mgrid[0:256, 0:256]
    img = np.stack([(xx * 7 + yy * 3) % 256, (xx * yy) % 256, ((xx - 128) ** 2 + (yy - 100) ** 2) % 256], -1).astype(np.uint8)
    for size in (224, 64):
        ref = loader_resize(torch.from_numpy(img).permute(2, 0, 1), size, "bilinear").permute(1, 2, 0).numpy()
        assert np.abs(ref.astype(int) - _resize(img, size)).max() <= 1


def test_missing_libero_venv_is_a_clear_error(tmp_path, monkeypatch, capsys):
    from affordvla.simulation.workers import sim_python

    monkeypatch.setenv("AFFORDVLA_LIBERO_PYTHON", str(tmp_path / "no-venv" / "bin" / "python"))
    with pytest.raises(FileNotFoundError, match="bash tools/setup_libero_venv.sh"):
        sim_python("libero")
    ckpt = tmp_path / "x.ckpt"
    ckpt.write_bytes(b"")  # never read: the venv is checked first
    assert main([f"checkpoint={ckpt}", "sim=libero", "suite=libero_object", "trials=1", f"out={tmp_path / 'e'}"]) == 2
    err = capsys.readouterr().err
    assert "no interpreter for the 'libero' sim venv" in err and "bash tools/setup_libero_venv.sh" in err
    assert "AFFORDVLA_LIBERO_PYTHON" in err and not (tmp_path / "e").exists()


# ---- in the LIBERO venv -------------------------------------------------------------------------
def test_gated_rendering_gives_the_envs_own_frames():
    """The adapter renders the cameras only on steps the policy observes; the frames (and states)
    must be exactly those LIBERO produces when it renders every step."""
    out = _in_libero_venv("""
        import json
        import numpy as np
        from affordvla_sim.tasks import make_spec, make_task

        rng = np.random.default_rng(0)
        acts = rng.uniform(-0.6, 0.6, (12, 7))
        acts[:, -1] = np.where(rng.random(12) > 0.5, 1.0, -1.0)
        runs = {}
        for every in (True, False):
            task = make_task("libero", make_spec("libero", {"render_every_step": every, "camera_size": 128}))
            task.reset(3, suite="libero_goal", task_id=2, init_state=3)
            frames, states = [task.render()], [task.state()]
            for i, a in enumerate(acts):
                if i % 6 == 5:
                    task.observe_next_step()
                task.step(a)
                if i % 6 == 5:
                    frames.append(task.render())
                    states.append(task.state())
            runs[every] = (frames, states, task.success(), task.check_success(), task.instruction, task.episode_info())
            task.close()
        (fa, sa, *ra), (fb, sb, *rb) = runs[True], runs[False]
        diff = max(int(np.abs(x[c].astype(int) - y[c]).max()) for x, y in zip(fa, fb) for c in x)
        print(json.dumps({"frames": len(fb), "pixel_diff": diff, "state_diff": float(np.abs(np.array(sa) - np.array(sb)).max()),
                          "std": min(float(f[c].std()) for f in fb for c in f), "shape": list(fb[-1]["agentview"].shape),
                          "state_dim": len(sb[0]), "same_outcome": ra[:3] == rb[:3], "success": rb[0],
                          "check": rb[1], "instruction": rb[2], "info": rb[3]}))
    """)
    r = json.loads(out.strip().splitlines()[-1])
    assert r["frames"] == 3 and r["pixel_diff"] == 0 and r["state_diff"] == 0.0, r
    assert r["std"] > 5 and r["shape"] == [128, 128, 3] and r["state_dim"] == 8
    assert r["same_outcome"] and isinstance(r["success"], bool) and r["success"] == r["check"]
    assert r["info"]["suite"] == "libero_goal" and r["info"]["task_id"] == 2 and r["info"]["init_state"] == 3
    assert r["instruction"].replace(" ", "_") in r["info"]["task_name"]


def test_outcome_classes_of_real_libero_episodes():
    """affordvla_sim.outcomes on LIBERO-Spatial task 1, official init state 0: the scripted expert's
    episode is a success that closed next to the goal bowl; scored against the other bowl it is a
    wrong_object grasp; an idle episode never closed; a goal without (On a b) / (In a b) gets no tracker."""
    out = _in_libero_venv("""
        import json
        import numpy as np
        from affordvla_sim.outcomes import LiberoOutcome, outcome_tracker
        from affordvla_sim.tasks import make_expert, make_spec, make_task

        task = make_task("libero", make_spec("libero", {"renderer": "fast", "camera_size": 64}))
        noop = np.zeros(7); noop[-1] = -1.0
        task.reset(0, suite="libero_spatial", task_id=1, init_state=0)
        for _ in range(10):  # the protocol's wait steps
            task.step(noop)
        expert, tracker = make_expert("libero", task), outcome_tracker(task)
        decoy = LiberoOutcome(task, target=next(n for n in tracker.bodies if "bowl" in n and n != tracker.target))
        for _ in range(300):
            a = expert.act()
            task.step(a)
            tracker.step(a)
            decoy.step(a)
            if task.success():
                break
        real, wrong = tracker.info(task.success()), decoy.info(False)
        task.reset(0, suite="libero_spatial", task_id=1, init_state=0)
        idle = outcome_tracker(task)
        for _ in range(10):
            task.step(noop)
            idle.step(noop)
        task.reset(0, suite="libero_goal", task_id=0, init_state=0)
        print(json.dumps({"real": real, "wrong": wrong, "idle": idle.info(False), "goal": outcome_tracker(task) is None}))
        task.close()
    """)
    r = json.loads(out.strip().splitlines()[-1])
    real, wrong = r["real"], r["wrong"]
    assert real["outcome"] == "success" and real["closed_near_target"] and real["grasp_xy_err_cm"] < 6, real
    assert real["goal_object"] in real["lifted_cm"] and real["lifted_cm"][real["goal_object"]] > 5
    assert wrong["outcome"] == "wrong_object" and not wrong["closed_near_target"] and wrong["grasp_xy_err_cm"] > 20
    assert r["idle"]["outcome"] == "never_closed" and "closed_near_target" not in r["idle"]
    assert r["goal"]


def test_one_real_episode_per_suite(tiny_checkpoint, tmp_path, capsys):
    """Task 0, init state 0 of each of the four suites, 16 policy steps, through the worker pool."""
    require_libero_python()
    import av

    out = tmp_path / "libero"
    rc = main([f"checkpoint={tiny_checkpoint}", "sim=libero", "suite=all", "tasks=[0]", "trials=1", "workers=2",
               "max_steps=16", "videos=4", f"out={out}"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| *libero_10* |" in printed and "Suite average" in printed
    r = json.loads((out / "results.json").read_text())
    assert r["episodes"] == 4 and r["lost_episodes"] == [] and r["worker_failures"] == []
    assert r["venv"] == "libero" and r["python"] == str(require_libero_python())
    p = r["protocol"]
    assert (p["wait_steps"], p["execute_steps"], p["rotate_180"], p["gripper"]) == (10, 8, True, "binarize_01")
    assert p["image_size"] == 64 and p["max_steps_used"] == {s: 16 for s in SUITES} and p["max_steps_override"] == 16
    assert p["max_steps_per_suite"]["libero_10"] == 520 and r["spec"]["camera_size"] == 256
    assert sorted(r["per_suite"]) == sorted(SUITES) and 0.0 <= r["suite_average"] <= 1.0
    for s, e in r["per_suite"].items():
        assert e["n"] == 1 and e["tasks"] == [f"{s}/00"] and 0 <= e["ci95"][0] <= e["ci95"][1] <= 1
    assert r["timing"]["env_builds"] == 4 and r["timing"]["env_build_s_mean"] > 0
    eps = {e["suite"]: e for e in (json.loads((out / "episodes" / f"{i:06d}.json").read_text()) for i in range(4))}
    assert sorted(eps) == sorted(SUITES)
    for s, e in eps.items():
        assert isinstance(e["success"], bool) and e["task_id"] == 0 and e["init_state"] == 0
        assert e["steps"] == 16 or e["success"]
        assert e["policy_calls"] == -(-e["steps"] // 8)
        # the instruction is the benchmark's language for the task (LIBERO derives it from the BDDL name)
        assert e["instruction"] and e["instruction"].replace(" ", "_") in e["task_name"]
        assert r["per_task"][f"{s}/00"]["instruction"] == e["instruction"]
        with np.load(out / "episodes" / f"{e['id']:06d}.npz") as z:
            q, video = z["query_frames"], z["video"]
        assert q.shape == (e["policy_calls"], 2, 64, 64, 3) and q.std() > 5  # both views, resized to the model's 64
        assert video.shape == (e["steps"], 256, 256, 3) and video.std() > 5
    assert eps["libero_object"]["instruction"] == "pick up the alphabet soup and place it in the basket"
    # failure classes (affordvla_sim.outcomes) where the goal is one pick-and-place, none elsewhere
    for s in ("libero_spatial", "libero_object"):
        assert eps[s]["outcome"] in ("success", "not_placed", "wrong_object", "missed_grasp", "never_closed"), eps[s]
        assert "outcome_error" not in eps[s]
    assert "outcome" not in eps["libero_10"] and "outcome_error" not in eps["libero_10"]
    assert sum(r["outcomes"]["counts"].values()) == 2
    with av.open(str(out / r["media"]["videos"][0])) as c:
        assert sum(1 for _ in c.decode(video=0)) == 16
    # the paper's LIBERO table with our row, beside results.json and from the tables CLI (LaTeX too)
    md = (out / "table.md").read_text()
    assert "Afford-VLA (paper)" in md and "97.8" in md and "Ours (this repo)" in md
    tex = (out / "table.tex").read_text()
    assert r"\toprule" in tex and r"\bottomrule" in tex and "97.8" in tex
    from affordvla.reporting.tables import main as tables_main

    assert tables_main([f"results=[{out}]", "format=latex", f"out={tmp_path / 't.tex'}"]) == 0
    assert (tmp_path / "t.tex").read_text().count(r"\begin{tabular}") >= 1
    assert tables_main([f"results=[{out},{out}]"]) == 2  # the same suites twice: refused

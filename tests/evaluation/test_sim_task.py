"""The built-in sim task, in the sim venv (.venv-sim, `make sim-venv`) through subprocesses:
the scripted expert succeeds, the sim packages import nothing of the training stack, and the
ground-truth masks cover exactly the target cube's pixels."""

from __future__ import annotations

import json
import subprocess
import textwrap

import pytest

from tests.conftest import require_sim_python


def _sim_python():
    return require_sim_python()


def run_sim(code: str, timeout: float = 180.0) -> dict:
    """Run ``code`` in the sim venv (the workers' environment); returns the JSON of its last stdout line."""
    from affordvla.simulation.workers import sim_env

    proc = subprocess.run([str(_sim_python()), "-c", textwrap.dedent(code)], env=sim_env(), capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"sim subprocess failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_sim_packages_import_no_training_stack():
    out = run_sim("""
        import json, sys
        import affordvla_client, affordvla_sim.worker, affordvla_sim.tasks.pick_cube
        from affordvla_sim.tasks import make_spec, task_names
        make_spec("pick_cube", {"num_objects": 2})
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "affordvla", "transformers", "lightning"))
        print(json.dumps({"heavy": heavy, "tasks": task_names(), "robosuite": "robosuite" in sys.modules}))
    """)
    assert out["heavy"] == [], f"the sim packages imported the training stack: {out['heavy']}"
    assert "pick_cube" in out["tasks"]
    assert not out["robosuite"], "the task registry must not import the simulator until a task is built"


def test_expert_succeeds_on_pick_cube():
    """The scripted expert (no rendering: physics only) on 10 seeds the record tests do not use."""
    out = run_sim("""
        import json
        import numpy as np
        from affordvla_sim.tasks import make_expert, make_spec, make_task
        task = make_task("pick_cube", make_spec("pick_cube"))
        res = []
        for seed in range(100, 110):
            task.reset(seed)
            expert = make_expert("pick_cube", task, rng=np.random.default_rng(seed))
            for step in range(task.spec.horizon):
                task.step(expert.act())
                if task.success():
                    break
            res.append({"seed": seed, "success": task.success(), "steps": step + 1, "instruction": task.instruction,
                        **task.episode_info()})
        task.reset(200)  # an episode where the gripper closes beside the target and lifts nothing
        for _ in range(5):
            task.step(np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0]))
        for _ in range(3):
            task.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
        res.append({"seed": 200, "success": task.success(), "steps": 8, "instruction": task.instruction,
                    **task.episode_info()})
        task.close()
        print(json.dumps(res))
    """)
    assert all(isinstance(r["success"], bool) for r in out)  # a Python bool: results are JSON
    ok = [r for r in out if r["success"]]
    missed = out.pop()
    assert len(ok) >= 9, f"expert succeeded on {len(ok)}/10 seeds: {out}"
    assert all(r["instruction"].startswith("pick up the ") for r in out)
    assert max(r["steps"] for r in ok) < 60
    # the failure analysis' episode info: the expert closes on the target, centred to within 1 cm
    for r in ok:
        assert r["outcome"] == "success" and r["grasp_xy_err_cm"] < 1.0 and r["nearest_cube_at_close"] in r["instruction"]
        assert r["max_lift_cm"][r["nearest_cube_at_close"]] >= 5.0
    assert missed["outcome"] == "missed_grasp" and missed["close_step"] == 5 and missed["grasp_xy_err_cm"] > 3.0


def test_masks_cover_the_target_cube_only():
    """Mask pixels have the target's colour (never a distractor's or the table's), and before the arm
    moves in, no target-coloured pixel lies outside the mask; masks stay non-empty while grasping."""
    out = run_sim("""
        import json
        import numpy as np
        from affordvla_sim.tasks import make_expert, make_spec, make_task
        from affordvla_sim.tasks.pick_cube import COLOURS
        task = make_task("pick_cube", make_spec("pick_cube"))
        res = []
        for seed in range(4):
            task.reset(seed)
            expert = make_expert("pick_cube", task)
            colour = task.spec.colours[task.target]
            dom = int(np.argmax(COLOURS[colour]))
            for t in range(16):
                if t in (0, 8, 15):
                    imgs, masks = task.render(), task.target_masks()
                    for view in imgs:
                        img, m = imgs[view].astype(int), masks[view]
                        others = np.delete(img, dom, axis=2).max(axis=2)
                        hue = (img[..., dom] >= 1.5 * others) & (img[..., dom] >= 20)
                        med = np.median(img[m], axis=0) if m.any() else np.zeros(3)
                        alike = hue & (np.linalg.norm(img - med, axis=2) < 60)
                        res.append({"seed": seed, "t": t, "view": view, "colour": colour, "px": int(m.sum()),
                                    "in_colour": float(hue[m].mean()) if m.any() else 0.0,
                                    "alike_outside": int((alike & ~m).sum()), "dtype": str(m.dtype),
                                    "shape": list(m.shape), "img_shape": list(img.shape)})
                task.step(expert.act())
        task.close()
        print(json.dumps(res))
    """)
    assert {r["colour"] for r in out} >= {"red", "green", "blue"}  # seeds 0-3 pick each colour
    for r in out:
        where = f"seed {r['seed']} step {r['t']} {r['view']} ({r['colour']} target)"
        assert r["dtype"] == "bool" and r["shape"] == r["img_shape"][:2], where
        assert r["px"] >= 50, f"{where}: mask has {r['px']} pixels"
        assert r["in_colour"] >= 0.97, f"{where}: only {r['in_colour']:.2%} of the mask has the target's colour"
        if r["t"] == 0:  # the arm is away: every pixel that looks like the target is in the mask
            assert r["alike_outside"] <= 0.05 * r["px"], f"{where}: {r['alike_outside']} target-coloured pixels outside"

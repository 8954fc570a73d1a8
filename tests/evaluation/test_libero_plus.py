"""LIBERO-Plus: the category rules, the selection and config, and real tasks of the four base-asset
categories through the worker (the LIBERO venv: `bash tools/setup_libero_venv.sh`), with a category
whose extra assets are missing reported as such."""
from __future__ import annotations

import json
import subprocess
import textwrap

import pytest

from affordvla.errors import ConfigError as EvalConfigError
from affordvla.evaluation.benchmarks.libero_plus import select_plus_tasks
from affordvla.evaluation.runner import compose_eval_config, main, check_eval_config
from affordvla_sim.tasks.libero_plus import (ASSETS_FIX, CATEGORIES, base_name, category_key, classify,
                                             libero_language, load_classification)
from tests.evaluation.test_libero import require_libero_python

SPATIAL = "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate"  # "_table_" in a LIBERO name
LONG = "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"


@pytest.mark.parametrize("name, category", [
    (f"{SPATIAL}_view_319_15_100_0_0_initstate_0", "camera"),
    (f"{SPATIAL}_view_0_0_169_0_0_initstate_0", "camera"),
    (f"{SPATIAL}_view_0_0_100_0_0_initstate_120", "robot"),
    (f"{SPATIAL}_language_8_view_0_0_100_0_0_initstate_0", "language"),
    (f"{SPATIAL}_view_0_0_100_0_0_initstate_0_noise_40", "noise"),
    (f"{SPATIAL}_light_36", "light"),
    (f"{SPATIAL}_table_1", "background"),
    (f"{SPATIAL}_tb_14", "background"),
    (f"{SPATIAL}_add_24", "layout"),
    (f"{SPATIAL}_level5_sample2", "layout"),
    (f"{LONG}_add_10", "layout"),
    (f"{LONG}_view_0_0_100_2_352_initstate_0", "camera"),
])
def test_classifier_on_known_names(name, category):
    assert classify(name) == category
    base = SPATIAL if name.startswith("pick") else LONG
    assert base_name(name) == base


def test_instruction_helpers_and_upstream_labels(tmp_path):
    assert libero_language(SPATIAL) == "pick up the black bowl from table center and place it on the plate"
    assert libero_language(LONG) == "turn on the stove and put the moka pot on it"
    with pytest.raises(ValueError, match="no category rule"):
        classify(SPATIAL)
    labels = {"Camera Viewpoints": "camera", "Robot Initial States": "robot", "Language Instructions": "language",
              "Light Conditions": "light", "Background Textures": "background", "Sensor Noise": "noise",
              "Objects Layout": "layout"}
    assert {k: category_key(k) for k in labels} == labels
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"libero_spatial": [{"id": 1, "name": f"{SPATIAL}_table_1", "category": "Background Textures",
                                                 "difficulty_level": 3}]}))
    assert load_classification(f) == {"libero_spatial": {f"{SPATIAL}_table_1": {
        "category": "background", "category_label": "Background Textures", "difficulty": 3, "id": 1}}}


def test_selection_is_round_robin_over_suites():
    cat = [{"suite": s, "task_index": i, "category": c} for s in ("libero_spatial", "libero_goal")
           for i, c in enumerate(["camera", "camera", "robot", "camera"])]
    plan = {"suites": ["libero_spatial", "libero_goal"], "categories": ["robot", "camera"]}
    got = [(t["suite"][7:], t["task_index"]) for t in select_plus_tasks(cat, plan, 3)]
    assert got == [("spatial", 2), ("goal", 2), ("spatial", 0), ("goal", 0), ("spatial", 1)]
    assert len(select_plus_tasks(cat, plan, None)) == 8


@pytest.mark.parametrize("args, needle", [
    (["trials=2"], "runs every task once"),
    (["categories=[camera,weather]"], "unknown LIBERO-Plus category 'weather'"),
    (["suite=libero_90"], "unknown LIBERO-Plus suite 'libero_90'"),
    (["tasks=[1]"], "selects tasks by category"),
    (["tasks_per_category=0"], "tasks_per_category=0"),
    (["spec.instruction=mixed"], "spec.instruction='mixed'"),
    (["shard=4/4"], "shard='4/4'"),
])
def test_libero_plus_config_errors(args, needle):
    cfg = compose_eval_config(["checkpoint=x", "sim=libero_plus", *args])
    with pytest.raises(EvalConfigError, match=needle.replace("[", r"\[")):
        check_eval_config(cfg)


def test_protocol_is_liberos_per_suite():
    plus = compose_eval_config(["checkpoint=x", "sim=libero_plus"])
    lib = compose_eval_config(["checkpoint=x", "sim=libero"])
    check_eval_config(plus)
    assert plus.trials == 1 and plus.venv == "libero" and plus.categories == "all"
    for k in ("wait_steps", "execute_steps", "rotate_180", "image_size", "gripper", "views"):
        assert plus.protocol[k] == lib.protocol[k], k
    assert {k: v for k, v in lib.protocol.max_steps_per_suite.items() if k != "libero_90"} == dict(plus.protocol.max_steps_per_suite)
    with pytest.raises(EvalConfigError, match="for sim=libero_plus"):
        check_eval_config(compose_eval_config(["checkpoint=x", "sim=libero", "categories=[camera]"]))


# ---- in the LIBERO venv -------------------------------------------------------------------------
def test_builtin_rules_cover_the_package_and_a_file_wins(tmp_path):
    """Every one of the 10,030 tasks gets exactly one category; a task_classification.json (here
    written from the rules, one task changed) takes precedence and is recorded as the source."""
    from affordvla.simulation.workers import sim_env

    python = require_libero_python()
    code = textwrap.dedent(f"""
        import collections, json
        from affordvla_sim.tasks.libero_plus import catalogue
        c = catalogue()
        tasks = c["tasks"]
        counts = collections.Counter(t["category"] for t in tasks)
        raw = {{}}
        for t in tasks:
            raw.setdefault(t["suite"], []).append({{"id": t["task_index"] + 1, "name": t["task_name"],
                                                   "category": t["category"].title(), "difficulty_level": 2}})
        raw["libero_goal"][0]["category"] = "Sensor Noise"
        path = {str(tmp_path / "task_classification.json")!r}
        json.dump(raw, open(path, "w"))
        f = catalogue(path)
        changed = [t for t in f["tasks"] if t["category"] != t["rule_category"]]
        print(json.dumps({{"n": len(tasks), "counts": counts, "source": c["classification"]["source"],
                          "file": f["classification"], "changed": changed, "difficulty": f["tasks"][5].get("difficulty")}}))
    """)
    proc = subprocess.run([str(python), "-c", code], env=sim_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["n"] == 10030 and r["source"] == "builtin"
    assert r["counts"] == {"camera": 1599, "robot": 1550, "language": 1537, "light": 1142, "background": 1076,
                           "noise": 1601, "layout": 1525}
    assert r["file"]["source"] == "file" and r["file"]["disagrees_with_rules"] == 1 and r["difficulty"] == 2
    assert len(r["changed"]) == 1 and r["changed"][0]["suite"] == "libero_goal" and r["changed"][0]["category"] == "noise"


def test_real_tasks_of_each_base_category_and_missing_assets(tiny_checkpoint, tmp_path, capsys):
    """One libero_goal task of camera, robot, language and noise (8 policy steps) through the worker
    pool, and one light task, whose extra assets are not installed: reported, not failed."""
    require_libero_python()
    out = tmp_path / "lp"
    rc = main([f"checkpoint={tiny_checkpoint}", "sim=libero_plus", "categories=[camera,robot,language,noise,light]",
               "tasks_per_category=1", "suite=libero_goal", "max_steps=8", "workers=2", "videos=0", f"out={out}"])
    assert rc == 0
    assert "Not run (assets missing" in capsys.readouterr().out
    r = json.loads((out / "results.json").read_text())
    assert r["episodes"] == 4 and r["lost_episodes"] == [] and r["worker_failures"] == []
    assert r["not_run"] == {"assets missing": [4]} and r["plan"]["classification"]["source"] == "builtin"
    lp = r["libero_plus"]
    assert list(lp) == ["camera", "robot", "language", "noise", "light"]
    for c in ("camera", "robot", "language", "noise"):
        assert lp[c]["episodes"] == 1 and lp[c]["successes"] in (0, 1)
    assert lp["light"]["status"] == "assets missing" and lp["light"]["fix"] == ASSETS_FIX
    assert "scenes/lights" in lp["light"]["missing_example"]
    eps = [json.loads((out / "episodes" / f"{i:06d}.json").read_text()) for i in range(5)]
    by = {e["category"]: e for e in eps}
    assert by["light"]["status"] == "assets missing" and by["light"]["success"] is None
    for c in ("camera", "robot", "language", "noise"):
        e = by[c]
        assert classify(e["task_name"]) == c and e["suite"] == "libero_goal" and e["init_state"] == 0
        assert e["steps"] == 8 or e["success"]
    assert by["noise"]["noise"] > 0 and by["camera"]["noise"] == 0
    base = libero_language(base_name(by["camera"]["task_name"]))
    assert by["camera"]["instruction"] == base and by["language"]["instruction"] != base
    table = (out / "table.md").read_text()
    assert "LIBERO-Plus" in table and "assets missing" in table and "Afford-VLA (paper)" in table
    assert "pooled over 4/7" in table
    assert set(CATEGORIES) >= set(lp)

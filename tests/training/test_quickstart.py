"""The main job, shortened: record -> train (both stages) -> evaluate the final checkpoint file in
sim through the callback -> report; and its config is the documented one."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.conftest import TEST_SIZES, require_sim_python


def test_quickstart_config_is_the_full_model_on_the_builtin_task(compose):
    cfg = compose("experiment=quickstart", scale=False)
    assert cfg.affordance.source == "internal" and cfg.pooling.name == "topk_st"
    assert [s.pool_with for s in cfg.schedule.stages] == ["gt", "predicted"]
    assert cfg.record.enabled and cfg.record.task == "pick_cube" and cfg.data.name == "lerobot"
    assert cfg.callbacks.sim_eval.enabled and cfg.callbacks.sim_eval.at_end and cfg.callbacks.sim_eval.trials == 50
    assert cfg.report.enabled and cfg.report.targets == {"success_rate": 0.6, "mask_iou": 0.6}
    from affordvla.training.checks import check_fit_config

    for args in (["experiment=quickstart", "pooling=hard"], ["experiment=quickstart", "pooling=soft"],
                 ["experiment=quickstart_no_affordance"]):  # the README's CPU ablation rows
        check_fit_config(compose(*args, scale=False))
    none = compose("experiment=quickstart_no_affordance", scale=False)
    assert none.affordance.source == "none" and len(none.schedule.stages) == 1
    for key in ("record", "data", "trainer", "callbacks", "optim", "backbone", "action_head", "seed"):
        assert none[key] == cfg[key], f"{key} differs between quickstart and its no-affordance row"


def test_shortened_demo_end_to_end(tmp_path, capsys):
    require_sim_python()
    from affordvla.config.store import compose_config
    from affordvla.training.fit import run

    data = tmp_path / "pick_cube"
    cfg = compose_config([
        *TEST_SIZES, "experiment=quickstart", f"record.out={data}", "record.episodes=3",
        "trainer.max_steps=6", "trainer.val_check_interval=3", "callbacks.sim_eval.trials=2",
        "callbacks.sim_eval.workers=1", 'callbacks.sim_eval.overrides=["protocol.max_steps=6"]',
    ])
    result = run(cfg, tmp_path / "run")
    rep = tmp_path / "run" / "report"
    assert result["report"] == str(rep / "index.html")
    for name in ("index.html", "report.md", "report.json", "losses.png", "masks.png", "rollout.gif",
                 "rollout.mp4", "rollout_affordance.png", "config.yaml"):
        assert (rep / name).is_file() and (rep / name).stat().st_size > 0, name
    numbers = json.loads((rep / "report.json").read_text())
    assert numbers["sim_episodes"] == 2
    rate, (lo, hi) = numbers["success_rate"], numbers["success_ci95"]
    assert 0.0 <= lo <= rate <= hi <= 1.0
    for value in (numbers["mask_iou"], *numbers["mask_iou_per_view"].values(), numbers["mask_hit"]):
        assert value is not None and 0.0 <= value <= 1.0 and not math.isnan(value)
    assert set(numbers["mask_iou_per_view"]) == {"primary", "wrist"}
    phases = numbers["phases"]
    assert {"record", "stage1", "stage2", "train", "sim_eval"} <= set(phases)
    assert all(p["seconds"] >= 0 for p in phases.values())
    assert phases["stage1"]["steps"] == [0, 1] and phases["stage2"]["steps"] == [1, 6]
    assert phases["record"]["episodes"] == 3 and phases["record"]["dataset"] == str(data.absolute())
    md = (rep / "report.md").read_text()
    assert f"{100 * rate:.1f}%" in md and "Wall time per phase" in md and "masks.png" in md
    # the evaluation ran on the checkpoint file of the last step, and its result was logged
    jl = [json.loads(x) for x in (tmp_path / "run" / "sim_eval" / "results.jsonl").read_text().splitlines()]
    assert [(e["step"], e["status"]) for e in jl] == [(6, "ok")]
    csv_text = (tmp_path / "run" / "logs" / "metrics.csv").read_text()
    assert "sim_eval/success_rate" in csv_text.splitlines()[0]
    # the training data really is the recording, and a second run reuses it
    from affordvla.data.record import ensure_dataset

    capsys.readouterr()
    rec = {k: v for k, v in cfg.record.items() if k != "enabled"}
    assert ensure_dataset(rec) == data.absolute()
    assert "reusing" in capsys.readouterr().out
    from PIL import Image

    grid = np.asarray(Image.open(rep / "masks.png"))
    assert grid.shape[0] == 2 * 2 * 64  # two views, 64 px frames drawn at 2x

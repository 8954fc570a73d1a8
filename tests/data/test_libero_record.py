"""LIBERO recorded by the scripted expert (``affordvla.record task=libero suite=...``): the episode
plan and config errors without a simulator; a real episode recorded through LIBERO's own env into
the LeRobot LIBERO layout with ground-truth masks; recorded initial states never equal an official
init state; the hub layout trains with the same experiment config; the expert on every task (slow)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from affordvla.data import record as rec
from affordvla.data.lerobot import LeRobotReader
from affordvla.errors import ConfigError
from tests.evaluation.test_libero import _in_libero_venv, require_libero_python


# ---- no simulator -----------------------------------------------------------------------------
def test_libero_episode_plan_and_layout():
    r = rec.resolve(rec.config_from({"task": "libero", "suite": "libero_spatial", "tasks": [2, 5], "episodes": 3,
                                     "seed": 100, "out": "/tmp/x"}))
    assert [(e["id"], e["task_id"], e["placement_seed"]) for e in r.episodes] == \
        [(6, 2, 106), (7, 2, 107), (8, 2, 108), (15, 5, 115), (16, 5, 116), (17, 5, 117)]
    assert all(e["suite"] == "libero_spatial" and e["seed"] == e["placement_seed"] for e in r.episodes)
    # the LeRobot LIBERO layout: cameras image / wrist_image, masks of the policy views primary / wrist
    assert r.layout == {"agentview": ("primary", "image"), "robot0_eye_in_hand": ("wrist", "wrist_image")}
    assert r.identity["suite"] == "libero_spatial" and r.identity["tasks"] == [2, 5] and r.fps == 20
    other = rec.resolve(rec.config_from({"task": "libero", "suite": "libero_object", "episodes": 3, "seed": 100}))
    assert other.fingerprint != r.fingerprint and other.out.name == "libero_object" and len(other.episodes) == 30
    # pick_cube's identity has no LIBERO keys (its recordings keep their fingerprints' shape)
    assert "suite" not in rec.resolve(rec.config_from({"task": "pick_cube"})).identity


@pytest.mark.parametrize("values, needle", [
    ({"task": "libero"}, "task=libero needs suite=NAME; the scripted expert records libero_spatial, libero_object"),
    ({"task": "libero", "suite": "libero_goal"}, "got suite='libero_goal'"),
    ({"task": "libero", "suite": "libero_spatial", "tasks": [10]}, "libero_spatial has task ids 0..9"),
    ({"task": "libero", "suite": "libero_spatial", "tasks": [1, 1]}, "each at most once"),
    ({"task": "pick_cube", "suite": "libero_spatial"}, "suite= is for task=libero only"),
    ({"task": "libero", "suite": "libero_spatial", "spec.renderer": "gpu"}, "renderer='gpu'; options: libero, fast"),
])
def test_libero_record_config_errors(values, needle):
    with pytest.raises(ConfigError) as err:
        rec.resolve(rec.config_from(values))
    assert needle in str(err.value)


def test_eval_refuses_frames_rendered_otherwise_than_the_recording():
    from omegaconf import OmegaConf

    from affordvla.evaluation.runner import check_render_matches_recording, compose_eval_config
    from affordvla_sim.tasks import make_spec

    policy_cfg = OmegaConf.create({"record": {"enabled": True, "task": "libero",
                                              "spec": {"renderer": "fast", "camera_size": 128}}})
    cfg = compose_eval_config(["checkpoint=x", "sim=libero"])
    with pytest.raises(ConfigError) as err:
        check_render_matches_recording(cfg, make_spec("libero", {"camera_size": 256}), policy_cfg)
    assert "recorded with spec.renderer=fast spec.camera_size=128" in str(err.value)
    assert "pass spec.renderer=fast spec.camera_size=128" in str(err.value)
    check_render_matches_recording(cfg, make_spec("libero", {"renderer": "fast", "camera_size": 128}), policy_cfg)
    # not a recording of this task (pick_cube checkpoints, hub datasets): nothing to compare
    check_render_matches_recording(cfg, make_spec("libero"), OmegaConf.create({"record": {"enabled": False}}))


# ---- real LIBERO ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """One real expert episode of LIBERO-Spatial task 1 at 64 px (the fast renderer), one worker."""
    require_libero_python()
    out = tmp_path_factory.mktemp("libero_record") / "libero_spatial"
    cfg = rec.config_from({"task": "libero", "suite": "libero_spatial", "tasks": [1], "episodes": 1, "seed": 7,
                           "workers": 1, "out": str(out), "progress": False,
                           "spec": {"renderer": "fast", "camera_size": 64}})
    lines: list[str] = []
    assert rec.record(cfg, log=lines.append) == out.absolute()
    return out


def test_record_libero_writes_the_lerobot_libero_layout(recorded):
    from affordvla.segmenters.base import read_mask_png

    reader = LeRobotReader(recorded)
    assert reader.num_episodes == 1 and reader.fps == 20
    assert sorted(reader.camera_keys) == ["observation.images.image", "observation.images.wrist_image"]
    assert reader.features["observation.state"]["shape"] == [8] and reader.features["action"]["shape"] == [7]
    assert reader.task_of(0) == "pick up the black bowl next to the ramekin and place it on the plate"
    n = reader.num_frames
    assert 40 < n < 300
    frames = reader.frames("observation.images.image", [0, n - 1])
    assert frames.shape == (2, 64, 64, 3) and frames.std() > 5
    for view in ("primary", "wrist"):
        col = reader.column(f"affordance_mask.{view}")
        masks = np.stack([read_mask_png(recorded / "sim_masks" / p, (64, 64)) for p in col])
        assert masks.shape == (n, 64, 64)
        # the bowl is in the agentview in every frame; the wrist camera sees it while approaching and holding it
        assert masks.any(axis=(1, 2)).mean() >= (0.95 if view == "primary" else 0.5), view
        assert masks.mean() < 0.5  # a bowl, not the scene
    meta = json.loads((recorded / rec.RECORD_META).read_text())
    assert meta["expert_success"]["successes"] == 1
    assert meta["per_task"]["libero_spatial/1"]["successes"] == 1
    assert meta["episodes"][0]["task_id"] == 1 and meta["episodes"][0]["placement_seed"] == 8
    # the gripper closes then opens again: a pick and a place
    grip = np.stack(reader.column("action"))[:, 6]
    assert grip.max() == 1.0 and grip[-1] == -1.0


def test_recorded_initial_states_are_not_official_init_states(recorded):
    """Placement seeds draw fresh scenes from LIBERO's samplers: the recorded one and those of seeds
    0..4 of two tasks are each far (in object positions) from every one of the 50 official init states."""
    init = np.load(recorded / "meta" / "init_states.npz")["init_state"]
    out = _in_libero_venv(f"""
        import json, numpy as np
        from affordvla_sim.tasks import make_spec, make_task
        task = make_task("libero", make_spec("libero", {{"renderer": "fast", "camera_size": 64}}))
        recorded = np.asarray({init.tolist()!r})
        dists = {{}}
        for tid in (1, 4):
            official = task.init_states("libero_spatial", tid)
            sampled = []
            for seed in range(5):
                task.reset(seed, suite="libero_spatial", task_id=tid, placement_seed=seed)
                sampled.append(task.sim_state())
            if tid == 1:
                sampled += list(recorded)
            free = task.env.sim.model.nq  # compare the positions (qpos): time and velocities aside
            d = [float(np.abs(official[:, 1:1 + free] - s[1:1 + free]).max(axis=1).min()) for s in sampled]
            dists[tid] = d
            assert official.shape[1] == len(sampled[0]), (official.shape, len(sampled[0]))
        task.close()
        print(json.dumps(dists))
    """, timeout=600)
    dists = json.loads(out.strip().splitlines()[-1])
    for tid, d in dists.items():
        assert min(d) > 1e-3, f"task {tid}: a recorded initial state equals an official one (distances {d})"


def test_the_hub_layout_trains_with_the_libero_experiment(compose, tmp_path):
    """A dataset the real LeRobot wrote in the hub's LeRobot LIBERO layout (cameras image /
    wrist_image, 8-dim state, 7-dim action; tests/fixtures/lerobot/v30_libero_layout), given masks by
    affordvla.annotate as a user of the hub's data would, trains with experiment=libero_spatial_cpu
    given only its root: the CPU-scale run and a GPU run differ in data source and scale alone."""
    from affordvla.data.annotate import main as annotate
    from affordvla.training.fit import run

    root = tmp_path / "libero_hub"
    shutil.copytree(Path(__file__).resolve().parents[1] / "fixtures" / "lerobot" / "v30_libero_layout", root)
    assert annotate([f"dataset={root}", "segmenter=color_prompt", "preset=libero", "progress=false"]) == 0
    meta = json.loads((root / "meta" / "affordance.json").read_text())
    assert meta["views"] == {"primary": "observation.images.image", "wrist": "observation.images.wrist_image"}
    assert meta["empty_masks"]["primary"] < meta["frames"] == 27  # the named red bowl is found in some frames
    cfg = compose("experiment=libero_spatial_cpu", "record.enabled=false", f"data.sources=[{{root: '{root}'}}]",
                  "trainer.max_steps=3", "trainer.val_check_interval=3", "trainer.compile=[]", "data.cache=none",
                  "data.batch_size=2", "data.val_batch_size=2", "data.val_fraction=0.34", "data.image_size=64",
                  "callbacks.sim_eval.enabled=false", "report.enabled=false", "optim.ema.enabled=false",
                  "logger=none", "trainer.enable_progress_bar=false", scale=False)
    assert list(cfg.data.modality.cameras) == ["observation.images.image", "observation.images.wrist_image"]
    result = run(cfg, tmp_path / "run")
    assert np.isfinite(result["metrics"]["train/loss_act"]) and np.isfinite(result["metrics"]["train/loss_aff"])


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["libero_spatial", "libero_object"])
def test_expert_solves_every_task(suite):
    """The scripted expert, without rendering, on two sampled scenes of each of the suite's 10 tasks."""
    out = _in_libero_venv(f"""
        import json, numpy as np
        from affordvla_sim.tasks import make_expert, make_spec, make_task
        task = make_task("libero", make_spec("libero", {{"renderer": "fast", "camera_size": 64}}))
        res = {{}}
        for tid in range(10):
            ok = 0
            for seed in (11, 12):
                task.reset(seed, suite="{suite}", task_id=tid, placement_seed=seed)
                for _ in range(10):
                    task.step(np.r_[np.zeros(6), -1.0])
                ex = make_expert("libero", task)
                for _ in range(300):
                    task.step(ex.act())
                    if task.success():
                        break
                ok += task.success()
            res[tid] = ok
        task.close()
        print(json.dumps(res))
    """, timeout=1200)
    res = json.loads(out.strip().splitlines()[-1])
    assert sum(res.values()) >= 18, res

"""The paper's main runs as experiment files: they compose with the paper's hyper-parameters and
pass a dry run here (config, the 4B model's shapes on the meta device, ZeRO-2 plan); on a GPU
cluster they are the real thing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from affordvla.training.fit import run

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "lerobot" / "v30_lerobot"

PAPER = {"libero_afford_vla": dict(devices=4, stage2=140_000), "bridge_afford_vla": dict(devices=8, stage2=200_000)}


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_experiment_has_the_paper_hyperparameters(compose, name):
    cfg = compose(f"experiment={name}", scale=False)
    assert cfg.backbone.preset == "qwen3vl_4b" and cfg.backbone.text_hidden_size == 2560 and cfg.backbone.vision_hidden_size == 1024
    assert len(cfg.data.views) == 2 and cfg.affordance_head.num_queries == 4
    assert (cfg.affordance_head.dim, cfg.affordance_head.num_layers, cfg.affordance_head.num_heads) == (256, 2, 8)
    assert cfg.pooling.name == "topk_st" and cfg.pooling.k == 16 and cfg.pooling.tau == 1.0
    assert cfg.action_head.num_layers == 16 and cfg.action_head.chunk_size == 8 and cfg.action_head.num_inference_steps == 4
    assert cfg.action_head.repeated_diffusion_steps == 4
    s1, s2 = cfg.schedule.stages
    assert s1.steps == 4000 and s1.pool_with == "gt" and set(s1.freeze) == {"vlm", "action_head", "w_aff"}
    assert cfg.trainer.max_steps - s1.steps == PAPER[name]["stage2"] and s2.pool_with == "predicted"
    assert (cfg.optim.lr_vlm, cfg.optim.lr_action_head, cfg.optim.lr_rest, cfg.optim.min_lr) == (1e-5, 1e-4, 2.5e-5, 1e-6)
    from affordvla.training.schedule import TrainingSchedule

    sched = TrainingSchedule(cfg.schedule, cfg.trainer.max_steps)
    warm = [sched.warmup_steps(st, cfg.optim.warmup_steps, cfg.optim.warmup_ratio) for st in sched.stages]
    assert tuple(cfg.optim.betas) == (0.9, 0.95) and warm == [400, 5000]
    assert cfg.data.batch_size == 16 and cfg.data.image_size == 224 and cfg.trainer.devices == PAPER[name]["devices"]
    assert cfg.trainer.strategy == "deepspeed" and cfg.trainer.deepspeed.stage == 2 and cfg.trainer.precision == "bf16-mixed"
    assert cfg.trainer.gradient_clip_val == 1.0 and cfg.logger.name == "wandb"


@pytest.mark.parametrize("name", sorted(PAPER))
def test_paper_experiment_dry_run_away_from_the_cluster(compose, name, tmp_path, monkeypatch):
    monkeypatch.delenv("AFFORDVLA_QWEN3VL_4B", raising=False)
    cfg = compose(f"experiment={name}", "dry_run=true", scale=False)
    result = run(cfg, tmp_path)
    report = json.loads((tmp_path / "dry_run.json").read_text())
    assert result["checkpoint"] is None and report == json.loads(json.dumps(result["dry_run"], default=str))
    # Qwen3-VL-4B's language model + vision encoder, its 151,936-row embedding included (4.44B)
    assert 4.3e9 < report["parameters"]["vlm"] < 4.6e9
    mem = report["memory_estimate"]  # ZeRO-2 bf16: bf16 weights + fp32 grads, master and Adam moments sharded
    n = report["parameters"]["total"]
    assert mem["sharded_bytes_per_param"] == 16 and mem["shards"] == PAPER[name]["devices"]
    assert report["memory_estimate_gib_per_device"] == round((2 * n + 16 * n / mem["shards"]) / 2**30, 1)
    assert report["parameters"]["action_head"] > 1e8  # DiT-B
    assert report["batch"]["effective"] == 16 * PAPER[name]["devices"]
    ds = report["strategy"]["deepspeed_config"]["zero_optimization"]
    assert ds["stage"] == 2 and ds["overlap_comm"] is True
    assert [s["warmup_steps"] for s in report["schedule"]] == [400, 5000]
    assert any("backbone.pretrained_path is not set" in line for line in report["not_checked"])
    assert any(line.startswith("data: not on this machine") for line in report["not_checked"])
    assert not list((tmp_path).glob("checkpoints"))  # nothing trained


def test_dry_run_checks_the_data_when_it_is_there(compose, tmp_path):
    cfg = compose("experiment=libero_afford_vla", "dry_run=true", "backbone.allow_random_init=true",
                  f"data.sources=[{{root: '{FIXTURE}'}}]", "data.views=[front,wrist]",
                  "data.modality.cameras=[observation.images.front,observation.images.wrist]", "data.mask_keys=[]",
                  "affordance=none", "schedule.name=main_only", "schedule.stages=[{name: main}]", scale=False)  # the fixture has no masks
    result = run(cfg, tmp_path)
    assert any(line.startswith("data: start-up pass") for line in result["dry_run"]["checked"])


def test_dry_run_still_fails_on_a_real_config_error(compose, tmp_path):
    from affordvla.errors import ConfigError

    cfg = compose("experiment=libero_afford_vla", "dry_run=true", "pooling.k=1000", scale=False)
    with pytest.raises(ConfigError, match="pooling.k=1000"):
        run(cfg, tmp_path)


def test_every_gpu_scale_experiment_gets_a_dry_run():
    from affordvla.config.store import experiment_files
    from affordvla.config.store import compose_config
    from tests.training.test_training import PAPER_SCALE

    assert PAPER_SCALE == set(PAPER)
    files = experiment_files()
    gpu = {n for n in files if compose_config([f"experiment={n}"]).trainer.accelerator == "gpu"}
    # the ablation rows run at the paper's scale by default: each is fast-dev-run at scale=smoke
    # (tests/training/test_training.py) and validated at scale=paper (tests/ablation/test_sweeps.py)
    rows = {n for n, path in files.items() if path.parent.name == "ablations"}
    assert gpu == set(PAPER) | rows, "a GPU experiment file is neither fast-dev-run nor dry-run tested"

"""wandb through Lightning's WandbLogger, offline (no server here): what a run logs, and resume
continuing the same run id. The run file is read back with affordvla.utils.wandb_offline."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from affordvla.inference.checkpoint import read_checkpoint
from affordvla.training.resume import RUN_KEY
from affordvla.utils.wandb_offline import offline_runs, read_run

ROOT = Path(__file__).resolve().parents[2]
FAKE = ROOT / "tests" / "scripts" / "fake_sim_evaluator.py"
ENV = {k: v for k, v in os.environ.items() if k not in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_DIR")}
ENV.update(HF_HUB_OFFLINE="1", NETRC=str(ROOT / "tests" / "fixtures" / "no-such-netrc"))  # not logged in
RUN = ["logger=wandb", "trainer.max_steps=4", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
       "trainer.log_every_n_steps=1", "trainer.enable_progress_bar=false", "callbacks.checkpoint_every_n_steps=2",
       "callbacks.sim_eval.enabled=true", "callbacks.sim_eval.every_n_steps=2", "callbacks.sim_eval.trials=10",
       "callbacks.sim_eval.workers=1", f"callbacks.sim_eval.command={json.dumps([sys.executable, str(FAKE), '--mode=ok'])}"]


def _fit(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "affordvla.fit", f"run_dir={run_dir}", *RUN, *extra], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def wandb_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("wandb") / "run"
    _fit(run_dir)
    files = offline_runs(run_dir)
    assert len(files) == 1, "not logged in: the run must be offline, under <run_dir>/wandb"
    return run_dir, read_run(files[0])


def test_offline_run_logs_losses_lrs_masks_images_and_sim_success(wandb_run):
    run_dir, run = wandb_run
    keys = {k for row in run["history"] for k in row}
    for key in ("train/loss", "train/loss_act", "train/loss_aff", "val/mask_iou", "val/mask_iou/primary",
                "val/action_mse", "sim_eval/success_rate", "sim_eval/success_ci95_low"):
        assert key in keys, key
    # learning rate per param group (one per freezable part)
    assert {f"lr-AdamW/{g}" for g in ("vlm", "action_head", "w_aff", "affordance_head", "aff_queries")} <= keys
    # the mask overlay image of each validation
    images = [row for row in run["history"] if row.get("val/masks/_type") == "images/separated"]
    assert len(images) == 2
    assert len(list(run_dir.glob("wandb/offline-run-*/files/media/images/val/masks_*.png"))) == 2
    # sim success at the checkpoint's step (the fake evaluator reports step/10)
    sim = {row["trainer/global_step"] if "trainer/global_step" in row else row["_step"]: row["sim_eval/success_rate"]
           for row in run["history"] if "sim_eval/success_rate" in row}
    assert sorted(sim.values()) == pytest.approx([0.2, 0.4])
    # the resolved config goes with the run
    pooling = run["config"]["pooling"]
    assert (pooling.get("value", pooling))["name"] == "topk_st"


def test_checkpoint_stores_the_run_id_and_resume_continues_that_run(wandb_run, tmp_path):
    run_dir, run = wandb_run
    ckpt = run_dir / "checkpoints" / "step0000002.ckpt"
    assert read_checkpoint(ckpt)[RUN_KEY]["logger_ids"]["WandbLogger"] == run["run_id"]
    _fit(tmp_path / "resumed", f"ckpt_path={ckpt}", "callbacks.sim_eval.enabled=false")
    resumed = read_run(offline_runs(tmp_path / "resumed")[0])
    assert resumed["run_id"] == run["run_id"]
    assert "train/loss" in {k for row in resumed["history"] for k in row}


def test_online_only_when_logged_in(monkeypatch, tmp_path):
    from affordvla.training.trainer import wandb_logged_in

    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("NETRC", str(tmp_path / "netrc"))
    assert not wandb_logged_in()
    (tmp_path / "netrc").write_text("machine api.wandb.ai\n  login user\n  password abc\n")
    assert wandb_logged_in()
    monkeypatch.setenv("NETRC", str(tmp_path / "none"))
    monkeypatch.setenv("WANDB_API_KEY", "k" * 40)
    assert wandb_logged_in()


def test_reader_rejects_a_file_that_is_not_a_wandb_run(tmp_path):
    bad = tmp_path / "run-x.wandb"
    bad.write_bytes(b"not a run")
    with pytest.raises(ValueError, match="not a wandb run file"):
        read_run(bad)

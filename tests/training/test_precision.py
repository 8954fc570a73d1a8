"""bf16 weights on CPU: the paths DeepSpeed bf16 and ``bf16-true`` take on a GPU.

Under DeepSpeed's bf16 every parameter and buffer of the model becomes bf16 and Lightning adds no
autocast; under ``bf16-true`` the same, by ``module.to(bfloat16)``. Both precision plugins also
cast every float tensor of the batch. These tests run those casts here (CPU supports bf16) and
check what must stay fp32: the batch, the normalisation stats, the targets and the loss.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch.plugins.precision import HalfPrecision

from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.data.normalize import KeyNormalizer
from affordvla.inference.checkpoint import read_checkpoint
from affordvla.models.build import build_policy
from affordvla.training.precision import Fp32BatchDeepSpeedPrecision, Fp32BatchHalfPrecision

ROOT = Path(__file__).resolve().parents[2]


def test_the_batch_stays_fp32_under_the_projects_precision_plugins():
    batch = {"state": torch.tensor([[1234.5678]]), "images": torch.zeros(1, 1, 3, 2, 2, dtype=torch.uint8)}
    assert HalfPrecision("bf16-true").convert_input(batch)["state"].dtype == torch.bfloat16  # what Lightning does
    for plugin in (Fp32BatchHalfPrecision("bf16-true"), Fp32BatchDeepSpeedPrecision("bf16-mixed")):
        out = plugin.convert_input(batch)
        assert out["state"].dtype == torch.float32 and out["state"].item() == pytest.approx(1234.5678)
        assert out["images"].dtype == torch.uint8


def test_trainer_uses_them(compose, tmp_path):
    from affordvla.training.trainer import build_trainer

    trainer = build_trainer(compose("experiment=synthetic_afford_vla", "trainer.precision=bf16-true"), tmp_path,
                            checkpointing=False)
    assert isinstance(trainer.precision_plugin, Fp32BatchHalfPrecision)
    trainer = build_trainer(compose("experiment=synthetic_afford_vla"), tmp_path, checkpointing=False)
    assert trainer.precision_plugin.precision == "32-true"


def test_normalisation_stats_survive_a_bf16_cast_at_full_precision():
    stats = {"min": [1234.5678, -0.001], "max": [1300.25, 0.003], "mean": [1250.0, 0.0], "std": [10.0, 0.001]}
    norm = KeyNormalizer("state", "min_max", stats)
    x = torch.tensor([[1250.125, 0.002]])
    want = norm.normalize(x)
    norm = norm.to(torch.bfloat16)
    assert norm.min.dtype == torch.float32 and norm.min[0].item() == pytest.approx(1234.5678, abs=1e-4)
    assert torch.equal(norm.normalize(x), want)  # bf16 stats would put 1250.125 at the wrong place
    assert norm.normalize(x.bfloat16()).dtype == torch.float32
    assert norm.raw.dtype == torch.bool


def _policy_and_batch(compose, *overrides):
    cfg = compose("affordance=internal", "schedule=one_stage_pred", "pooling=topk_st", *overrides)
    check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    return build_policy(cfg, dm.stats()), next(iter(dm.val_dataloader()))


@pytest.mark.parametrize("pooling", ["topk_st", "soft", "hard"])
def test_a_bf16_policy_trains_and_predicts_with_fp32_islands(compose, pooling):
    """Every parameter bf16 (what DeepSpeed bf16 makes of the model), an fp32 batch: the training
    forward and predict_action run; the losses, logits and actions are fp32 and agree with the
    fp32 model's to bf16 precision."""
    torch.manual_seed(0)
    policy, batch = _policy_and_batch(compose, f"pooling={pooling}")
    ref, _ = _policy_and_batch(compose, f"pooling={pooling}")
    ref.load_state_dict(policy.state_dict())
    policy = policy.to(torch.bfloat16)
    assert all(p.dtype == torch.bfloat16 for p in policy.parameters())
    assert policy.normalizer.state.min.dtype == torch.float32
    out = policy(batch)
    assert out.loss_act.dtype == torch.float32 and out.loss_aff.dtype == torch.float32
    assert out.logits.dtype == torch.float32  # the logits' dot product is an fp32 island
    (out.loss_act + out.loss_aff).backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in policy.parameters())
    pred = policy.predict_action(batch, generator=torch.Generator().manual_seed(0))
    want = ref.predict_action(batch, generator=torch.Generator().manual_seed(0))
    assert pred["actions"].dtype == torch.float32 and torch.isfinite(pred["actions"]).all()
    span = (want["actions"].amax() - want["actions"].amin()).item()
    assert (pred["actions"] - want["actions"]).abs().max().item() < 0.15 * span


def test_bf16_true_training_through_the_cli_keeps_fp32_stats(tmp_path):
    """`fit trainer.precision=bf16-true` used to stop at its first step with `mat1 and mat2 must have
    the same dtype` (the failure DeepSpeed bf16 hits on a GPU)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    from tests.conftest import TEST_SCALE

    proc = subprocess.run([sys.executable, "-m", "affordvla.fit", *TEST_SCALE, "experiment=synthetic_afford_vla",
                           "trainer.precision=bf16-true", "trainer.max_steps=2", "trainer.enable_progress_bar=false",
                           "logger=csv", f"run_dir={tmp_path}"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    ckpt = read_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    state = ckpt["state_dict"]
    assert state["policy.action_head.cond_proj.weight"].dtype == torch.bfloat16
    stats = ckpt["affordvla"]["norm_stats"]
    assert state["policy.normalizer.action.max"].dtype == torch.float32
    assert state["policy.normalizer.action.max"].tolist() == pytest.approx(stats["action"]["max"], abs=0)

"""GPU tests (``-m gpu``; skipped without CUDA): what only a GPU shows. ``make gpu-check`` runs
them on a lent machine (tools/gpu/gpu_check.py) and puts their outcome in its JSON.

* bf16-mixed training steps through the real ``fit`` command (Lightning's autocast);
* DeepSpeed ZeRO-2 on one GPU with NCCL, bf16 (every parameter bf16, no autocast);
* fp32 vs bf16 agreement of the tiny policy's training loss and predicted actions;
* ``predict_action`` on CUDA (fp32 actions on the device, bf16 weights);
* which SDPA backend the attention layers actually ran (the profiler's ATen operator names), written to
  ``$AFFORDVLA_GPU_REPORT`` when set.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.conftest import TEST_SCALE

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")]


def _env():
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TORCH_EXTENSIONS_DIR": str(ROOT / ".cache" / "torch_extensions_gpu")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    return env


def _report(key: str, value) -> None:
    path = os.environ.get("AFFORDVLA_GPU_REPORT")
    if path:
        data = json.loads(Path(path).read_text()) if Path(path).exists() else {}
        data[key] = value
        Path(path).write_text(json.dumps(data, indent=1))


def _fit(tmp_path: Path, *overrides: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "affordvla.fit", *TEST_SCALE, "experiment=synthetic_afford_vla",
                           "trainer.accelerator=gpu", "trainer.devices=1", "trainer.max_steps=4", "logger=csv",
                           "trainer.enable_progress_bar=false", "trainer.log_every_n_steps=1", f"run_dir={tmp_path}",
                           *overrides], cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert all(v == v and abs(v) < 1e6 for v in metrics.values()), metrics
    return {"stdout": proc.stdout, "metrics": metrics}


def _tiny_policy():
    from affordvla.training.checks import check_fit_config
    from affordvla.data.datamodule import build_datamodule
    from affordvla.models.build import build_policy
    from affordvla.config.store import compose_config

    cfg = compose_config([*TEST_SCALE, "experiment=synthetic_afford_vla"])
    check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    torch.manual_seed(0)
    policy = build_policy(cfg, dm.stats())
    with torch.no_grad():  # a random-init head barely listens to its inputs: make every input matter
        for p in policy.action_head.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return policy, next(iter(dm.val_dataloader()))


def test_fp32_and_bf16_agree_on_the_tiny_policy():
    policy, batch = _tiny_policy()
    policy = policy.cuda()
    batch = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    g = lambda: torch.Generator(device="cuda").manual_seed(0)  # noqa: E731
    torch.manual_seed(1)
    ref_loss = policy(batch).loss_act.item()
    ref = policy.predict_action(batch, generator=g())["actions"]
    half = policy.to(torch.bfloat16)
    torch.manual_seed(1)
    loss = half(batch).loss_act.item()
    out = half.predict_action(batch, generator=g())["actions"]
    span = (ref.amax() - ref.amin()).item()
    err = (out - ref).abs().max().item() / span
    _report("fp32_vs_bf16", {"loss_fp32": ref_loss, "loss_bf16": loss, "action_max_err_over_range": err})
    assert abs(loss - ref_loss) <= 0.05 * abs(ref_loss) + 1e-3
    assert err < 0.1


def test_predict_action_on_cuda_returns_fp32_on_the_device():
    policy, batch = _tiny_policy()
    policy = policy.to("cuda", torch.bfloat16)
    obs = {"images": batch["images"][0], "state": batch["state"][0], "instruction": batch["instruction"][0]}
    out = policy.predict_action(obs, generator=torch.Generator(device="cuda").manual_seed(0))
    assert out["actions"].device.type == "cuda" and out["actions"].dtype == torch.float32
    assert torch.isfinite(out["actions"]).all()


def test_sdpa_backend_actually_used():
    """The attention operators the policy's forward dispatched to, from the profiler's ATen names
    (tests/gpu/sdpa.py): every call a fused backend (flash, memory-efficient or cuDNN attention),
    none the math fallback. Kernel names are not used: GEMM kernels can be called cutlass_*."""
    from torch.profiler import ProfilerActivity, profile

    from tests.gpu.sdpa import fused_only, sdpa_backends

    policy, batch = _tiny_policy()
    policy = policy.to("cuda", torch.bfloat16)
    batch = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
    policy.predict_action(batch)
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        policy.predict_action(batch)
        torch.cuda.synchronize()
    averages = prof.key_averages()
    counts = sdpa_backends(averages)
    kernels = sorted({e.key for e in averages if "attention" in e.key.lower() or "fmha" in e.key.lower()
                      or "flash" in e.key.lower()})
    _report("sdpa_backend", {"calls_per_backend": counts, "attention_kernels": kernels[:10]})
    assert fused_only(counts), counts


# the two `fit` subprocesses last: the slowest, so a time-out costs the quick tests nothing
def test_bf16_mixed_training_steps(tmp_path):
    out = _fit(tmp_path, "trainer.precision=bf16-mixed")
    _report("bf16_mixed_training", {"metrics": out["metrics"]})


def test_deepspeed_zero2_one_gpu_nccl_bf16(tmp_path):
    pytest.importorskip("deepspeed", reason="deepspeed is not importable (not in the carried .gpu-wheels bundle?)")
    out = _fit(tmp_path, "trainer=deepspeed_zero2", "trainer.devices=1", "trainer.precision=bf16-mixed",
               "callbacks.checkpoint_every_n_steps=4")
    states = torch.load(tmp_path / "checkpoints" / "last.ckpt" / "checkpoint" / "mp_rank_00_model_states.pt",
                        weights_only=False, map_location="cpu")
    assert states["module"]["policy.action_head.cond_proj.weight"].dtype == torch.bfloat16
    assert states["module"]["policy.normalizer.state.min"].dtype == torch.float32
    assert "DeepSpeed process group backend: nccl" in out["stdout"]
    _report("deepspeed_zero2_one_gpu", {"metrics": out["metrics"]})

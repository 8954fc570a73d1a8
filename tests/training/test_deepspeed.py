"""DeepSpeed ZeRO-2 through Lightning on CPU processes (gloo): the sharded path CI can run.

Each run is the real CLI (``python -m affordvla.fit trainer=deepspeed_zero2_cpu``); with 2 devices
Lightning launches the second process itself. DeepSpeed compiles its shared-memory comm op once
(~40 s) into ``.cache/torch_extensions/<python>-<torch>``.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch

from affordvla.inference.checkpoint import checkpoint_config, load_policy, read_checkpoint
from affordvla.errors import ConfigError
from affordvla.training.checks import check_fit_config

ROOT = Path(__file__).resolve().parents[2]
# one build folder per stack: the op's build files record the interpreter's paths, so the main venv
# and .venv-compat (make compat) sharing one folder would rebuild it over each other
_STACK = f"py{sys.version_info.major}{sys.version_info.minor}-torch{torch.__version__.split('+')[0]}"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "TORCH_EXTENSIONS_DIR": str(ROOT / ".cache" / "torch_extensions" / _STACK),
       "OMP_NUM_THREADS": "1"}
# stage 1 (VLM, action head and W_aff frozen) is steps 1-2; weight decay large enough that a
# frozen-but-decayed weight would show
COMMON = ["trainer=deepspeed_zero2_cpu", "trainer.enable_progress_bar=false", "trainer.limit_val_batches=0",
          "trainer.log_every_n_steps=1", "logger=csv", "callbacks.checkpoint_every_n_steps=2", "trainer.max_steps=4",
          "schedule.stages.0.fraction=null", "schedule.stages.0.steps=2", "optim.warmup_ratio=null", "optim.warmup_steps=0",
          "optim.weight_decay=0.1", "data.batch_size=4"]


def _fit(run_dir: Path, *overrides: str, timeout: int = 420) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "affordvla.fit", *COMMON, f"run_dir={run_dir}", *overrides], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


def _losses(run_dir: Path) -> dict[int, float]:
    with open(run_dir / "logs" / "metrics.csv") as fh:
        return {int(r["step"]): float(r["train/loss"]) for r in csv.DictReader(fh) if r.get("train/loss")}


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("zero2") / "straight"
    proc = _fit(run, "trainer.devices=2")
    return run, proc


def test_two_process_zero2_trains_shards_and_consolidates(two_process_run):
    run, proc = two_process_run
    assert "effective batch size 8 = 4 per device x 2 device(s) x 1 accumulation step(s); strategy AffordDeepSpeedStrategy" in proc.stdout
    folder = run / "checkpoints" / "last.ckpt"
    shards = sorted(p.name for p in (folder / "checkpoint").iterdir())
    # ZeRO-2: one optimizer-state shard per process, one copy of the model states
    assert shards == ["mp_rank_00_model_states.pt", "zero_pp_rank_0_mp_rank_00_optim_states.pt",
                      "zero_pp_rank_1_mp_rank_00_optim_states.pt"]
    assert not list((run / "checkpoints").glob(".*tmp")), "a temporary checkpoint folder was left behind"
    single = run / "checkpoints" / "last.consolidated.ckpt"
    ckpt = torch.load(single, weights_only=True)  # the consolidated file needs no unpickling of objects
    assert ckpt["global_step"] == 4 and "affordvla" in ckpt and "optimizer_states" not in ckpt
    streams = ckpt["affordvla_rng"]["per_rank"]["torch"]  # each rank drew its own noise and times
    assert streams.shape[0] == 2 and not torch.equal(streams[0], streams[1])
    policy, cfg = load_policy(single)
    assert cfg.trainer.strategy == "deepspeed" and cfg.trainer.devices == 2
    assert all(torch.isfinite(p).all() for p in policy.parameters())
    assert len(_losses(run)) == 4


def test_frozen_parts_stay_exactly_frozen_under_zero2(two_process_run):
    """ZeRO fills the gradients of frozen parameters with zeros; with AdamW's weight decay they would
    drift during stage 1. Their LR is 0 in the stage that freezes them, so they are bit-identical."""
    from affordvla.models.build import build_policy
    from affordvla.data.datamodule import build_datamodule

    run, _ = two_process_run
    ckpt = read_checkpoint(run / "checkpoints" / "step0000002.ckpt")  # a folder: consolidated on the fly
    assert (run / "checkpoints" / "step0000002.consolidated.ckpt").is_file()
    cfg = checkpoint_config(ckpt)
    L.seed_everything(cfg.seed, workers=True, verbose=False)  # as fit does before building the policy
    init = build_policy(cfg, build_datamodule(cfg.data, cfg.action_head).stats()).state_dict()
    after = {k[len("policy."):]: v for k, v in ckpt["state_dict"].items()}
    frozen = [k for k in init if k.startswith(("backbone.model.", "action_head.", "embedder."))]
    trained = [k for k in init if k.startswith("affordance_head.")]
    assert frozen and trained
    moved = [k for k in frozen if not torch.equal(init[k], after[k])]
    assert not moved, f"stage 1 moved frozen weights: {moved[:5]}"
    assert any(not torch.equal(init[k], after[k]) for k in trained), "the affordance head did not train in stage 1"


def test_two_process_zero2_resume_matches_the_straight_run(two_process_run, tmp_path):
    run, _ = two_process_run
    resumed = tmp_path / "resumed"
    proc = _fit(resumed, "trainer.devices=2", f"ckpt_path={run / 'checkpoints' / 'step0000002.ckpt'}")
    assert "resuming from" in proc.stdout
    straight, again = _losses(run), _losses(resumed)
    assert sorted(again) == [2, 3], again  # Lightning's CSV step column counts from 0: steps 3 and 4
    for step in again:
        assert again[step] == straight[step], f"step {step + 1}: {again[step]!r} != {straight[step]!r}"
    assert read_checkpoint(resumed / "checkpoints" / "last.ckpt")["global_step"] == 4


def _preempt(run_dir: Path, how: str, bin_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    """The fit under tests/fixtures/cluster/signal_fit.py: ``how`` (TERM:3, USR1:save) signals rank 0."""
    env = {**ENV, "AFFORDVLA_TEST_SIGNAL": how, "SLURM_JOB_ID": "5151", "PATH": f"{bin_dir}{os.pathsep}{ENV['PATH']}"}
    script = ROOT / "tests" / "fixtures" / "cluster" / "signal_fit.py"
    return subprocess.run([sys.executable, str(script), *COMMON, f"run_dir={run_dir}", *overrides], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=420)


@pytest.mark.parametrize("how, step", [("TERM:random", None), ("USR1:save", 2)])
def test_two_process_zero2_preempted_by_a_signal_resumes_with_the_straight_runs_losses(two_process_run, tmp_path, how, step):
    """A signal to rank 0 only (the other rank learns of it in the step's all-reduce): both ranks
    write the sharded checkpoint of that step and exit 128+signal; SIGUSR1 asks the (fake) scontrol
    to requeue. ``resume=auto`` then continues with the losses of the uninterrupted run."""
    import random
    import signal as _signal

    run, _ = two_process_run
    if step is None:
        step = random.choice([1, 3])  # steps without a periodic checkpoint
        how = f"TERM:{step}"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "scontrol").write_text(f"#!/bin/sh\necho \"$@\" >> {tmp_path / 'scontrol.log'}\n")
    (bin_dir / "scontrol").chmod(0o755)
    preempted = tmp_path / "preempted"
    proc = _preempt(preempted, how, bin_dir, "trainer.devices=2")
    sig = _signal.SIGTERM if how.startswith("TERM") else _signal.SIGUSR1
    assert proc.returncode == 128 + sig, f"{how}: exit {proc.returncode}\n{proc.stdout[-2000:]}{proc.stderr[-4000:]}"
    assert f"{_signal.Signals(sig).name} at training step {step}: wrote checkpoint" in proc.stderr, proc.stderr[-3000:]
    requeues = (tmp_path / "scontrol.log").read_text().split() if (tmp_path / "scontrol.log").exists() else []
    assert requeues == (["requeue", "5151"] if sig == _signal.SIGUSR1 else []), requeues
    ckpts = preempted / "checkpoints"
    assert not list(ckpts.glob(".*")), f"temporary checkpoint folders left: {sorted(p.name for p in ckpts.iterdir())}"
    assert read_checkpoint(ckpts / "last.ckpt")["global_step"] == step
    _fit(preempted, "trainer.devices=2", "resume=auto")
    straight, again = _losses(run), _losses(preempted)
    assert sorted(again) == sorted(straight) == [0, 1, 2, 3], (sorted(again), sorted(straight))
    for s in straight:
        assert again[s] == straight[s], f"{how}, step {s + 1}: {again[s]!r} != {straight[s]!r}"
    assert read_checkpoint(ckpts / "last.ckpt")["global_step"] == 4


def test_one_process_zero2_with_gradient_accumulation_from_the_trainer(tmp_path):
    proc = _fit(tmp_path, "trainer.devices=1", "trainer.accumulate_grad_batches=2", "trainer.max_steps=2", "schedule=one_stage_pred",
                "callbacks.checkpoint_every_n_steps=null", "schedule.stages.0.fraction=null", "schedule.stages.0.steps=null")
    assert "effective batch size 8 = 4 per device x 1 device(s) x 2 accumulation step(s)" in proc.stdout
    ckpt = read_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 2
    # Lightning put the Trainer's accumulation (not a JSON) into DeepSpeed's config
    model_states = torch.load(tmp_path / "checkpoints" / "last.ckpt" / "checkpoint" / "mp_rank_00_model_states.pt",
                              weights_only=False)
    assert model_states["ds_config"]["gradient_accumulation_steps"] == 2
    assert model_states["ds_config"]["zero_optimization"]["stage"] == 2
    out = subprocess.run([sys.executable, "-m", "affordvla.consolidate", f"checkpoint={tmp_path / 'checkpoints' / 'last.ckpt'}",
                          f"out={tmp_path / 'one.ckpt'}"], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "step 2" in out.stdout and read_checkpoint(tmp_path / "one.ckpt")["global_step"] == 2


@pytest.mark.parametrize("overrides, needle", [
    (("trainer.strategy=deepspeed_stage_2",), "use trainer.strategy=deepspeed"),
    (("trainer=deepspeed_zero2_cpu", "trainer.precision=16-mixed"), "DeepSpeed's CPU path has no fp16"),
    (("trainer=deepspeed_zero2_cpu", "trainer.deepspeed.stage=3"), "trainer.deepspeed.stage=3 is not a valid choice"),
])
def test_bad_deepspeed_settings_fail_before_training(compose, overrides, needle):
    with pytest.raises(ConfigError, match=needle):
        check_fit_config(compose(*overrides))


def test_consolidate_cli_rejects_a_non_deepspeed_path(tmp_path):
    out = subprocess.run([sys.executable, "-m", "affordvla.consolidate", f"checkpoint={tmp_path}"], cwd=ROOT, env=ENV,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "not a DeepSpeed checkpoint folder" in out.stderr


def test_torchrun_launch_script_runs_two_zero2_processes(tmp_path):
    """The documented torchrun route (Lightning's TorchElasticEnvironment), one node, 2 CPU ranks."""
    env = {**ENV, "NNODES": "1", "GPUS": "2", "RUN_DIR": str(tmp_path / "run"), "MASTER_PORT": "29517",
           "PYTHON": sys.executable}
    proc = subprocess.run(["bash", str(ROOT / "tools" / "cluster" / "torchrun_train.sh"), "trainer=deepspeed_zero2_cpu",
                           "trainer.max_steps=2", "schedule=one_stage_pred", "trainer.enable_progress_bar=false",
                           "trainer.limit_val_batches=0", "data.batch_size=4"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=420)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "effective batch size 8 = 4 per device x 2 device(s)" in proc.stdout
    assert proc.stdout.count("[affordvla] finished") == 1  # rank 0 only
    shards = sorted(p.name for p in (tmp_path / "run" / "checkpoints" / "last.ckpt" / "checkpoint").glob("zero_pp_rank_*"))
    assert len(shards) == 2


def test_slurm_environment_is_lightnings_own(compose, tmp_path, monkeypatch):
    """Under srun, Lightning's SLURMEnvironment supplies ranks and the master address to our strategy."""
    from lightning.fabric.plugins.environments import SLURMEnvironment

    from affordvla.training.trainer import build_trainer

    # Lightning's SLURMEnvironment writes MASTER_ADDR/PORT into os.environ: register them with
    # monkeypatch so they are removed again (a leaked MASTER_ADDR=node7 hangs later DDP tests)
    for k in ("MASTER_ADDR", "MASTER_PORT", "NODE_RANK", "LOCAL_RANK", "WORLD_SIZE", "RANK"):
        monkeypatch.setenv(k, "")
        monkeypatch.delenv(k)
    for k, v in dict(SLURM_NTASKS="1", SLURM_NTASKS_PER_NODE="1", SLURM_JOB_NAME="affordvla", SLURM_JOB_ID="42",
                     SLURM_NODELIST="node7", SLURM_PROCID="0", SLURM_LOCALID="0", SLURM_NODEID="0").items():
        monkeypatch.setenv(k, v)
    cfg = compose("trainer=deepspeed_zero2_cpu", "trainer.devices=1", "logger=none")
    trainer = build_trainer(cfg, tmp_path, checkpointing=False)
    env = trainer.strategy.cluster_environment
    assert isinstance(env, SLURMEnvironment) and env.main_address == "node7" and env.global_rank() == 0


def test_the_slurm_test_leaves_no_master_address_behind():
    """Runs after the SLURM test (file order): the fake node name must not reach later subprocesses."""
    assert os.environ.get("MASTER_ADDR") != "node7"


def test_zero2_bf16_trains_on_cpu_with_fp32_stats_and_batch(tmp_path):
    """DeepSpeed's bf16 mode (bf16 parameters and buffers, no autocast) on a CPU process: the path a
    GPU run takes. It used to stop at the first step with `mat1 and mat2 must have the same dtype`."""
    proc = _fit(tmp_path, "trainer.devices=1", "trainer.precision=bf16-mixed", "trainer.max_steps=3",
                "callbacks.checkpoint_every_n_steps=3")
    assert "DeepSpeed process group backend: gloo" in proc.stdout
    states = torch.load(tmp_path / "checkpoints" / "last.ckpt" / "checkpoint" / "mp_rank_00_model_states.pt",
                        weights_only=False)
    assert states["ds_config"]["bf16"]["enabled"] is True
    module = states["module"]
    assert module["policy.action_head.cond_proj.weight"].dtype == torch.bfloat16  # DeepSpeed cast the model
    assert module["policy.normalizer.state.min"].dtype == torch.float32  # the stats did not follow
    assert all(v == v for v in _losses(tmp_path).values())  # finite, logged
    policy, _ = load_policy(tmp_path / "checkpoints" / "last.ckpt")
    assert all(torch.isfinite(p).all() for p in policy.parameters())


def test_two_process_zero2_with_the_run_report_validates_on_every_rank(tmp_path):
    """The report's final held-out validation is collective: with rank 0 alone calling it, the run
    hung at its first all-reduce."""
    _fit(tmp_path, "trainer.devices=2", "report.enabled=true", "trainer.limit_val_batches=1", "trainer.max_steps=3",
         "callbacks.checkpoint_every_n_steps=3", timeout=300)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert "val/action_mse" in metrics and (tmp_path / "report").exists()

"""Exact resume: 2N steps straight == N steps + crash + resume + N steps (CPU, fp32).

Covers weights, optimizer, LR schedule, RNG (flow-matching noise and times, dropout), the
data-loader position mid-epoch, the schedule's stage, atomic checkpoint files, and resume=auto.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import torch

from affordvla.models.build import build_policy, checkpoint_meta
from affordvla.training.trainer import build_trainer
from affordvla.inference.checkpoint import read_checkpoint
from affordvla.errors import ConfigError
from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.data.sampler import ResumableDataLoader, ResumableSampler
from affordvla.training.module import AffordVLAModule
from affordvla.training.resume import RNG_KEY, AtomicCheckpointIO, find_resume_checkpoint, stored_run_info

ROOT = Path(__file__).resolve().parents[2]

# 12 training samples, batch 4: an epoch is 3 steps, so step 4 (the crash) is mid-epoch 1;
# stage 1 is 3 steps; validation at step 4 (the checkpoint step) must not shift the RNG
RUN = ("data.num_train_samples=12", "data.num_val_samples=4", "data.batch_size=4", "data.val_batch_size=4",
       "schedule.stages.0.fraction=null", "schedule.stages.0.steps=3", "optim.warmup_ratio=null", "optim.warmup_steps=2",
       "callbacks.checkpoint_every_n_steps=4", "trainer.val_check_interval=2", "trainer.max_steps=8",
       "trainer.log_every_n_steps=1", "action_head.dropout=0.1", "logger=csv")


class Record(L.Callback):
    """Per step: the losses, a fingerprint of the batch, and the learning rates."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        lrs = tuple(g["lr"] for g in trainer.optimizers[0].param_groups)
        data = float(batch["state"].double().sum() + batch["actions"].double().sum())
        self.rows.append((trainer.global_step, float(loss), data, lrs))


class CrashAt(L.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        if trainer.global_step >= self.step:
            trainer.should_stop = True  # the checkpoint of this step is still written (ModelCheckpoint runs last)


def _train(cfg, run_dir: Path, *callbacks, ckpt_path=None):
    schedule = check_fit_config(cfg)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    dm = build_datamodule(cfg.data, cfg.action_head)
    policy = build_policy(cfg, dm.stats())
    module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
    resume = stored_run_info(ckpt_path) if ckpt_path else None
    trainer = build_trainer(cfg, run_dir, extra_callbacks=callbacks, resume=resume)
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path, weights_only=True)
    return trainer, module


def test_straight_equals_crash_and_resume(compose, tmp_path):
    cfg = compose(*RUN, "trainer.deterministic=true")
    straight = Record()
    _, m_straight = _train(cfg, tmp_path / "straight", straight)

    first = Record()
    _train(cfg, tmp_path / "resumed", first, CrashAt(4))
    ckpt = tmp_path / "resumed" / "checkpoints" / "last.ckpt"
    stored = read_checkpoint(ckpt)
    assert stored["global_step"] == 4 and RNG_KEY in stored
    assert stored["loops"]["fit_loop"]["state_dict"]["combined_loader"][0]["batches"] == 1  # 1 batch into epoch 1
    second = Record()
    _, m_resumed = _train(cfg, tmp_path / "resumed", second, ckpt_path=str(ckpt))

    assert [r[0] for r in straight.rows] == list(range(1, 9))
    assert [r[0] for r in first.rows + second.rows] == list(range(1, 9))
    for a, b in zip(straight.rows, first.rows + second.rows):
        assert a[2] == b[2], f"step {a[0]}: a different batch after resume"
        assert a[3] == b[3], f"step {a[0]}: learning rates {a[3]} != {b[3]}"
        assert a[1] == b[1], f"step {a[0]}: loss {a[1]!r} != {b[1]!r}"
    for (name, p), q in zip(m_straight.policy.named_parameters(), m_resumed.policy.parameters()):
        assert torch.equal(p, q), f"{name} differs after resume"
    # the CSV log of the resumed run continues the same file, each step's loss once
    def losses(path):
        with open(path) as fh:
            return [(int(r["step"]), float(r["train/loss"])) for r in csv.DictReader(fh) if r.get("train/loss")]

    assert losses(tmp_path / "resumed" / "logs" / "metrics.csv") == losses(tmp_path / "straight" / "logs" / "metrics.csv")


def test_without_rng_restore_the_resumed_losses_differ(compose, tmp_path, monkeypatch):
    """The equality above is not vacuous: dropping the stored RNG state changes the resumed losses."""
    import affordvla.training.resume as resume

    cfg = compose(*RUN)
    straight = Record()
    _train(cfg, tmp_path / "s", straight)
    _train(cfg, tmp_path / "r", CrashAt(4))
    monkeypatch.setattr(resume, "restore_rng", lambda state: torch.manual_seed(12345))
    second = Record()
    _train(cfg, tmp_path / "r", second, ckpt_path=str(tmp_path / "r" / "checkpoints" / "last.ckpt"))
    assert [r[2] for r in straight.rows[4:]] == [r[2] for r in second.rows]  # same data ...
    assert [r[1] for r in straight.rows[4:]] != [r[1] for r in second.rows]  # ... different noise


def test_sampler_resumes_mid_epoch_and_splits_ranks():
    s = ResumableSampler(10, seed=3, shuffle=True, rank=0, world_size=1)
    s.set_epoch(2)
    full = list(s)
    s.resume_at(2, 4)
    assert list(s) == full[4:]
    assert list(s) == full  # a resume applies to one iteration only
    s.resume_at(1, 4)  # a resume for another epoch is ignored
    assert list(s) == full
    ranks = [list(ResumableSampler(10, seed=3, rank=r, world_size=3)) for r in range(3)]
    for r in ranks:
        ResumableSampler(10, seed=3, rank=0, world_size=3).set_epoch(0)
    assert all(len(r) == 4 for r in ranks)  # padded by wrapping: 12 = 3 x 4
    assert set(sum(ranks, [])) == set(range(10))
    other = ResumableSampler(10, seed=3, shuffle=True, rank=0, world_size=1)
    other.set_epoch(3)
    assert list(other) != full  # every epoch has its own order


def test_loader_state_counts_handed_out_batches_with_workers():
    data = torch.arange(40).float().unsqueeze(1)
    loader = ResumableDataLoader(data, sampler=ResumableSampler(40, seed=0), batch_size=4, drop_last=True, num_workers=2,
                                 generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    seen = [next(it) for _ in range(3)]  # the workers have prefetched more than 3
    state = loader.state_dict()
    assert state["batches"] == 3 and state["epoch"] == 0
    rest = list(it)
    fresh = ResumableDataLoader(data, sampler=ResumableSampler(40, seed=0), batch_size=4, drop_last=True, num_workers=0)
    fresh.load_state_dict(state)
    resumed = list(fresh)
    assert len(resumed) == 7 and all(torch.equal(a, b) for a, b in zip(resumed, rest))
    assert fresh.state_dict()["batches"] == 10
    del seen


def test_loader_with_another_batch_size_starts_the_epoch_over(recwarn):
    data = torch.arange(16).float()
    loader = ResumableDataLoader(data, sampler=ResumableSampler(16, seed=0), batch_size=2, drop_last=True)
    loader.load_state_dict({"epoch": 0, "batches": 3, "batch_size": 4, "seed": 0, "num_samples": 16, "world_size": 1})
    assert len(list(loader)) == 8
    assert any("batch_size: 4 -> 2" in str(w.message) for w in recwarn.list)


def test_atomic_checkpoint_write_keeps_the_previous_file_on_a_crash(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"step": 1, "w": torch.ones(3)}, path)

    def dying_save(obj, f, *a, **k):
        f.write(b"partial bytes")
        raise KeyboardInterrupt("killed while saving")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"step": 2, "w": torch.zeros(3)}, path)
    monkeypatch.undo()
    assert io.load_checkpoint(path)["step"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]  # no temporary file left behind


def test_checkpoints_load_weights_only(compose, tmp_path):
    """Every affordvla checkpoint loads without unpickling arbitrary objects (weights_only=True)."""
    cfg = compose(*RUN, "trainer.max_steps=6", "trainer.val_check_interval=null")
    _train(cfg, tmp_path)
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 6


def test_resume_auto_continues_the_newest_run_of_the_name(compose, tmp_path):
    runs = tmp_path / "runs" / "myexp"
    old, new = runs / "20260101-000000", runs / "20260102-000000"
    (old / "checkpoints").mkdir(parents=True)
    (old / "checkpoints" / "last.ckpt").write_bytes(b"x")
    assert find_resume_checkpoint(new, "myexp") == old / "checkpoints" / "last.ckpt"
    assert find_resume_checkpoint(runs / "other", "myexp") == old / "checkpoints" / "last.ckpt"
    assert find_resume_checkpoint(tmp_path / "runs" / "else" / "x", "myexp") is None
    (new / "checkpoints").mkdir(parents=True)
    (new / "checkpoints" / "last.ckpt").write_bytes(b"y")
    assert find_resume_checkpoint(new, "myexp") == new / "checkpoints" / "last.ckpt"


@pytest.mark.parametrize("overrides, needle", [
    (("resume.mode=sometimes",), "resume.mode='sometimes' is not a valid choice"),
    (("trainer.skip_nonfinite_steps=-1",), "must be >= 0"),
    (("resume=auto", "ckpt_path=/x.ckpt"), "set only one"),
    (("ckpt_path=/nonexistent/last.ckpt",), "does not exist"),
])
def test_bad_resume_settings_fail_clearly(compose, overrides, needle):
    with pytest.raises(ConfigError, match=needle):
        check_fit_config(compose(*overrides))


def test_an_unknown_resume_mode_lists_the_valid_ones():
    from affordvla.training.command import compose_checked

    with pytest.raises(ConfigError, match=r"Could not find 'resume/sometimes'.*auto.*never"):
        compose_checked(["resume=sometimes"])


def test_cli_resume_auto_continues_an_earlier_run(tmp_path):
    """The real CLI: a run stops after 3 steps; a new invocation with resume=auto finds its last.ckpt
    (runs/<name>/*/) and continues it in its own folder to max_steps."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    runs = tmp_path / "runs" / "resume_cli"
    common = [sys.executable, "-m", "affordvla.fit", "name=resume_cli", "callbacks.checkpoint_every_n_steps=3",
              "trainer.enable_progress_bar=false", "logger=csv", "data.num_train_samples=12", "data.batch_size=4",
              "trainer.limit_val_batches=0"]
    first = subprocess.run([*common, f"run_dir={runs}/a", "trainer.max_steps=3"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    second = subprocess.run([*common, f"run_dir={runs}/b", "trainer.max_steps=6", "resume=auto"], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr[-2000:]
    assert f"resume=auto: continuing {runs / 'a'}" in second.stdout
    assert "resuming from" in second.stdout and "effective batch size 4 = 4 per device x 1 device(s) x 1" in second.stdout
    assert read_checkpoint(runs / "a" / "checkpoints" / "last.ckpt")["global_step"] == 6

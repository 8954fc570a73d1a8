"""What a cluster does to a training job (issue 24), on one CPU process through the real ``run``:
preemption by SIGTERM / SIGUSR1 (at a random step and during a checkpoint write), a non-finite
loss or gradient, non-finite weights at a checkpoint, a full disk, a resumed run whose config or
dataset changed, and a second job on the same run folder. (The 2-process ZeRO-2 preemption is in
tests/training/test_deepspeed.py.)"""
from __future__ import annotations

import csv
import errno
import json
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch

import affordvla.training.trainer as trainer_mod
from affordvla.config.store import compose_config
from affordvla.errors import CheckpointWriteError, ConfigError, TrainingDiverged
from affordvla.inference.checkpoint import read_checkpoint
from affordvla.training.fit import run
from affordvla.training.run_lock import LOCK_NAME, RunLockedError, run_lock
from tests.conftest import TEST_SCALE

ROOT = Path(__file__).resolve().parents[2]
BASE = [*TEST_SCALE, "experiment=synthetic_afford_vla", "trainer.limit_val_batches=0", "callbacks.checkpoint_every_n_steps=2",
        "trainer.max_steps=6", "trainer.deterministic=true", "action_head.dropout=0.1"]


def _cfg(run_dir: Path, *extra: str):
    return compose_config([*BASE, f"run_dir={run_dir}", *extra])


def _losses(run_dir: Path) -> dict[int, float]:
    with open(run_dir / "logs" / "metrics.csv", newline="") as fh:
        return {int(float(r["step"])): float(r["train/loss"]) for r in csv.DictReader(fh) if r.get("train/loss")}


def _column(run_dir: Path, key: str) -> dict[int, float]:
    with open(run_dir / "logs" / "metrics.csv", newline="") as fh:
        return {int(float(r["step"])): float(r[key]) for r in csv.DictReader(fh) if r.get(key)}


def _only_complete_checkpoints(ckpts: Path) -> list[str]:
    names = sorted(p.name for p in ckpts.iterdir())
    assert all(not n.startswith(".") for n in names), f"temporary files left: {names}"
    for n in names:
        assert read_checkpoint(ckpts / n)["global_step"] > 0  # loads, weights_only
    return names


def _with_callbacks(monkeypatch, *extra):
    real = trainer_mod.build_callbacks
    monkeypatch.setattr(trainer_mod, "build_callbacks", lambda *a, **k: [*extra, *real(*a, **k)])


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("straight") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as every test here runs (conftest's per-test fixture): the same rounding
    try:
        run(_cfg(run_dir), None)
    finally:
        torch.set_num_threads(threads)
    return run_dir


# ---- preemption -----------------------------------------------------------------------------------
class SignalAt(L.Callback):
    """Sends ``sig`` to this process during training step ``step`` (delivered asynchronously, as a
    scheduler's signal is)."""

    def __init__(self, step: int, sig: int) -> None:
        self.step, self.sig, self.sent = step, sig, False

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step + 1 == self.step and not self.sent:
            self.sent = True
            os.kill(os.getpid(), self.sig)


@pytest.fixture
def fake_scontrol(tmp_path, monkeypatch) -> Path:
    """An ``scontrol`` on PATH that records its arguments, and a SLURM job id."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log_file = tmp_path / "scontrol.log"
    script = bin_dir / "scontrol"
    script.write_text(f"#!/bin/sh\necho \"$@\" >> {log_file}\n")
    script.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("SLURM_JOB_ID", "4242")
    return log_file


def _resume_and_compare(run_dir: Path, straight: Path, step: int) -> None:
    assert read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"] == step
    result = run(_cfg(run_dir, "resume=auto"), None)
    assert result.get("preempted") is None and read_checkpoint(result["checkpoint"])["global_step"] == 6
    want, got = _losses(straight), _losses(run_dir)
    assert sorted(got) == sorted(want) == list(range(6)), (sorted(got), sorted(want))
    for s in want:
        assert got[s] == want[s], f"step {s + 1} (signal at step {step}): {got[s]!r} != {want[s]!r}"
    _only_complete_checkpoints(run_dir / "checkpoints")


def test_sigterm_at_a_random_step_checkpoints_that_step_and_resumes_exactly(straight, tmp_path, monkeypatch, fake_scontrol):
    step = random.choice([1, 3, 5])  # steps without a periodic checkpoint (every 2)
    run_dir = tmp_path / "run"
    _with_callbacks(monkeypatch, SignalAt(step, signal.SIGTERM))
    result = run(_cfg(run_dir), None)
    stop = result["preempted"]
    assert stop is not None, f"SIGTERM at step {step} did not stop the run"
    assert (stop.step, stop.signum, stop.code) == (step, signal.SIGTERM, 128 + signal.SIGTERM)
    assert stop.requeued is None and not fake_scontrol.exists(), "SIGTERM (scancel sends it) must not requeue"
    assert result["checkpoint"] == str(run_dir / "checkpoints" / "last.ckpt")
    names = _only_complete_checkpoints(run_dir / "checkpoints")
    assert names == ["last.ckpt", *[f"step{s:07d}.ckpt" for s in range(2, step, 2)]], names
    assert not (run_dir / LOCK_NAME).exists(), "the run lock outlived the preempted run"
    assert signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, signal.default_int_handler) or callable(signal.getsignal(signal.SIGTERM))
    monkeypatch.undo()
    _resume_and_compare(run_dir, straight, step)


def test_sigusr1_during_a_checkpoint_write_requeues_and_the_written_checkpoint_is_complete(straight, tmp_path, monkeypatch,
                                                                                             fake_scontrol):
    """The signal lands while step 2's periodic checkpoint is being written: the write completes, it
    is not written a second time, the job asks SLURM to requeue it and exits at step 2."""
    import affordvla.training.resume as resume_mod

    real_save = resume_mod.atomic_torch_save
    writes: list[str] = []

    def save_with_signal(obj, path, **kw):
        writes.append(Path(path).name)
        if len(writes) == 1:
            os.kill(os.getpid(), signal.SIGUSR1)  # handled while this save is still to be written
        return real_save(obj, path, **kw)

    monkeypatch.setattr(resume_mod, "atomic_torch_save", save_with_signal)
    run_dir = tmp_path / "run"
    result = run(_cfg(run_dir), None)
    stop = result["preempted"]
    assert stop is not None and (stop.step, stop.signum, stop.code) == (2, signal.SIGUSR1, 128 + signal.SIGUSR1)
    assert writes == ["step0000002.ckpt", "last.ckpt"], writes  # the periodic pair only, once
    assert fake_scontrol.read_text().split() == ["requeue", "4242"]
    assert stop.requeued == "requeued SLURM job 4242"
    assert _only_complete_checkpoints(run_dir / "checkpoints") == ["last.ckpt", "step0000002.ckpt"]
    monkeypatch.undo()
    _resume_and_compare(run_dir, straight, 2)


def test_the_cli_exits_with_128_plus_the_signal_after_checkpointing(tmp_path):
    """The command a scheduler runs: SIGTERM from outside while it trains."""
    run_dir = tmp_path / "run"
    args = [sys.executable, "-m", "affordvla.fit", *BASE, f"run_dir={run_dir}", "trainer.max_steps=100000",
            "callbacks.checkpoint_every_n_steps=null"]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not _csv_has_rows(run_dir, 3) and proc.poll() is None:
            time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "SIGTERM at training step" in err and "Continue with resume=auto" in err and "Traceback" not in err, err[-3000:]
    step = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"]
    assert step >= 3 and f"step {step}:" in err.replace("training step", "step")
    assert not (run_dir / LOCK_NAME).exists()


def _csv_has_rows(run_dir: Path, n: int) -> bool:
    path = run_dir / "logs" / "metrics.csv"
    try:
        return len(_losses(run_dir)) >= n if path.exists() else False
    except (OSError, ValueError, KeyError):
        return False


# ---- divergence ----------------------------------------------------------------------------------
class NanActionsAt(L.Callback):
    """Training step(s) ``steps`` see NaN target actions: loss_act is NaN."""

    def __init__(self, *steps: int) -> None:
        self.steps = set(steps)
        self.before: dict[int, dict[str, torch.Tensor]] = {}
        self.after: dict[int, dict[str, torch.Tensor]] = {}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        step = trainer.global_step + 1
        if step in self.steps:
            batch["actions"].fill_(float("nan"))
            self.before[step] = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
            opt = trainer.optimizers[0]
            self.before[step].update({f"opt{i}.{k}": v.clone() for i, st in enumerate(opt.state.values())
                                      for k, v in st.items() if torch.is_tensor(v) and k != "step"})

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        step = trainer.global_step
        if step in self.steps:
            self.after[step] = {k: v.detach().clone() for k, v in pl_module.state_dict().items()}
            opt = trainer.optimizers[0]
            self.after[step].update({f"opt{i}.{k}": v.clone() for i, st in enumerate(opt.state.values())
                                     for k, v in st.items() if torch.is_tensor(v) and k != "step"})


def test_a_nan_loss_stops_the_run_naming_step_loss_and_last_good_checkpoint(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    _with_callbacks(monkeypatch, NanActionsAt(5))
    with pytest.raises(TrainingDiverged) as err:
        run(_cfg(run_dir), None)
    msg = str(err.value)
    for needle in ("training step 5", "loss_act=nan", "loss_act not finite", "before the weights were updated",
                   f"{run_dir / 'checkpoints' / 'last.ckpt'} (step 4", "trainer.skip_nonfinite_steps"):
        assert needle in msg, msg
    last = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert last["global_step"] == 4 and all(torch.isfinite(v).all() for v in last["state_dict"].values())
    assert not (run_dir / LOCK_NAME).exists()


def test_skip_nonfinite_steps_skips_without_moving_weights_or_moments_and_counts(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    nan = NanActionsAt(3)
    _with_callbacks(monkeypatch, nan)
    result = run(_cfg(run_dir, "trainer.skip_nonfinite_steps=1"), None)
    before, after = nan.before[3], nan.after[3]
    assert before.keys() == after.keys() and any(k.startswith("opt") for k in before)
    moved = [k for k in before if not torch.equal(before[k], after[k])]
    assert not moved, f"a skipped step moved {moved[:5]}"
    counts = _column(run_dir, "train/nonfinite_skipped")
    assert counts[1] == 0 and counts[2] == 1 and counts[5] == 1, counts  # CSV steps count from 0
    last = read_checkpoint(result["checkpoint"])
    assert last["global_step"] == 6 and last["affordvla"]["nonfinite_skipped"] == 1
    # a second non-finite step is one more than allowed
    monkeypatch.undo()
    _with_callbacks(monkeypatch, NanActionsAt(2, 4))
    with pytest.raises(TrainingDiverged, match=r"training step 4: .*trainer.skip_nonfinite_steps=1 already skipped"):
        run(_cfg(tmp_path / "again", "trainer.skip_nonfinite_steps=1"), None)


class NanGradientAt(L.Callback):
    """A finite loss whose gradient overflows: the action head's first weight gets an inf gradient."""

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step + 1 == self.step:
            # (the stage's freezing is applied after this hook: step 4 is stage 2's second step)
            p = [q for q in pl_module.policy.action_head.parameters() if q.requires_grad][0]
            handle = p.register_hook(lambda g: (handle.remove(), g * float("inf"))[1])


def test_a_non_finite_gradient_names_its_parameter_group(tmp_path, monkeypatch):
    _with_callbacks(monkeypatch, NanGradientAt(4))
    with pytest.raises(TrainingDiverged, match=r"training step 4: the gradient norm is not finite in parameter group\(s\) "
                                                r"action_head \(norm (inf|nan)\)"):
        run(_cfg(tmp_path / "run"), None)


class PoisonWeightsAt(L.Callback):
    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):  # before the checkpoint callbacks
        if trainer.global_step == self.step:
            with torch.no_grad():
                next(pl_module.policy.action_head.parameters()).fill_(float("nan"))


def test_a_checkpoint_with_non_finite_weights_is_never_written_over_a_good_one(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    _with_callbacks(monkeypatch, PoisonWeightsAt(4))
    with pytest.raises(TrainingDiverged, match=r"refusing to write the checkpoint of step 4: 1 parameter tensor\(s\) are "
                                                r"not finite \(action_head\."):
        run(_cfg(run_dir), None)
    assert _only_complete_checkpoints(run_dir / "checkpoints") == ["last.ckpt", "step0000002.ckpt"]
    last = read_checkpoint(run_dir / "checkpoints" / "last.ckpt")
    assert last["global_step"] == 2 and all(torch.isfinite(v).all() for v in last["state_dict"].values())


# ---- a full disk ---------------------------------------------------------------------------------
def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous_one_and_names_path_and_bytes(tmp_path, monkeypatch):
    """ENOSPC injected into the file write of step 4's checkpoint (after 64 kB)."""
    import affordvla.utils.io as io_mod

    run_dir = tmp_path / "run"
    state = {"armed": False, "written": 0}

    class ArmAt(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            state["armed"] = trainer.global_step == 4

    class FullDisk:
        """The checkpoint's file object: writes fail with ENOSPC once 64 kB are on the disk."""

        def __init__(self, fh) -> None:
            self.fh = fh

        def write(self, data):
            if state["armed"]:
                state["written"] += len(data)
                if state["written"] > 65536:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.fh.write(data)

        def flush(self):
            self.fh.flush()

    real_init = io_mod._WriteErrors.__init__

    def init(self, fh):
        real_init(self, FullDisk(fh))
    monkeypatch.setattr(io_mod._WriteErrors, "__init__", init)
    _with_callbacks(monkeypatch, ArmAt())
    with pytest.raises(CheckpointWriteError) as err:
        run(_cfg(run_dir), None)
    msg = str(err.value)
    target = run_dir / "checkpoints" / "step0000004.ckpt"
    assert f"cannot write checkpoint {target}: no space left on the device" in msg, msg
    assert "it needs about" in msg and "bytes)" in msg and "MB free there" in msg, msg
    assert _only_complete_checkpoints(run_dir / "checkpoints") == ["last.ckpt", "step0000002.ckpt"]
    assert read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"] == 2


def _mount_tmpfs(path: Path, size_bytes: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    try:
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
                              capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return proc.returncode == 0


def test_a_real_small_file_system_fills_up_and_the_error_names_the_bytes(straight, tmp_path):
    """A tmpfs with room for the run's files and two checkpoints (where this machine lets us mount one)."""
    size = (straight / "checkpoints" / "last.ckpt").stat().st_size
    mnt = tmp_path / "small"
    if not _mount_tmpfs(mnt, int(size * 2.6) + 2_000_000):
        pytest.skip("cannot mount a tmpfs here (needs CAP_SYS_ADMIN); the injected ENOSPC test covers the logic")
    try:
        run_dir = mnt / "run"
        with pytest.raises(CheckpointWriteError) as err:
            run(_cfg(run_dir), None)
        msg = str(err.value)
        assert "no space left on the device" in msg and f"({size // 1000 // 1000}." not in "" and "bytes)" in msg, msg
        need = int(msg.split("MB (")[1].split(" bytes")[0])
        assert abs(need - size) < 0.05 * size, (need, size)  # the estimate is the checkpoint's size
        names = _only_complete_checkpoints(run_dir / "checkpoints")
        assert "last.ckpt" in names and read_checkpoint(run_dir / "checkpoints" / "last.ckpt")["global_step"] >= 2
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


# ---- a changed config on resume ------------------------------------------------------------------
def test_a_resumed_run_with_a_changed_config_is_refused_listing_each_key(straight, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(straight, run_dir)
    with pytest.raises(ConfigError) as err:
        run(_cfg(run_dir, "resume=auto", "trainer.max_steps=8", "optim.lr_action_head=0.5", "data.batch_size=4"), None)
    msg = str(err.value)
    assert "the config differs from the checkpoint's in keys a resume may not change" in msg, msg
    assert "data.batch_size: 2 in the checkpoint, 4 now" in msg and "optim.lr_action_head:" in msg and "0.5 now" in msg, msg
    assert "trainer.max_steps" not in msg  # a resume may change the step limit
    assert "resume.allow_changes=[data.batch_size,optim.lr_action_head]" in msg, msg
    assert not (run_dir / LOCK_NAME).exists()
    # named changes are accepted (and the step limit grows)
    result = run(_cfg(run_dir, "resume=auto", "trainer.max_steps=8", "optim.lr_action_head=0.5", "data.batch_size=4",
                      "resume.allow_changes=[data.batch_size,optim]"), None)
    steps = {p.name: read_checkpoint(p)["global_step"] for p in sorted((run_dir / "checkpoints").iterdir())}
    assert read_checkpoint(result["checkpoint"])["global_step"] == 8, (result["checkpoint"], steps)


def test_a_step_limit_that_moves_the_current_stage_is_refused(straight, tmp_path):
    """6 steps, two stages by fraction: step 6 is in stage 2; at 40 steps it would fall back into stage 1
    (at 8 it stays in stage 2, whose bounds move: accepted, as the first test here shows)."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(straight, run_dir)
    with pytest.raises(ConfigError, match=r"schedule: the stage at step 6 is .* in the checkpoint, .* now"):
        run(_cfg(run_dir, "resume=auto", "trainer.max_steps=40"), None)


def test_a_resumed_run_on_another_dataset_is_refused(tmp_path):
    from tests.data.test_lerobot_data import lerobot_overrides, write_dataset

    data = write_dataset(tmp_path / "ds", lengths=(6, 5, 7))
    args = ["scale=smoke", *TEST_SCALE[1:], *lerobot_overrides(data), "trainer.max_steps=2", "trainer.limit_val_batches=0"]
    run_dir = tmp_path / "run"
    run(compose_config([*args, f"run_dir={run_dir}"]), None)
    import shutil

    shutil.rmtree(data)
    write_dataset(data, lengths=(6, 5, 7), seed=1)  # re-recorded: same layout, other frames
    with pytest.raises(ConfigError, match=r"(?s)the training data differs from the checkpoint's.*data\.fingerprint: '[0-9a-f]+\*1' "
                                          r"in the checkpoint, '[0-9a-f]+\*1' now"):
        run(compose_config([*args, f"run_dir={run_dir}", "resume=auto", "trainer.max_steps=3"]), None)
    result = run(compose_config([*args, f"run_dir={run_dir}", "resume=auto", "trainer.max_steps=3",
                                 "resume.allow_changes=[data.fingerprint]"]), None)
    assert read_checkpoint(result["checkpoint"])["global_step"] == 3


# ---- one job per run folder ----------------------------------------------------------------------
def _lock(run_dir: Path, **holder) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / LOCK_NAME
    path.write_text(json.dumps({"host": socket.gethostname(), "started": time.time(), "token": "x",
                                "command": "python -m affordvla.fit ...", **holder}))
    return path


def test_a_second_fit_on_a_held_folder_is_refused_naming_the_holder(tmp_path):
    """The real thing: one fit trains; a second one on its folder exits 2 naming the first's pid."""
    run_dir = tmp_path / "run"
    common = [sys.executable, "-m", "affordvla.fit", *BASE, f"run_dir={run_dir}", "callbacks.checkpoint_every_n_steps=null"]
    first = subprocess.Popen([*common, "trainer.max_steps=100000"], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not (run_dir / LOCK_NAME).exists() and first.poll() is None:
            time.sleep(0.2)
        assert first.poll() is None, first.communicate()[1][-3000:]
        second = subprocess.run([*common, "trainer.max_steps=2"], cwd=ROOT, capture_output=True, text=True, timeout=240)
    finally:
        first.kill()
        first.wait()
    assert second.returncode == 2, second.stderr[-3000:]
    assert f"is in use by another training job: pid {first.pid} on host {socket.gethostname()}" in second.stderr
    assert "Traceback" not in second.stderr


def test_a_live_holder_refuses_and_a_dead_one_is_taken_over_with_a_warning(tmp_path, caplog):
    live = subprocess.Popen(["sleep", "60"])
    try:
        _lock(tmp_path / "a", pid=live.pid)
        with pytest.raises(RunLockedError, match=rf"pid {live.pid} on host {socket.gethostname()}.*delete .*{LOCK_NAME}"):
            run(_cfg(tmp_path / "a"), None)
    finally:
        live.kill()
        live.wait()
    dead = subprocess.Popen(["true"])
    dead.wait()
    _lock(tmp_path / "b", pid=dead.pid)
    with caplog.at_level(logging.WARNING, logger="affordvla"):
        result = run(_cfg(tmp_path / "b", "trainer.max_steps=2"), None)
    assert any(f"its holder (pid {dead.pid} on this host) is gone" in r.getMessage() for r in caplog.records)
    assert read_checkpoint(result["checkpoint"])["global_step"] == 2
    assert not (tmp_path / "b" / LOCK_NAME).exists()


def test_locks_of_other_hosts_and_of_a_requeued_slurm_job(tmp_path, monkeypatch):
    fresh = _lock(tmp_path / "c", pid=1, host="other-node")
    with pytest.raises(RunLockedError, match="host other-node"):
        with run_lock(tmp_path / "c"):
            pass
    old = time.time() - 3600
    os.utime(fresh, (old, old))  # its holder stopped touching it an hour ago
    with run_lock(tmp_path / "c") as path:
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert not fresh.exists()
    monkeypatch.setenv("SLURM_JOB_ID", "777")
    _lock(tmp_path / "d", pid=1, host="other-node", slurm_job_id="777")  # this job before its requeue
    with run_lock(tmp_path / "d") as path:
        assert json.loads(path.read_text())["slurm_job_id"] == "777"
    monkeypatch.setenv("LOCAL_RANK", "1")  # the other ranks of a job share rank 0's lock
    _lock(tmp_path / "e", pid=os.getpid())
    with run_lock(tmp_path / "e") as path:
        assert path is None


def test_checkpoints_written_before_resume_became_a_group_still_load():
    from affordvla.inference.checkpoint import stored_config

    cfg = stored_config({"name": "old", "resume": "auto"})
    assert cfg.resume.mode == "auto" and list(cfg.resume.allow_changes) == []


def test_a_second_signal_during_a_hung_step_stops_the_process_at_once(tmp_path):
    """The first SIGTERM asks for a checkpoint at the step's end; a step that never ends (a hung
    collective) would then ignore every later SIGTERM. The second one takes the default action."""
    script = tmp_path / "hung.py"
    script.write_text(
        "import os, signal, sys, time\n"
        "from affordvla.training.preemption import Preemption\n"
        "p = Preemption(None)\n"
        "p.on_train_start(None, None)\n"
        "os.kill(os.getpid(), signal.SIGTERM)\n"
        "assert p.signum == signal.SIGTERM\n"
        "print('noted', flush=True)\n"
        "while True:\n"
        "    time.sleep(0.05)\n")
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "noted", proc.stderr.read()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGTERM, err
    assert "checkpointing at the end of this training step" in err
    assert "SIGTERM received again before the step ended: stopping now" in err

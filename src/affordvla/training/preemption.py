"""Preemption: SIGUSR1 or SIGTERM during training -> a checkpoint at the current step, a clean exit.

Schedulers warn a job before they stop it: SLURM sends the signal ``--signal=SIGUSR1@120`` asks
for before the time limit (tools/cluster/slurm_train.sbatch), and SIGTERM on preemption, on
``scancel`` and when a node drains; Kubernetes and most others send SIGTERM, then SIGKILL after a
grace period. :class:`Preemption` replaces Lightning's handlers for both while training runs (its
SLURM handler saves from inside the signal handler, mid-step, and its SIGTERM handler issues a
collective from inside one). The handler only notes the signal. At the end of the current
optimizer step (after every other callback, EMA included, has run) the ranks agree on it (one
all-reduce of a flag per step when there are several), then:

1. ``<run_dir>/checkpoints/last.ckpt`` is written at that step, atomically as every checkpoint
   (skipped when the periodic checkpoint of that step was just written, e.g. when the signal came
   during that write); Lightning then logs the step's metrics (and runs a validation due at that
   step), the loggers are flushed, and the run stops before the next batch;
2. on SIGUSR1, rank 0 asks SLURM to requeue the job (``scontrol requeue $SLURM_JOB_ID``, when
   ``scontrol`` is on PATH and the job id is set). SIGTERM does not requeue: ``scancel`` sends it,
   and SLURM's own preemption requeues a job itself where it is configured to;
3. the process exits with status 128 + the signal number (:class:`TrainingPreempted`), without
   the end-of-run report or evaluation; the run lock is released.

``resume=auto`` (or ``ckpt_path=.../last.ckpt``) then continues with the losses an uninterrupted
run has (:mod:`affordvla.training.resume`).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Checkpoint

log = logging.getLogger("affordvla")

SIGNALS = (signal.SIGUSR1, signal.SIGTERM)
#: the signals that ask SLURM to requeue the job
REQUEUE_SIGNALS = (signal.SIGUSR1,)


class TrainingPreempted(SystemExit):
    """Training stopped on a signal after writing its checkpoint; exit status 128 + signal."""

    def __init__(self, signum: int, step: int, checkpoint: str | None, requeued: str | None) -> None:
        super().__init__(128 + int(signum))
        self.signum, self.step, self.checkpoint, self.requeued = int(signum), int(step), checkpoint, requeued

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    def message(self) -> str:
        where = f"checkpoint {self.checkpoint}" if self.checkpoint else "no checkpoint (checkpointing is off)"
        req = f"; {self.requeued}" if self.requeued else ""
        return (f"{self.signal_name} at training step {self.step}: wrote {where}{req}; exiting with status "
                f"{self.code}. Continue with resume=auto (or ckpt_path={self.checkpoint})")


def slurm_job_id() -> str | None:
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    if array and os.environ.get("SLURM_ARRAY_TASK_ID"):
        return f"{array}_{os.environ['SLURM_ARRAY_TASK_ID']}"
    return os.environ.get("SLURM_JOB_ID") or None


def request_requeue() -> str | None:
    """``scontrol requeue <job>`` when running under SLURM with scontrol on PATH; a line saying what happened."""
    job = slurm_job_id()
    scontrol = shutil.which("scontrol")
    if job is None or scontrol is None:
        return None if job is None else f"SLURM job {job}: scontrol not on PATH, not requeued"
    try:
        proc = subprocess.run([scontrol, "requeue", job], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"scontrol requeue {job} failed: {exc}"
    if proc.returncode != 0:
        return f"scontrol requeue {job} failed (exit {proc.returncode}): {(proc.stderr or proc.stdout).strip()[:300]}"
    return f"requeued SLURM job {job}"


class Preemption(Checkpoint):
    """See the module docstring. A :class:`Checkpoint` subclass, so Lightning runs its
    ``on_train_batch_end`` after every other callback's; it must come after the run's
    ``ModelCheckpoint`` in the callback list."""

    def __init__(self, dirpath: str | Path | None) -> None:
        self.dirpath = Path(dirpath) if dirpath is not None else None
        self.signum: int | None = None
        self._pending: TrainingPreempted | None = None
        self._previous: dict[int, Any] = {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    # ----------------------------------------------------------------- handlers
    def _note(self, signum: int, frame: Any) -> None:
        # async-signal-safe: no logging machinery inside a handler
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum = signum
            os.write(2, f"[affordvla] {name} received: checkpointing at the end of this training step (send it "
                        "again to stop at once, without a checkpoint)\n".encode())
            return
        # a second signal: the step did not end (a hung collective, a stuck loader); the default
        # action, at once, instead of a process that only SIGKILL stops
        os.write(2, f"[affordvla] {name} received again before the step ended: stopping now, without a "
                    "checkpoint\n".encode())
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Lightning registers its handlers just before training starts; ours replace them until teardown
        if threading.current_thread() is not threading.main_thread():
            log.warning("preemption: training runs outside the main thread; SIGUSR1/SIGTERM are not handled")
            return
        for sig in SIGNALS:
            self._previous[sig] = signal.getsignal(sig)
            signal.signal(sig, self._note)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if threading.current_thread() is threading.main_thread():
            for sig, handler in self._previous.items():
                signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._previous = {}

    # ----------------------------------------------------------------- the step boundary
    def _agreed_signal(self, trainer: L.Trainer) -> int:
        mine = self.signum or 0
        if trainer.world_size <= 1 or not torch.distributed.is_available() or not torch.distributed.is_initialized():
            return mine
        flag = torch.tensor([mine], dtype=torch.int64, device=trainer.strategy.root_device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        return int(flag.item())

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if trainer.fit_loop.epoch_loop._should_accumulate():  # a checkpoint only at an optimizer-step boundary
            return
        if self._pending is not None:
            return
        signum = self._agreed_signal(trainer)
        if not signum:
            return
        step = int(trainer.global_step)
        path: str | None = None
        if self.dirpath is not None:
            path = str(self.dirpath / "last.ckpt")
            cb = trainer.checkpoint_callback
            saved = getattr(cb, "_last_global_step_saved", None) == step and getattr(cb, "save_last", False)
            if not saved:
                trainer.save_checkpoint(path)
                if cb is not None:
                    cb._last_global_step_saved = step
        requeued = request_requeue() if signum in REQUEUE_SIGNALS and trainer.is_global_zero else None
        self._pending = TrainingPreempted(signum, step, path, requeued)
        # the exit waits for Lightning to log this step's metrics (after this hook) and to run the
        # validation due at this step, so the run's log has every step up to the checkpoint

    def _exit_if_pending(self, trainer: L.Trainer) -> None:
        exc, self._pending = self._pending, None
        if exc is None:
            return
        for lg in trainer.loggers:
            lg.save()
        if trainer.is_global_zero:
            print(f"[affordvla] {exc.message()}", file=sys.stderr, flush=True)
        raise exc

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        self._exit_if_pending(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._exit_if_pending(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._exit_if_pending(trainer)


__all__ = ["Preemption", "TrainingPreempted", "request_requeue", "slurm_job_id", "SIGNALS"]

"""One progress bar per training stage (with ETA), and the wall time of every phase.

``StageProgressBar`` replaces Lightning's per-epoch bar: a run with a two-stage schedule shows
"stage 1/2 mask warm-up" then "stage 2/2 joint", each with its own step count, rate, ETA and the
current losses; validation shows as a note on the bar instead of a bar of its own.
``PhaseTimer`` writes ``<run_dir>/phases.json`` (seconds per stage, validation time, total), which
the run report reads; other phases (record, sim evaluation) add their entries to the same file.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from lightning.pytorch.callbacks import Callback, ProgressBar

from affordvla.utils.io import atomic_write_text


def record_phase(run_dir: str | Path, phase: str, seconds: float, **extra: Any) -> None:
    """Add or replace one phase's wall time in ``<run_dir>/phases.json``."""
    path = Path(run_dir) / "phases.json"
    phases = json.loads(path.read_text()) if path.exists() else {}
    phases[phase] = {"seconds": round(float(seconds), 2), **extra}
    atomic_write_text(path, json.dumps(phases, indent=1))


def _stage_label(stage, n: int) -> str:
    return f"stage {stage.index + 1}/{n} {stage.name}"


class StageProgressBar(ProgressBar):
    def __init__(self, metrics: tuple[str, ...] = ("train/loss_act", "train/loss_aff")):
        super().__init__()
        self._enabled = True
        self.metrics = metrics
        self.bar = None
        self.stage = None

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def print(self, *args: Any, sep: str = " ", **kwargs: Any) -> None:
        from tqdm.auto import tqdm

        tqdm.write(sep.join(map(str, args)), file=sys.stderr)

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    def _open(self, trainer, pl_module) -> None:
        from tqdm.auto import tqdm

        stages = pl_module.schedule.stages
        self.stage = pl_module.schedule.stage_at(trainer.global_step)
        done = trainer.global_step - self.stage.start
        self.bar = tqdm(total=self.stage.length, initial=done, desc=_stage_label(self.stage, len(stages)),
                        unit="step", dynamic_ncols=True, file=sys.stderr, leave=True)

    def on_train_start(self, trainer, pl_module) -> None:
        if self._enabled and trainer.is_global_zero:
            self._open(trainer, pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.bar is None:
            return
        step = trainer.global_step
        self.bar.n = min(step - self.stage.start, self.stage.length)
        # reading a loss back is a device sync: only at the logging interval (Lightning syncs then anyway)
        if step % max(int(trainer.log_every_n_steps), 1) == 0 or step - self.stage.start <= 1:
            post = {}
            for key in self.metrics:
                v = trainer.callback_metrics.get(key)
                if v is not None:
                    post[key.split("/")[-1]] = f"{float(v):.3f}"
            self.bar.set_postfix(post, refresh=False)
        self.bar.refresh()
        if step >= self.stage.end and step < trainer.max_steps:
            self.bar.close()
            self._open(trainer, pl_module)

    def on_validation_start(self, trainer, pl_module) -> None:
        if self.bar is not None and not trainer.sanity_checking:
            self.bar.set_description_str(_stage_label(self.stage, len(pl_module.schedule.stages)) + " (validating)")

    def on_validation_end(self, trainer, pl_module) -> None:
        if self.bar is not None and not trainer.sanity_checking:
            self.bar.set_description_str(_stage_label(self.stage, len(pl_module.schedule.stages)))

    def on_train_end(self, trainer, pl_module) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def teardown(self, trainer, pl_module, stage: str) -> None:
        self.on_train_end(trainer, pl_module)


class PhaseTimer(Callback):
    """Wall time of each schedule stage (validation inside a stage counted separately)."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.t_stage = None
        self.stage = None
        self.t_val = 0.0
        self._val_start = None
        self.t_fit = None

    def _close_stage(self, trainer) -> None:
        if self.stage is None or not trainer.is_global_zero:
            return
        seconds = time.perf_counter() - self.t_stage
        record_phase(self.run_dir, f"stage{self.stage.index + 1}", seconds, name=self.stage.name,
                     steps=[self.stage.start, min(trainer.global_step, self.stage.end)],
                     validation_seconds=round(self.t_val, 2))

    def on_train_start(self, trainer, pl_module) -> None:
        self.t_fit = time.perf_counter()
        self.stage = pl_module.schedule.stage_at(trainer.global_step)
        self.t_stage, self.t_val = time.perf_counter(), 0.0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.stage is not None and trainer.global_step >= self.stage.end and trainer.global_step < trainer.max_steps:
            self._close_stage(trainer)
            self.stage = pl_module.schedule.stage_at(trainer.global_step)
            self.t_stage, self.t_val = time.perf_counter(), 0.0

    def on_validation_start(self, trainer, pl_module) -> None:
        self._val_start = time.perf_counter()

    def on_validation_end(self, trainer, pl_module) -> None:
        if self._val_start is not None:
            self.t_val += time.perf_counter() - self._val_start
            self._val_start = None

    def on_train_end(self, trainer, pl_module) -> None:
        self._close_stage(trainer)
        self.stage = None
        if trainer.is_global_zero and self.t_fit is not None:
            record_phase(self.run_dir, "train", time.perf_counter() - self.t_fit, steps=trainer.global_step)

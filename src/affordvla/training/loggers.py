"""Loggers that continue a resumed run instead of starting it over."""

from __future__ import annotations

import csv
from io import StringIO
from pathlib import Path

from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter
from lightning.pytorch.loggers.logger import rank_zero_experiment

from affordvla.utils.io import atomic_write_text


class _ContinuingWriter(ExperimentWriter):
    """Keeps the rows of an existing ``metrics.csv`` logged before the resumed checkpoint and appends.

    A checkpoint at global step ``s`` is saved after the batches that log steps ``0 .. s-1``; rows
    with step ``>= s`` were logged after it (by a run that went on, then died) and the resumed run
    logs them again, so they go, except ``sim_eval/*`` rows at ``s`` itself: the evaluation of that
    very checkpoint, which the resumed run does not repeat. Each step's rows then appear once."""

    def __init__(self, log_dir: str, keep_until_step: int) -> None:
        self.keep_until_step = int(keep_until_step)
        super().__init__(log_dir)

    def _keep(self, row: dict) -> bool:
        if not row.get("step"):
            return True
        step = int(float(row["step"]))
        if step < self.keep_until_step:
            return True
        logged = [k for k, v in row.items() if v not in ("", None) and k not in ("step", "epoch")]
        return step == self.keep_until_step and bool(logged) and all(k.startswith("sim_eval/") for k in logged)

    def _check_log_dir_exists(self) -> None:
        path = Path(self.metrics_file_path)
        if not path.is_file():
            return
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            keys = list(reader.fieldnames or [])
            rows = [r for r in reader if self._keep(r)]
        text = StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(path, text.getvalue(), fsync=False)
        self.metrics_keys = sorted(keys)
        if keys != self.metrics_keys:  # our writer keeps the header sorted; match it for later appends
            self._rewrite_with_new_header(self.metrics_keys)


class ResumableCSVLogger(CSVLogger):
    """``CSVLogger`` that, when ``resume_step`` is set, continues ``metrics.csv`` (Lightning's own
    deletes the earlier rows)."""

    def __init__(self, *args, resume_step: int | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._resume_step = resume_step

    @property
    @rank_zero_experiment
    def experiment(self):
        if self._experiment is not None:
            return self._experiment
        if self._resume_step is None:
            return super().experiment
        self._fs.makedirs(self.root_dir, exist_ok=True)
        self._experiment = _ContinuingWriter(self.log_dir, self._resume_step)
        return self._experiment


__all__ = ["ResumableCSVLogger"]

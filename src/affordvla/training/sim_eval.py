"""Closed-loop sim evaluation of checkpoints while training runs.

Every ``every_n_steps`` optimizer steps (and, with ``at_end``, once more when training ends) the
:class:`SimEvalCallback` writes a checkpoint file with ``trainer.save_checkpoint`` (a collective
call, so every DDP rank makes it) to ``<run_dir>/checkpoints/sim_eval/step_<N>.ckpt`` and global
rank 0 starts the evaluator on that file as a background process::

    <command...> checkpoint=<ckpt> sim=<sim> trials=<n> workers=<w> out=<run_dir>/sim_eval/step_<N> seed=<s> <overrides...>

(``step_<N>``, not ``step=<N>``: Hydra's override grammar rejects a ``=`` inside a value.)
``command`` defaults to ``python -m affordvla.evaluate``; its stdout and stderr go to
``<out>/eval.log`` (the folder is emptied first). Training goes on. Finished evaluations are collected (a cheap ``poll()`` at
most once a second from ``on_train_batch_end``, and at the end of fit): a valid ``results.json``
becomes ``sim_eval/{success_rate,success_ci95_low,success_ci95_high,episodes}`` and
``sim_eval/<task>/success_rate`` (task names made metric-safe: ``pick up the red cube`` ->
``pick_up_the_red_cube``), logged to every logger at the checkpoint's global step, and one line of
``<run_dir>/sim_eval/results.jsonl``. An evaluator that exits non-zero, writes no or an
invalid ``results.json`` (also: one for another step, or with no finished episode) or runs past
``timeout_s`` is reported - a warning with the tail of its log and a ``failed``/``timeout`` line
in ``results.jsonl`` - and never logged as a number.

At most ``max_concurrent`` evaluations run at once; one that comes due while the slots are full
is *queued* (its checkpoint is kept) and started when a slot frees. At the end of fit every
running and queued evaluation is waited for (each up to its ``timeout_s``), so the last result is
logged. When training dies with an exception, running evaluations are still waited for (unless
it was Ctrl-C / SIGTERM, which kill them at once) and queued ones are recorded as ``skipped``.

Each evaluator runs in its own session (process group) under a tiny guard process
(:func:`affordvla.utils.proc.guard`) that kills the whole group if the training process
disappears (even by SIGKILL). Timeouts, teardown and the interpreter's exit kill the whole group
(SIGTERM, then SIGKILL), so sim workers the evaluator started do not outlive it.

``state_dict`` records the steps already evaluated and those still pending; a run resumed from a
checkpoint does not evaluate a step twice, and re-queues pending ones whose checkpoint file still
exists (unless ``results.jsonl`` of the earlier run already has their outcome).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import lightning as L
import torch

from affordvla.config.options import typed_section
from affordvla.config.schema import SimEvalConfig
from affordvla.utils.proc import forget_at_exit, guarded_argv, kill_at_exit, kill_process_group, open_log, spawn, tail

log = logging.getLogger("affordvla.sim_eval")

#: evaluator arguments the callback sets itself (``overrides`` may not repeat them)
RESERVED_KEYS = ("checkpoint", "sim", "trials", "workers", "out", "seed")
#: a record's statuses in results.jsonl; the first three are final (the step counts as evaluated),
#: ``aborted`` (killed when training stopped) and ``skipped`` (never started) are not: a resumed run
#: evaluates those steps again if their checkpoint still exists
STATUSES = ("ok", "failed", "timeout", "aborted", "skipped")
FINAL_STATUSES = ("ok", "failed", "timeout")
POLL_INTERVAL_S = 1.0
LOG_TAIL_LINES = 20
LOG_TAIL_BYTES = 16384


class SimEvalWarning(UserWarning):
    """A sim evaluation that failed, timed out, was skipped or aborted."""


def default_command() -> list[str]:
    return [sys.executable, "-m", "affordvla.evaluate"]


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{key}={value!r} is not a finite number")
    return float(value)


def _rate(value: Any, key: str) -> float:
    v = _number(value, key)
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"{key}={v} does not lie in [0, 1]")
    return v


def parse_results(path: Path, expected_step: int) -> dict[str, Any]:
    """Check an evaluator's ``results.json``; returns it. ``ValueError`` names what is wrong."""
    try:
        res = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ValueError(f"the evaluator wrote no {path}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(res, dict):
        raise ValueError(f"{path} holds a {type(res).__name__}, not an object")
    for key in ("global_step", "success_rate", "success_ci95", "episodes"):
        if key not in res:
            raise ValueError(f"{path} has no {key!r}")
    if res["global_step"] != expected_step:
        raise ValueError(f"{path} is for global_step={res['global_step']!r}, not the evaluated checkpoint's step {expected_step}")
    episodes = res["episodes"]
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 0:
        raise ValueError(f"episodes={episodes!r} is not a count")
    if episodes == 0:
        raise ValueError("no episode finished (episodes=0): there is no success rate to report")
    _rate(res["success_rate"], "success_rate")
    ci = res["success_ci95"]
    if not isinstance(ci, (list, tuple)) or len(ci) != 2:
        raise ValueError(f"success_ci95={ci!r} is not [low, high]")
    lo, hi = _rate(ci[0], "success_ci95[0]"), _rate(ci[1], "success_ci95[1]")
    if lo > hi:
        raise ValueError(f"success_ci95={list(ci)} has low > high")
    per_task = res.get("per_task") or {}
    if not isinstance(per_task, dict):
        raise ValueError(f"per_task={per_task!r} is not an object")
    for task, t in per_task.items():
        if not isinstance(t, dict) or "success_rate" not in t:
            raise ValueError(f"per_task[{task!r}] has no success_rate")
        _rate(t["success_rate"], f"per_task[{task!r}].success_rate")
    return res


def metric_name(task: str) -> str:
    """A task name (the evaluator's per-task keys are instructions) as one metric-path component."""
    return re.sub(r"[^\w.\-]+", "_", str(task)).strip("_") or "task"


def result_metrics(res: dict[str, Any]) -> dict[str, float]:
    """The ``sim_eval/*`` metrics of a checked ``results.json``; per task ``sim_eval/<task>/success_rate``."""
    metrics = {
        "sim_eval/success_rate": float(res["success_rate"]),
        "sim_eval/success_ci95_low": float(res["success_ci95"][0]),
        "sim_eval/success_ci95_high": float(res["success_ci95"][1]),
        "sim_eval/episodes": float(res["episodes"]),
    }
    for task, t in sorted((res.get("per_task") or {}).items()):
        metrics[f"sim_eval/{metric_name(task)}/success_rate"] = float(t["success_rate"])
    return metrics


@dataclass
class _Eval:
    step: int
    checkpoint: Path
    out: Path
    queued_at: float = field(default_factory=time.monotonic)
    started_at: float | None = None  # monotonic
    started_unix: float | None = None
    proc: subprocess.Popen | None = None

    @property
    def log_path(self) -> Path:
        return self.out / "eval.log"


class SimEvalCallback(L.Callback):
    """Evaluates checkpoints in simulation in background processes; see the module docstring."""

    def __init__(self, cfg: SimEvalConfig | Any | None = None, run_dir: str | Path | None = None, *,
                 kill_grace_s: float = 5.0, poll_interval_s: float = POLL_INTERVAL_S) -> None:
        """``cfg``: the ``callbacks.sim_eval`` section (a :class:`~affordvla.config.schema.SimEvalConfig`
        or its composed DictConfig; None: the defaults). ``kill_grace_s`` and ``poll_interval_s``
        are the supervisor's timings (tests shorten them)."""
        # the callback's settings: read from self.config, never copied onto the callback
        self.config = cfg = typed_section(SimEvalConfig, SimEvalConfig() if cfg is None else cfg)
        if cfg.every_n_steps < 1 or cfg.trials < 1 or cfg.workers < 1 or cfg.max_concurrent < 1 or cfg.timeout_s <= 0:
            raise ValueError("every_n_steps, trials, workers, max_concurrent must be >= 1 and timeout_s > 0")
        self.run_dir = Path(run_dir) if run_dir is not None else None
        #: the evaluator's command line (cfg.command, or python -m affordvla.evaluate)
        self.command = list(cfg.command) if cfg.command else default_command()
        self.kill_grace_s = float(kill_grace_s)
        self.poll_interval_s = float(poll_interval_s)
        self._evaluated: dict[int, str] = {}  # step -> final status
        self._queue: list[_Eval] = []
        self._running: list[_Eval] = []
        self._saved_steps: set[int] = set()  # checkpoints written in this run
        self._loaded_steps: set[int] = set()  # evaluated or pending per the resumed state (same on every rank)
        self._resumed: dict[str, Any] | None = None
        self._last_poll = 0.0
        self._warned_behind = False
        self._latest_logged_step = -1  # concurrent evaluations finish in any order
        self._disabled_reason: str | None = None

    # ----------------------------------------------------------------- paths
    @property
    def records_path(self) -> Path:
        assert self.run_dir is not None
        return self.run_dir / "sim_eval" / "results.jsonl"

    def checkpoint_path(self, step: int) -> Path:
        assert self.run_dir is not None
        return self.run_dir / "checkpoints" / "sim_eval" / f"step_{step}.ckpt"

    def out_dir(self, step: int) -> Path:
        assert self.run_dir is not None
        return self.run_dir / "sim_eval" / f"step_{step}"

    def eval_command(self, ev: _Eval) -> list[str]:
        return [
            *self.command,
            f"checkpoint={ev.checkpoint}",
            f"sim={self.config.sim}",
            f"trials={self.config.trials}",
            f"workers={self.config.workers}",
            f"out={ev.out}",
            f"seed={self.config.seed}",
            *self.config.overrides,
        ]

    @property
    def evaluated(self) -> dict[int, str]:
        """step -> final status of every evaluation this run (or the run it resumed) finished."""
        return dict(self._evaluated)

    @property
    def pending_steps(self) -> list[int]:
        return sorted(ev.step for ev in self._running + self._queue)

    # ----------------------------------------------------------------- hooks
    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self.run_dir is None:
            self.run_dir = Path(trainer.default_root_dir)
        self.run_dir = self.run_dir.resolve()
        if trainer.fast_dev_run:
            self._disabled_reason = "fast_dev_run"
            log.info("sim eval: off under fast_dev_run")

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._disabled_reason or not trainer.is_global_zero or self._resumed is None:
            return
        resumed, self._resumed = self._resumed, None
        known = self._read_records(resumed.get("records"))
        for p in resumed.get("pending", []):
            step = int(p["step"])
            if step in self._evaluated:
                continue
            if step in known:
                self._evaluated[step] = known[step]
                continue
            ev = _Eval(step, Path(p["checkpoint"]), self.out_dir(step))
            if ev.checkpoint.is_file():
                log.info("sim eval: resuming the pending evaluation of step %d (%s)", step, ev.checkpoint)
                self._queue.append(ev)
            else:
                self._finish(trainer, ev, "skipped", f"pending before the resume, but its checkpoint {ev.checkpoint} is gone")
        self._poll(trainer, force=True)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self._disabled_reason:
            return
        step = trainer.global_step
        if step > 0 and step % self.config.every_n_steps == 0:
            self._save_and_submit(trainer, step)
        if trainer.is_global_zero:
            self._poll(trainer)

    def on_validation_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                                batch_idx: int, dataloader_idx: int = 0) -> None:
        if not self._disabled_reason and trainer.is_global_zero and not trainer.sanity_checking:
            self._poll(trainer)  # long validations: timeouts still apply

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self._disabled_reason or not self.config.at_end:
            return
        step = trainer.global_step
        if step > 0:
            self._save_and_submit(trainer, step)

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero and (self._running or self._queue):
            log.info("sim eval: waiting for %d evaluation(s) (steps %s; each up to timeout_s=%g)",
                     len(self._running) + len(self._queue), self.pending_steps, self.config.timeout_s)
            self._drain(trainer, launch_queued=True)
        self._abort_all(trainer, "left running at the end of fit")

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if not trainer.is_global_zero:
            return
        why = f"training stopped with {type(exception).__name__}"
        for ev in list(self._queue):
            self._queue.remove(ev)
            self._finish(trainer, ev, "skipped", f"{why} before it started; the checkpoint is kept: {ev.checkpoint}")
        if isinstance(exception, (KeyboardInterrupt, SystemExit)):  # Ctrl-C, SIGTERM: stop now
            self._abort_all(trainer, why)
        else:
            if self._running:
                log.info("sim eval: %s; waiting for %d running evaluation(s)", why, len(self._running))
            self._drain(trainer, launch_queued=False)
            self._abort_all(trainer, why)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._abort_all(trainer, "the trainer tore down")

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        pending = [{"step": ev.step, "checkpoint": str(ev.checkpoint), "out": str(ev.out)}
                   for ev in sorted(self._running + self._queue, key=lambda e: e.step)]
        if self._resumed:  # loaded but not yet re-queued
            pending += [p for p in self._resumed.get("pending", []) if int(p["step"]) not in {q["step"] for q in pending}]
        return {
            "version": 1,
            "evaluated": [{"step": s, "status": st} for s, st in sorted(self._evaluated.items())],
            "pending": pending,
            "records": str(self.records_path) if self.run_dir is not None else None,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        for item in state_dict.get("evaluated", []):
            self._evaluated[int(item["step"])] = str(item["status"])
        self._resumed = {"pending": list(state_dict.get("pending", [])), "records": state_dict.get("records")}
        self._loaded_steps = set(self._evaluated) | {int(p["step"]) for p in self._resumed["pending"]}

    # ----------------------------------------------------------------- internals
    def _save_and_submit(self, trainer: L.Trainer, step: int) -> None:
        # decided from state every rank shares (rank 0's results never enter it): the save is collective
        if step in self._saved_steps or step in self._loaded_steps:
            return
        self._saved_steps.add(step)
        path = self.checkpoint_path(step)
        trainer.save_checkpoint(str(path), weights_only=self.config.weights_only)  # every rank: collective
        if not trainer.is_global_zero:
            return
        ev = _Eval(step, path, self.out_dir(step))
        self._queue.append(ev)
        if len(self._running) >= self.config.max_concurrent:
            log.info("sim eval: step %d queued behind running evaluation(s) of step(s) %s (max_concurrent=%d)",
                     step, [e.step for e in self._running], self.config.max_concurrent)
            if len(self._queue) >= 2 and not self._warned_behind:
                self._warned_behind = True
                warnings.warn(
                    f"sim eval is falling behind training: {len(self._queue)} checkpoints wait for a free slot "
                    f"(steps {[e.step for e in self._queue]}); they are kept and evaluated in order, also after "
                    "the last step. Raise callbacks.sim_eval.every_n_steps or max_concurrent, or lower trials.",
                    SimEvalWarning, stacklevel=2,
                )
        self._poll(trainer, force=True)

    def _launch(self, trainer: L.Trainer, ev: _Eval) -> None:
        if ev.out.exists():  # an earlier attempt (a resumed or re-run training): its episodes may be another model's
            shutil.rmtree(ev.out)
        ev.out.mkdir(parents=True)
        cmd = self.eval_command(ev)
        env = {**os.environ, **self.config.env}
        with open_log(ev.log_path, f"# affordvla sim eval of step {ev.step}: {' '.join(cmd)}") as logf:
            try:  # the guard leads the evaluator's process group: see the module docstring
                ev.proc = spawn(guarded_argv(cmd, os.getpid(), self.kill_grace_s), logf, env=env, stdin=subprocess.DEVNULL)
            except OSError as exc:
                self._finish(trainer, ev, "failed", f"could not start the evaluator: {exc}")
                return
        ev.started_at, ev.started_unix = time.monotonic(), time.time()
        kill_at_exit(ev.proc, 1.0)  # leaving the interpreter, however it happens, kills it
        self._running.append(ev)
        log.info("sim eval: step %d started (pid %d), log %s", ev.step, ev.proc.pid, ev.log_path)

    def _poll(self, trainer: L.Trainer, force: bool = False, launch: bool = True) -> None:
        now = time.monotonic()
        if not force and now - self._last_poll < self.poll_interval_s:
            return
        self._last_poll = now
        for ev in list(self._running):
            assert ev.proc is not None and ev.started_at is not None
            rc = ev.proc.poll()
            if rc is None:
                if now - ev.started_at > self.config.timeout_s:
                    self._stop(ev)
                    self._finish(trainer, ev, "timeout", f"ran past timeout_s={self.config.timeout_s:g}; killed with its process group")
                continue
            self._stop(ev)  # reaped: kill anything it left behind in its group
            if rc != 0:
                self._finish(trainer, ev, "failed", f"the evaluator exited with code {rc}", returncode=rc)
                continue
            try:
                res = parse_results(ev.out / "results.json", ev.step)
            except ValueError as exc:
                self._finish(trainer, ev, "failed", f"exited 0 but {exc}", returncode=rc)
                continue
            self._finish(trainer, ev, "ok", None, returncode=rc, results=res)
        while launch and self._queue and len(self._running) < self.config.max_concurrent:
            self._launch(trainer, self._queue.pop(0))

    def _drain(self, trainer: L.Trainer, launch_queued: bool) -> None:
        while self._running or (launch_queued and self._queue):
            self._poll(trainer, force=True, launch=launch_queued)
            if self._running:
                time.sleep(0.1)

    def _stop(self, ev: _Eval) -> None:
        if ev.proc is None:
            return
        kill_process_group(ev.proc, self.kill_grace_s)
        forget_at_exit(ev.proc)
        if ev in self._running:
            self._running.remove(ev)

    def _abort_all(self, trainer: L.Trainer, why: str) -> None:
        for ev in list(self._running):
            self._stop(ev)
            self._finish(trainer, ev, "aborted", f"{why}; killed with its process group")
        for ev in list(self._queue):
            self._queue.remove(ev)
            self._finish(trainer, ev, "skipped", f"{why} before it started; the checkpoint is kept: {ev.checkpoint}")

    def _read_records(self, path: str | None) -> dict[int, str]:
        out: dict[int, str] = {}
        if not path or not Path(path).is_file():
            return out
        for line in Path(path).read_text(errors="replace").splitlines():
            try:
                rec = json.loads(line)
                if rec.get("status") in FINAL_STATUSES:
                    out[int(rec["step"])] = str(rec["status"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
                continue
        return out

    def _finish(self, trainer: L.Trainer, ev: _Eval, status: str, reason: str | None, returncode: int | None = None,
                results: dict[str, Any] | None = None) -> None:
        now = time.monotonic()
        record: dict[str, Any] = {
            "step": ev.step,
            "status": status,
            "checkpoint": str(ev.checkpoint),
            "out": str(ev.out),
            "log": str(ev.log_path),
            "returncode": returncode,
            "queued_s": round((ev.started_at or now) - ev.queued_at, 3),
            "wall_s": round(now - ev.started_at, 3) if ev.started_at is not None else None,
            "started_unix": ev.started_unix,
            "finished_unix": time.time(),
        }
        if status == "ok":
            assert results is not None
            metrics = result_metrics(results)
            record.update(
                success_rate=results["success_rate"], success_ci95=list(results["success_ci95"]),
                episodes=results["episodes"], successes=results.get("successes"),
                per_task={k: v.get("success_rate") for k, v in (results.get("per_task") or {}).items()},
                lost_episodes=len(results.get("lost_episodes") or []),
                worker_failures=len(results.get("worker_failures") or []),
            )
            self._log_metrics(trainer, metrics, ev.step)
            log.info("sim eval: step %d success rate %.3f [%.3f, %.3f] over %d episodes", ev.step,
                     metrics["sim_eval/success_rate"], metrics["sim_eval/success_ci95_low"],
                     metrics["sim_eval/success_ci95_high"], results["episodes"])
        else:
            record["reason"] = reason
            log_tail = (tail(ev.log_path, LOG_TAIL_LINES, max_bytes=LOG_TAIL_BYTES, unreadable="<log unreadable: {exc}>")
                        if ev.started_at is not None else "")
            record["log_tail"] = log_tail
            warnings.warn(
                f"sim eval of step {ev.step} {status}: {reason}. No result is logged for it. "
                f"Log: {ev.log_path}" + (f"\n--- last lines of the log ---\n{log_tail}" if log_tail else ""),
                SimEvalWarning, stacklevel=2,
            )
        if status in FINAL_STATUSES:
            self._evaluated[ev.step] = status
        self._append_record(record)

    def _append_record(self, record: dict[str, Any]) -> None:
        self.records_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.records_path, "a") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")
            fh.flush()

    def _log_metrics(self, trainer: L.Trainer, metrics: dict[str, float], step: int) -> None:
        for logger in trainer.loggers:
            try:
                logger.log_metrics(metrics, step=step)
                logger.save()
            except Exception as exc:  # a logger's failure must not end training
                warnings.warn(f"sim eval: {type(logger).__name__} could not log step {step}: {exc}", SimEvalWarning, stacklevel=2)
        if step < self._latest_logged_step:  # an older step finished after a newer one: keep the newer
            return
        self._latest_logged_step = step
        try:
            for k, v in metrics.items():  # the newest step's result, e.g. for fit's metrics.json
                trainer.callback_metrics[k] = torch.tensor(v)
        except Exception:  # noqa: BLE001 - best effort only
            pass


__all__ = ["SimEvalCallback", "SimEvalWarning", "parse_results", "result_metrics", "guarded_argv", "kill_process_group", "RESERVED_KEYS"]

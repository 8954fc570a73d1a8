"""``python -m affordvla.ablate table=NAME [preset=tiny] [seeds=[0]] [launch=missing|never|all] [key=value ...]``

Trains, evaluates and tabulates one of the paper's ablation tables (``pooling``,
``training_strategy``, ``integration``, ``main_ablation``; rows in :data:`affordvla.reporting.tables.ABLATIONS`).
For each row x seed the run folder is ``<runs_dir>/<table>/<experiment>/seed<k>``:

1. a run that finished (``metrics.json`` and ``checkpoints/last.ckpt``) with the config the job
   composes to now is collected (a run trained with another one, e.g. before a recipe changed,
   counts as unfinished: :meth:`Job.config_changes`); otherwise, as ``launch`` allows (``missing``: unfinished runs; ``all``: every run, the old
   folder removed first; ``never``: none), it is trained in a subprocess (an unfinished run with a
   ``checkpoints/last.ckpt`` and the same config is resumed from it with ``resume=auto``, its old
   log kept as ``ablate_fit.<time>.log``)::

       python -m affordvla.fit experiment=<experiment> seed=<k> run_dir=<dir> scale=<preset's scale> <preset overrides> <overrides>

   (log: ``<dir>/ablate_fit.log``; outcome: ``<dir>/ablate.json``);
2. unless the preset has no sim (``sim: null``), its final checkpoint's sim result is taken from the
   training callback (``<dir>/sim_eval/results.jsonl``, when it evaluated the same sim and number
   of episodes), else from an earlier ablate evaluation, else ``python -m affordvla.evaluate`` runs
   (``evaluate=missing``; ``all`` re-evaluates, ``never`` does not);
3. the table is written to ``<runs_dir>/<table>/table.md`` and ``table.tex`` (atomic writes),
   with ``results.json`` (every row x seed), and printed: the paper's design properties and LIBERO
   number, our success rate pooled over seeds (successes and episodes summed) with its 95% Wilson
   interval and n, held-out mask IoU and action MSE from ``metrics.json``, and a status. Rows that
   failed to train or evaluate are marked with the reason, not dropped.

Presets (``preset=NAME`` for ``configs/ablate/NAME.yaml``, or a path to a YAML file) are typed
(:class:`PresetConfig`): the scale every row runs at (``scale=NAME``, configs/scale/; a row file
holds only its axes), a few extra overrides for every row or for one row, the sim, its trials and
workers. ``tiny``: minutes-scale CPU runs on the built-in ``pick_cube`` sim (scale=tiny); ``cpu``:
the demo's settings (scale=cpu, ``make reproduce-cpu``); ``paper``: the paper's settings
(scale=paper: LIBERO data, Qwen3-VL-4B, 144K steps on GPU).

Every key is checked before any work (unknown keys and bad values exit 2 naming the key and the
valid options), and so is the composed config of every run about to be launched. Other keys:
``runs_dir``, ``trials``/``workers`` (override the preset's), ``rows=[...]`` (a subset, by row key
or experiment), ``overrides=[...]`` (extra fit overrides), ``dry_run=true`` (print the plan and
commands only), ``verbose=true`` (stream the subprocesses' output), ``parallel=N`` (train N runs
at once, each with ``cores // N`` torch threads: ``OMP_NUM_THREADS``/``MKL_NUM_THREADS`` in its
environment unless already set; the tiny model's small matmuls do not use 2 threads well, so on 2
cores two 1-thread runs train ~1.6x the steps/s of one 2-thread run; runs that record the same
dataset take turns, the first one records it and the others reuse it). Exit status: 0 every run
trained (and evaluated), 1 some failed, 2 invalid arguments or configs.
"""
from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from omegaconf import OmegaConf

from affordvla import cli
from affordvla.errors import ConfigError
from affordvla.reporting.figures import ablation_figure
from affordvla.reporting.tables import ABLATIONS, SeedResult, ablation_table
from affordvla.training.resume_check import changed_values, covered, short_repr
from affordvla.utils.io import atomic_write_text
from affordvla.utils.proc import run_logged, run_parallel, tail

LAUNCH = ("missing", "never", "all")
#: held while a config is composed: Hydra's global state allows one composition at a time
_COMPOSE_LOCK = threading.Lock()
EVALUATE = ("missing", "never", "all")
#: lines of a failed run's log printed (without verbose=true)
LOG_TAIL_LINES = 15
#: evaluation through the training callback: only the final checkpoint (at_end)
_NEVER_STEPS = 1_000_000_000


@dataclass
class PresetConfig:
    """A typed ablation preset (``configs/ablate/<name>.yaml``)."""

    description: str = ""
    #: the scale every row runs at (configs/scale/<scale>.yaml); null: each row's own (the paper's)
    scale: Optional[str] = None
    #: extra fit overrides for every row, after ``experiment=<row> seed=<k> run_dir=<dir> scale=<scale>``
    fit: List[str] = field(default_factory=list)
    #: extra overrides for one row, by experiment name
    rows: Dict[str, List[str]] = field(default_factory=dict)
    #: sim preset (configs/sim/<sim>.yaml) the final checkpoints are evaluated in; null: no sim
    sim: Optional[str] = None
    trials: int = 20
    workers: int = 2
    eval_seed: int = 1_000_000
    #: extra ``key=value`` arguments of ``python -m affordvla.evaluate``
    eval_overrides: List[str] = field(default_factory=list)
    #: evaluate with the training callback at the end of fit (its result is reused) instead of after it
    eval_in_fit: bool = False
    fit_timeout_s: Optional[float] = None
    eval_timeout_s: Optional[float] = None


@dataclass
class AblateConfig:
    table: str = cli.option(help="the ablation table to run (affordvla.reporting.tables.ABLATIONS)", choices=lambda: list(ABLATIONS))
    preset: str = cli.option("tiny", "configs/ablate/<preset>.yaml (tiny, cpu, paper) or a path to a preset YAML file")
    seeds: List[int] = cli.option(help="training seeds per row, e.g. [0,1,2]", default_factory=lambda: [0])
    launch: str = cli.option("missing", "which runs to train: missing (unfinished), never, all (retrain)", choices=LAUNCH)
    evaluate: str = cli.option("missing", "which final checkpoints to evaluate in the sim", choices=EVALUATE)
    runs_dir: str = cli.option("runs/ablate", "run folders go to <runs_dir>/<table>/<experiment>/seed<k>")
    trials: Optional[int] = cli.option(None, "sim episodes per seed (null: the preset's)")
    workers: Optional[int] = cli.option(None, "sim workers (null: the preset's)")
    rows: Optional[List[str]] = cli.option(None, "a subset of the table's rows, by row key or experiment (null: all)")
    overrides: List[str] = cli.option(help="extra fit overrides for every run, after the preset's (also: every argument after --)",
                                      default_factory=list)
    dry_run: bool = cli.option(False, "print the plan and the commands only")
    verbose: bool = cli.option(False, "stream the subprocesses' output")
    parallel: int = cli.option(1, "runs trained at once, each with cores // parallel torch threads "
                                  "(OMP_NUM_THREADS/MKL_NUM_THREADS, unless set); 1: one after the other")


#: the thread-count variables a parallel run's environment sets (unless the caller's environment has them)
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


def thread_env(parallel: int, cpus: int | None = None) -> dict[str, str]:
    """The variables each of ``parallel`` concurrent runs gets: ``cpus // parallel`` threads (at least 1),
    except those the caller set itself. Empty for ``parallel=1`` (the runs inherit the environment)."""
    if parallel <= 1:
        return {}
    n = max(1, (cpus or os.cpu_count() or 1) // parallel)
    return {k: str(n) for k in THREAD_VARS if k not in os.environ}


# ============================================================================ config
def preset_dir() -> Path:
    # lazy: config.store imports Hydra (+80 ms); spread imports this module and `spread --help` (0.23 s) answers without it
    from affordvla.config.store import config_dir

    return config_dir() / "ablate"


def presets() -> dict[str, Path]:
    return {p.stem: p for p in sorted(preset_dir().glob("*.yaml"))}


def load_preset(name: str) -> PresetConfig:
    """A preset by name (configs/ablate/<name>.yaml) or path; typed, checked."""
    path = Path(name)
    if not (name.endswith((".yaml", ".yml")) or path.is_file()):
        known = presets()
        if name not in known:
            raise ConfigError(f"preset={name!r} is not a preset; valid: {', '.join(known) or '(none)'} "
                              f"(configs/ablate/), or a path to a preset YAML file")
        path = known[name]
    if not path.is_file():
        raise ConfigError(f"preset={name!r}: no such file")
    try:
        preset: PresetConfig = cli.parse_config(PresetConfig, [], bases=[OmegaConf.load(path)])
    except ConfigError as exc:
        raise ConfigError(f"preset {path}: {exc}") from None
    _check_preset(preset, path)
    return preset


def _check_preset(p: PresetConfig, path: Path) -> None:
    # lazy: config.store imports Hydra (+80 ms); spread imports this module and `spread --help` (0.23 s) answers without it
    from affordvla.config.store import config_dir, experiment_files

    where = f"preset {path}"
    if p.sim is not None:
        sims = sorted(x.stem for x in (config_dir() / "sim").glob("*.yaml"))
        if p.sim not in sims:
            raise ConfigError(f"{where}: sim={p.sim!r} is not a sim preset; valid: {', '.join(sims)} (or null: no sim)")
    if p.trials < 1:
        raise ConfigError(f"{where}: trials={p.trials} must be >= 1")
    if p.workers < 1:
        raise ConfigError(f"{where}: workers={p.workers} must be >= 1")
    for key in ("fit_timeout_s", "eval_timeout_s"):
        v = getattr(p, key)
        if v is not None and not v > 0:
            raise ConfigError(f"{where}: {key}={v} must be > 0 (or null: no limit)")
    known = experiment_files()
    bad = [r for r in p.rows if r not in known]
    if bad:
        raise ConfigError(f"{where}: rows has unknown experiment(s) {bad}; valid: {', '.join(sorted(known))}")
    scales = sorted(x.stem for x in (config_dir() / "scale").glob("*.yaml"))
    if p.scale is not None and p.scale not in scales:
        raise ConfigError(f"{where}: scale={p.scale!r} is not a scale; valid: {', '.join(scales)} (configs/scale/), "
                          "or null: each row's own")
    for o in [*p.fit, *(x for v in p.rows.values() for x in v), *p.eval_overrides]:
        if "=" not in o:
            raise ConfigError(f"{where}: override {o!r} is not key=value")
        key = o.split("=", 1)[0].lstrip("+~")
        if key in ("experiment", "seed", "run_dir"):
            raise ConfigError(f"{where}: override {o!r} sets {key}, which ablate sets per run")
        if key == "scale":
            raise ConfigError(f"{where}: override {o!r} sets the scale; use the preset's scale: key")


def parse_args(argv: Sequence[str]) -> AblateConfig:
    cfg: AblateConfig = cli.parse_config(AblateConfig, argv, passthrough="overrides")
    if not cfg.seeds:
        raise ConfigError("seeds=[] is empty; e.g. seeds=[0,1,2]")
    if len(set(cfg.seeds)) != len(cfg.seeds) or any(s < 0 for s in cfg.seeds):
        raise ConfigError(f"seeds={cfg.seeds}: distinct non-negative integers")
    for key in ("trials", "workers", "parallel"):
        v = getattr(cfg, key)
        if v is not None and v < 1:
            raise ConfigError(f"{key}={v} must be >= 1")
    table = ABLATIONS[cfg.table]
    if cfg.rows is not None:
        valid = [r.key for r in table.rows] + table.experiments
        bad = [r for r in cfg.rows if r not in valid]
        if bad or not cfg.rows:
            raise ConfigError(f"rows={cfg.rows}: table {cfg.table} has rows {', '.join(r.key for r in table.rows)} "
                              f"(or their experiments {', '.join(table.experiments)})")
    for o in cfg.overrides:
        if "=" not in o:
            raise ConfigError(f"overrides entry {o!r} is not key=value")
    return cfg


def hydra_list(items: Sequence[str]) -> str:
    """A list of strings as one Hydra override value, each item quoted: ``['suite=x','videos=2']``
    (unquoted, an item holding ``=`` does not parse)."""
    return "[" + ",".join("'" + str(i).replace("\\", "\\\\").replace("'", "\\'") + "'" for i in items) + "]"


def fit_argv(overrides: Sequence[str]) -> list[str]:
    """``python -m affordvla.fit OVERRIDES...`` in this interpreter."""
    return [sys.executable, "-m", "affordvla.fit", *overrides]


def preset_overrides(preset: PresetConfig, experiment: str) -> list[str]:
    """The preset's fit overrides for one row: its scale, every row's extras, the row's own."""
    return [*([f"scale={preset.scale}"] if preset.scale else []), *preset.fit, *preset.rows.get(experiment, [])]


# ============================================================================ plan
@dataclass
class Job:
    experiment: str
    seed: int
    run_dir: Path
    #: how the finished run's config differs from the job's (:meth:`stale`); None: not compared yet
    changes: Optional[List[str]] = field(default=None, compare=False, repr=False)

    @property
    def finished(self) -> bool:
        # last.ckpt is a folder under DeepSpeed
        return (self.run_dir / "metrics.json").is_file() and (self.run_dir / "checkpoints" / "last.ckpt").exists()

    def stale(self, overrides: Sequence[str]) -> list[str]:
        """:meth:`config_changes`, compared once per job (``changes``; [] for an unfinished run)."""
        if self.changes is None:
            self.changes = self.config_changes(overrides) if self.finished else []
        return self.changes

    def config_changes(self, overrides: Sequence[str]) -> list[str]:
        """``key: trained -> now`` for each key of this finished run's resolved config
        (``<run_dir>/config.yaml``) that differs from what the fit ``overrides`` compose to now: a YAML
        file, a schema default or an override changed since the run trained, so its result is not
        this job's. Keys in :data:`SAME_RUN_KEYS` and keys only one side has (a config written by
        another version) are not compared; a run without ``config.yaml`` gives []."""
        stored_path = self.run_dir / "config.yaml"
        if not stored_path.is_file():
            return []
        # lazy: config.store imports Hydra (+80 ms), which `ablate --help` and a bad key answer without
        from affordvla.config.store import compose_config

        with _COMPOSE_LOCK:  # Hydra's global state: one composition at a time (parallel=N runs in threads)
            now = OmegaConf.to_container(compose_config(list(overrides)), resolve=True)
        trained = OmegaConf.to_container(OmegaConf.load(stored_path), resolve=True)
        return [f"{k}: {short_repr(was, 60)} -> {short_repr(new, 60)}" for k, was, new in changed_values(trained, now)
                if not covered(k, SAME_RUN_KEYS)]


#: keys a finished run's config may differ in and still be the job's run: where the run and its
#: data live (a copied run, a relative or absolute data root; the data's identity is its fingerprint,
#: which fit checks), its name, the scale's prose, what it logs and reports, and how often the sim
#: callback ran before the final checkpoint (whose result is the one collected)
SAME_RUN_KEYS = ("run_dir", "name", "scale.description", "scale.fallback", "trainer.enable_progress_bar",
                 "data.sources.*.root", "logger", "report", "callbacks.sim_eval.every_n_steps")


def stale_reason(changes: Sequence[str], show: int = 4) -> str:
    """One line: the run trained with another config, and the first keys that differ."""
    more = f" and {len(changes) - show} more" if len(changes) > show else ""
    return f"trained with another config ({'; '.join(changes[:show])}{more})"


@dataclass
class Settings:
    cfg: AblateConfig
    preset: PresetConfig
    preset_name: str
    trials: int
    workers: int

    @property
    def sim(self) -> str | None:
        return self.preset.sim

    def stale(self, job: Job) -> list[str]:
        """How a finished run's config differs from this job's (:meth:`Job.stale`)."""
        return job.stale(self.fit_overrides(job))

    def done(self, job: Job) -> bool:
        """The job's run finished with the config it would train with now."""
        return job.finished and not self.stale(job)

    def fit_command(self, job: Job) -> list[str]:
        return fit_argv(self.fit_overrides(job))

    def fit_overrides(self, job: Job) -> list[str]:
        """The job's ``affordvla.fit`` arguments: its row, seed and folder, the preset's, the command's."""
        cmd = [f"experiment={job.experiment}", f"seed={job.seed}",
               f"run_dir={job.run_dir}", *preset_overrides(self.preset, job.experiment),
               "trainer.enable_progress_bar=false"]  # the run's output goes to a log file
        if self.sim and self.preset.eval_in_fit:
            cmd += ["callbacks.sim_eval.enabled=true", "callbacks.sim_eval.at_end=true",
                    f"callbacks.sim_eval.every_n_steps={_NEVER_STEPS}", f"callbacks.sim_eval.sim={self.sim}",
                    f"callbacks.sim_eval.trials={self.trials}", f"callbacks.sim_eval.workers={self.workers}",
                    f"callbacks.sim_eval.seed={self.preset.eval_seed}"]
            if self.preset.eval_overrides:
                cmd.append("callbacks.sim_eval.overrides=" + hydra_list(self.preset.eval_overrides))
        return cmd + list(self.cfg.overrides)

    def eval_out(self, job: Job) -> Path:
        return job.run_dir / "ablate_eval" / f"{self.sim}-n{self.trials}-seed{self.preset.eval_seed}"

    def eval_command(self, job: Job) -> list[str]:
        return [sys.executable, "-m", "affordvla.evaluate", f"checkpoint={job.run_dir / 'checkpoints' / 'last.ckpt'}",
                f"sim={self.sim}", f"trials={self.trials}", f"workers={self.workers}",
                f"seed={self.preset.eval_seed}", f"out={self.eval_out(job)}", "overwrite=true",
                *self.preset.eval_overrides]


def settings_from(cfg: AblateConfig) -> Settings:
    preset = load_preset(cfg.preset)
    return Settings(cfg, preset, Path(cfg.preset).stem, cfg.trials or preset.trials, cfg.workers or preset.workers)


def jobs_for(cfg: AblateConfig) -> list[Job]:
    table = ABLATIONS[cfg.table]
    rows = table.rows if cfg.rows is None else [table.row(r) for r in dict.fromkeys(cfg.rows)]
    root = Path(cfg.runs_dir).absolute() / cfg.table
    return [Job(r.experiment, s, root / r.experiment / f"seed{s}") for r in rows for s in cfg.seeds]


def check_configs(settings: Settings, jobs: Sequence[Job]) -> None:
    """Compose and validate every run's fit config (as the subprocess will) before launching any."""
    # lazy: training.checks imports torch, Lightning and transformers (+4.5 s); `ablate --help` takes 0.34 s
    from affordvla.training.checks import check_fit_config

    # lazy: config.store imports Hydra (+80 ms); spread imports this module and `spread --help` (0.23 s) answers without it
    from affordvla.config.store import compose_config

    for job in jobs:
        overrides = settings.fit_overrides(job)
        try:
            check_fit_config(compose_config(overrides))
        except ConfigError as exc:
            raise ConfigError(f"{job.experiment} seed {job.seed}: invalid configuration: {exc}") from None
        except Exception as exc:  # Hydra / OmegaConf composition errors name the key
            msg = " ".join(str(exc).split())
            raise ConfigError(f"{job.experiment} seed {job.seed}: the fit config does not compose: "
                              f"{type(exc).__name__}: {msg}") from None


# ============================================================================ subprocesses
def failure_reason(log_path: Path, fallback: str) -> str:
    """The most telling line of a failed run's log: our CLI's error line, else an exception line."""
    try:
        lines = [x.strip() for x in log_path.read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        return fallback
    for line in reversed(lines):
        if line.startswith(("affordvla.fit:", "affordvla.evaluate:", "affordvla.record:")):
            return line
    import re

    for line in reversed(lines):
        if re.match(r"^[\w.]*(Error|Exception|Interrupt|Exit)\b", line):
            return line
    return lines[-1] if lines else fallback


# ============================================================================ collect
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _metrics(job: Job) -> dict[str, float]:
    raw = _read_json(job.run_dir / "metrics.json") or {}
    out = {}
    for k, v in raw.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[str(k)] = float(v)
    return out


def _sim_from_result(res: Any, sim: str, trials: int) -> tuple[int, int] | None:
    """(successes, episodes) of a results.json of this sim and number of trials, else None."""
    if not isinstance(res, dict) or res.get("sim") != sim:
        return None
    eps, succ = res.get("episodes"), res.get("successes")
    if not isinstance(eps, int) or not isinstance(succ, int) or eps < 1:
        return None
    # ``trials``: episodes in all, or per task for suite sims (LIBERO: trials x tasks episodes);
    # results written before it was recorded: the number of episodes planned
    requested = res.get("trials") if isinstance(res.get("trials"), int) else (len(res.get("seeds") or []) or eps)
    if requested != trials:
        return None
    return succ, eps


def callback_result(job: Job, sim: str, trials: int) -> tuple[int, int, str] | None:
    """The training callback's evaluation of the final checkpoint, if it matches (sim, trials)."""
    lines = job.run_dir / "sim_eval" / "results.jsonl"
    if not lines.is_file():
        return None
    entries = []
    for line in lines.read_text().splitlines():
        try:
            entries.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    ok = [e for e in entries if isinstance(e, dict) and e.get("status") == "ok"]
    if not ok:
        return None
    last = max(ok, key=lambda e: e.get("step", -1))
    out = Path(str(last.get("out", "")))
    res_path = out / "results.json"
    if not res_path.is_file() and "sim_eval" in out.parts:  # the run folder moved: the same place under it
        res_path = job.run_dir.joinpath(*out.parts[out.parts.index("sim_eval"):]) / "results.json"
    got = _sim_from_result(_read_json(res_path), sim, trials)
    return (got[0], got[1], str(res_path)) if got else None


class Runner:
    def __init__(self, settings: Settings, log=print) -> None:
        self.s = settings
        self.log = log
        #: the thread variables every subprocess gets (parallel > 1), and its whole environment (None: inherit)
        self.threads = thread_env(settings.cfg.parallel)
        self.env = {**os.environ, **self.threads} if self.threads else None

    # ---------------------------------------------------------------- one job
    def train(self, job: Job, launch: str) -> SeedResult:
        res = SeedResult(seed=job.seed, run_dir=str(job.run_dir))
        status_path = job.run_dir / "ablate.json"
        changed = self.s.stale(job)
        if self.s.done(job) and launch != "all":
            res.train = "ok"
            if not status_path.is_file():
                res.notes.append("collected (not launched by affordvla.ablate)")
            return res
        if changed:
            why = stale_reason(changed)
            if launch == "never":
                res.train, res.train_reason = "failed", f"{why}; launch=missing retrains it"
                return res
            self.log(f"[ablate] {job.experiment} seed {job.seed}: {why}: retraining")
        if launch == "never":
            prev = _read_json(status_path) or {}
            if prev.get("train") == "failed":
                res.train, res.train_reason = "failed", str(prev.get("reason", ""))
            else:
                res.train_reason = "launch=never" + (" (unfinished run folder)" if job.run_dir.exists() else "")
            return res
        log_path = job.run_dir / "ablate_fit.log"
        resume = launch == "missing" and self.resumable(job)
        if resume:  # an interrupted run (Ctrl-C, SIGTERM, a crash after a checkpoint): continue it
            if log_path.is_file():
                log_path.rename(job.run_dir / f"ablate_fit.{time.strftime('%Y%m%d-%H%M%S')}.log")
        elif job.run_dir.exists():
            shutil.rmtree(job.run_dir)
        job.changes = None  # the retrained run has the current config
        job.run_dir.mkdir(parents=True, exist_ok=True)
        cmd = self.s.fit_command(job) + (["resume=auto"] if resume else [])
        self.log(f"[ablate] {'resume' if resume else 'train'} {job.experiment} seed {job.seed} -> {job.run_dir} "
                 f"(log {log_path.name})" + (" from its last checkpoint" if resume else ""))
        rc, timed_out, wall = run_logged(cmd, log_path, self.s.preset.fit_timeout_s, self.s.cfg.verbose, env=self.env)
        if timed_out:
            res.train, res.train_reason = "failed", f"timed out after {self.s.preset.fit_timeout_s:.0f}s"
        elif rc != 0:
            res.train, res.train_reason = "failed", f"exit {rc}: {failure_reason(log_path, 'no output')}"
        elif not job.finished:
            res.train, res.train_reason = "failed", "fit exited 0 but wrote no metrics.json / checkpoints/last.ckpt"
        else:
            res.train = "ok"
        status = {"train": res.train, "reason": res.train_reason, "returncode": rc, "wall_s": round(wall, 1),
                  "command": cmd, "preset": self.s.preset_name, "finished_unix": time.time(),
                  "parallel": self.s.cfg.parallel, "env": dict(self.threads)}
        atomic_write_text(status_path, json.dumps(status, indent=1))
        msg = "ok" if res.train == "ok" else f"FAILED: {res.train_reason}"
        self.log(f"[ablate] train {job.experiment} seed {job.seed}: {msg} ({wall:.0f}s)")
        if res.train != "ok" and not self.s.cfg.verbose:
            self.log(tail(log_path, LOG_TAIL_LINES))
        return res

    def resumable(self, job: Job) -> bool:
        """An unfinished run with a checkpoint (``checkpoints/last.ckpt``) whose stored config, if
        any, is what the job composes to now: fit ``resume=auto`` continues it (and refuses, naming
        the keys, if the checkpoint's own config differs) instead of it being trained again from step 0."""
        if job.finished or not (job.run_dir / "checkpoints" / "last.ckpt").exists():
            return False
        changes = job.config_changes(self.s.fit_overrides(job))
        if changes:
            self.log(f"[ablate] {job.experiment} seed {job.seed}: unfinished run {stale_reason(changes)}: "
                     "training it again from step 0")
        return not changes

    def evaluate(self, job: Job, res: SeedResult, mode: str) -> None:
        sim, trials = self.s.sim, self.s.trials
        if sim is None or res.train != "ok":
            return
        if mode != "all":
            got = callback_result(job, sim, trials)
            if got:
                res.sim, res.successes, res.episodes = "ok", got[0], got[1]
                res.notes.append(f"sim result from the training callback ({got[2]})")
                return
            out = self.s.eval_out(job)
            got2 = _sim_from_result(_read_json(out / "results.json"), sim, trials)
            if got2:
                res.sim, res.successes, res.episodes = "ok", got2[0], got2[1]
                return
        if mode == "never":
            res.sim_reason = "evaluate=never"
            return
        out = self.s.eval_out(job)
        cmd = self.s.eval_command(job)
        log_path = out.parent / f"{out.name}.log"
        self.log(f"[ablate] evaluate {job.experiment} seed {job.seed}: {sim}, {trials} episodes, {self.s.workers} worker(s)")
        rc, timed_out, wall = run_logged(cmd, log_path, self.s.preset.eval_timeout_s, self.s.cfg.verbose, env=self.env)
        got = _sim_from_result(_read_json(out / "results.json"), sim, trials) if rc == 0 else None
        if timed_out:
            res.sim, res.sim_reason = "failed", f"timed out after {self.s.preset.eval_timeout_s:.0f}s"
        elif rc != 0:
            res.sim, res.sim_reason = "failed", f"exit {rc}: {failure_reason(log_path, 'no output')}"
        elif got is None:
            res.sim, res.sim_reason = "failed", f"no valid results.json with finished episodes in {out}"
        else:
            res.sim, res.successes, res.episodes = "ok", got[0], got[1]
        msg = f"{res.successes}/{res.episodes}" if res.sim == "ok" else f"FAILED: {res.sim_reason}"
        self.log(f"[ablate] evaluate {job.experiment} seed {job.seed}: {msg} ({wall:.0f}s)")
        if res.sim == "failed" and not self.s.cfg.verbose:
            self.log(tail(log_path, LOG_TAIL_LINES))

    def one(self, job: Job) -> SeedResult:
        res = self.train(job, self.s.cfg.launch)
        if res.train == "ok":
            res.metrics = _metrics(job)
            self.evaluate(job, res, self.s.cfg.evaluate)
        return res

    def run(self, jobs: Sequence[Job]) -> dict[str, list[SeedResult]]:
        n = min(self.s.cfg.parallel, len(jobs))
        if n > 1:
            self.log(f"[ablate] {len(jobs)} runs, {n} at once, each with "
                     + (", ".join(f"{k}={v}" for k, v in self.threads.items()) or "the environment's thread settings"))
        done = [self.one(j) for j in jobs] if n <= 1 else run_parallel(self.one, jobs, n)
        results: dict[str, list[SeedResult]] = {}
        for job, res in zip(jobs, done):
            results.setdefault(job.experiment, []).append(res)
        return results


# ============================================================================ output
def setting_line(settings: Settings) -> str:
    """The caption's setting: preset, seeds and the sim's trials."""
    setting = f"{settings.preset_name} preset, seeds {list(settings.cfg.seeds)}"
    if settings.sim:  # a suite sim (LIBERO) runs ``trials`` per task: the table's n counts the episodes
        setting += f", trials={settings.trials} per seed (per task on a suite sim)"
    return setting


def render(settings: Settings, results: dict[str, list[SeedResult]]) -> tuple[str, str]:
    setting = setting_line(settings)
    md = ablation_table(settings.cfg.table, results, "markdown", sim=settings.sim, setting=setting)
    tex = ablation_table(settings.cfg.table, results, "latex", sim=settings.sim, setting=setting)
    return md, tex


def write_outputs(settings: Settings, results: dict[str, list[SeedResult]]) -> Path:
    out = Path(settings.cfg.runs_dir).absolute() / settings.cfg.table
    md, tex = render(settings, results)
    atomic_write_text(out / "table.md", md)
    atomic_write_text(out / "table.tex", tex)
    payload = {"table": settings.cfg.table, "preset": settings.preset_name, "sim": settings.sim,
               "trials": settings.trials, "seeds": list(settings.cfg.seeds),
               "rows": {k: [r.to_dict() for r in v] for k, v in results.items()}}
    atomic_write_text(out / "results.json", json.dumps(payload, indent=1))
    if not ablation_figure(ABLATIONS[settings.cfg.table], results, out / "figure.png", sim=settings.sim,
                           setting=setting_line(settings)):
        (out / "figure.png").unlink(missing_ok=True)  # no row evaluated: no figure (not an old one)
    return out


def _ablate(cfg: AblateConfig) -> int:
    settings = settings_from(cfg)
    jobs = jobs_for(cfg)
    to_launch = [j for j in jobs if cfg.launch == "all" or (cfg.launch == "missing" and not settings.done(j))]
    if cfg.dry_run:
        runner = Runner(settings)
        for j in jobs:
            action = "train" if j in to_launch else ("collect" if settings.done(j) else "not run (launch=never)")
            if j in to_launch and cfg.launch == "missing" and runner.resumable(j):
                action = "resume (resume=auto: from checkpoints/last.ckpt)"
            if settings.stale(j):
                action += f" ({stale_reason(settings.stale(j))})"
            print(f"[ablate] {j.experiment} seed {j.seed}: {action} ({j.run_dir})")
            if j in to_launch:
                env = thread_env(cfg.parallel)
                extra = ["resume=auto"] if action.startswith("resume") else []
                print("  " + "".join(f"{k}={v} " for k, v in env.items()) + shlex.join(settings.fit_command(j) + extra))
            if settings.sim and not settings.preset.eval_in_fit:
                print("  " + shlex.join(settings.eval_command(j)))
        return 0
    if to_launch:
        check_configs(settings, to_launch)
    runner = Runner(settings)
    try:
        results = runner.run(jobs)
    except KeyboardInterrupt:
        print("affordvla.ablate: interrupted", file=sys.stderr)
        return 130
    out = write_outputs(settings, results)
    md, _ = render(settings, results)
    print(md)
    print(f"[ablate] wrote {out / 'table.md'}, {out / 'table.tex'}, {out / 'results.json'}"
          + (f", {out / 'figure.png'}" if (out / "figure.png").is_file() else ""))
    failed = [r for rs in results.values() for r in rs if r.train == "failed" or r.sim == "failed"]
    return 1 if failed else 0


COMMAND = cli.Command("ablate", AblateConfig, __doc__, parser=lambda argv: parse_args(argv), passthrough="overrides",
                      epilog=lambda: "presets (configs/ablate/): " + ", ".join(presets()), body=_ablate)
main = COMMAND.main


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    sys.exit(main())

"""``python -m affordvla.spread [experiment=quickstart] [seeds=[0,1,2]] [kernels=[default,avx2]] [name=NAME] [key=value ...]``

A success rate measured once is one sample. ``spread`` trains one configuration (the demo's by
default) under several training seeds and several CPU kernel paths, evaluates every final
checkpoint on the same held-out sim episodes, and renders one table: every run (success with its
95% Wilson interval, held-out mask IoU per view, action MSE, failure outcomes, wall time), then
the mean and the minimum over runs. ``make demo-spread`` runs it on the demo's config.

A kernel path is a set of environment switches that makes PyTorch, oneDNN or MKL pick other CPU
kernels on the same machine, and so another rounding (:data:`KERNELS`): what a user on another CPU
of the same kind would get. Before any training, every kernel path's first training step is
computed once (:mod:`affordvla.ablation.kernel_probe`) and its loss printed to every digit: paths
whose digits equal the default's do not change the numbers on this CPU, and the table says so.

Run folders: ``<runs_dir>/<name>/<kernel>/seed<k>``; a finished one (``metrics.json``,
``checkpoints/last.ckpt`` and the training callback's sim result) is collected, not retrained
(``launch=missing``), so an interrupted spread continues where it stopped. Each run is::

    <kernel's env> python -m affordvla.fit experiment=<experiment> seed=<k> run_dir=<dir> <overrides>

with the experiment's own evaluation callback (the demo's: 50 held-out episodes of its sim at the
end of training). ``rescore=[key=value,...]`` (e.g. ``[noise_scale=0.5]``, with ``launch=never`` for
runs already trained) evaluates every final checkpoint again, with the callback's own evaluation
settings and episodes plus those ``affordvla.evaluate`` keys: the spread of an inference-only change
without retraining, in ``spread_<keys>.md``/``.json``.
Outputs: ``<runs_dir>/<name>/spread.md`` and ``spread.json`` (atomic writes),
copied to ``copy_to`` when set. Exit status: 0 every run trained and evaluated, 1 some failed,
2 invalid arguments.
"""
from __future__ import annotations

import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from affordvla import cli
from affordvla.ablation.ablate import (LOG_TAIL_LINES, Job, fit_argv, _metrics, _read_json, _sim_from_result, callback_result,
                                       failure_reason, stale_reason)
from affordvla.ablation.kernel_probe import KERNEL_SWITCHES
from affordvla.errors import ConfigError
from affordvla.training.resume_check import flatten
from affordvla.utils.io import atomic_write_text
from affordvla.utils.proc import run_logged, run_parallel, tail
from affordvla.utils.stats import wilson_interval

#: kernel path -> the environment switches it sets (every other switch of KERNEL_SWITCHES is unset)
KERNELS: Dict[str, Dict[str, str]] = {
    "default": {},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "avx512": {"ATEN_CPU_CAPABILITY": "avx512"},
    "onednn_avx2": {"ONEDNN_MAX_CPU_ISA": "AVX2"},
    "mkl_avx2": {"MKL_ENABLE_INSTRUCTIONS": "AVX2"},
    "all_avx2": {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2"},
    # one intra-op thread: another blocking of every parallel kernel, as on a machine with another
    # core count; two such runs share 2 cores with less waste than one 2-thread run uses them
    "threads1": {"OMP_NUM_THREADS": "1"},
    "threads1_avx2": {"OMP_NUM_THREADS": "1", "ATEN_CPU_CAPABILITY": "avx2"},
}
LAUNCH = ("missing", "never", "all")
#: evaluate keys a re-scoring keeps from the training callback's evaluation (the same episodes)
RESCORE_FIXED = ("checkpoint", "sim", "task", "trials", "seed", "spec", "shard", "out", "overwrite", "merge")


@dataclass
class SpreadConfig:
    experiment: str = cli.option("quickstart", "the experiment (experiments/<name>.yaml) every run trains")
    name: Optional[str] = cli.option(None, "the spread's folder under runs_dir (null: the experiment's name)")
    seeds: List[int] = cli.option(help="training seeds, e.g. [0,1,2]", default_factory=lambda: [0, 1, 2])
    kernels: List[str] = cli.option(help="CPU kernel paths (affordvla.ablation.spread.KERNELS)",
                                    default_factory=lambda: ["default", "avx2"], choices=lambda: list(KERNELS))
    runs_dir: str = cli.option("runs/spread", "run folders go to <runs_dir>/<name>/<kernel>/seed<k>")
    launch: str = cli.option("missing", "which runs to train: missing (unfinished), never, all (retrain)", choices=LAUNCH)
    probe: bool = cli.option(True, "compute every kernel path's first training step before training (seconds each)")
    probe_only: bool = cli.option(False, "only probe the kernel paths: print which of them change the numbers")
    copy_to: Optional[str] = cli.option(None, "also copy spread.md and spread.json to this folder")
    note: str = cli.option("", "a line for the table's header (e.g. which commit or recipe the runs trained at)")
    fit_timeout_s: float = cli.option(3600.0, "a run that trains longer is killed and marked failed")
    parallel: int = cli.option(1, "runs trained at once (2 on 2 cores with the threads1* kernel paths: one thread each)")
    overrides: List[str] = cli.option(help="extra fit overrides for every run (also: every argument after --)",
                                      default_factory=list)
    rescore: List[str] = cli.option(
        help="evaluate keys, e.g. [noise_scale=0.5]: re-score every trained run's final checkpoint with its training "
             "callback's own evaluation plus these keys (an inference-only change: no retraining); the table and "
             "spread_<keys>.md/.json report those evaluations", default_factory=list)
    dry_run: bool = cli.option(False, "print the plan and the commands only")
    verbose: bool = cli.option(False, "stream the runs' output")


def parse_args(argv: Sequence[str]) -> SpreadConfig:
    cfg: SpreadConfig = cli.parse_config(SpreadConfig, argv, passthrough="overrides")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds) or any(s < 0 for s in cfg.seeds):
        raise ConfigError(f"seeds={cfg.seeds}: one or more distinct non-negative integers, e.g. seeds=[0,1,2]")
    if not cfg.kernels or len(set(cfg.kernels)) != len(cfg.kernels):
        raise ConfigError(f"kernels={cfg.kernels}: one or more distinct kernel paths of {', '.join(KERNELS)}")
    if cfg.parallel < 1:
        raise ConfigError(f"parallel={cfg.parallel} must be >= 1")
    if not cfg.fit_timeout_s > 0:
        raise ConfigError(f"fit_timeout_s={cfg.fit_timeout_s} must be > 0")
    for o in cfg.overrides:
        if "=" not in o:
            raise ConfigError(f"overrides entry {o!r} is not key=value")
        key = o.split("=", 1)[0].lstrip("+~")
        if key in ("experiment", "seed", "run_dir"):
            raise ConfigError(f"overrides entry {o!r} sets {key}, which spread sets per run")
    for o in cfg.rescore:
        key = o.split("=", 1)[0]
        if "=" not in o or not key:
            raise ConfigError(f"rescore entry {o!r} is not key=value (an affordvla.evaluate key, e.g. noise_scale=0.5)")
        if key.split(".")[0] in RESCORE_FIXED:
            raise ConfigError(f"rescore entry {o!r} sets {key}: {', '.join(RESCORE_FIXED)} stay the training callback's, "
                              "so that every run is re-scored on the same held-out episodes")
    # lazy: config.store imports Hydra (+80 ms), which `spread --help` (0.23 s) and a bad key answer without
    from affordvla.config.store import experiment_files

    known = experiment_files()
    if cfg.experiment not in known:
        raise ConfigError(f"experiment={cfg.experiment!r} is not an experiment; valid: {', '.join(sorted(known))}")
    return cfg


# ============================================================================ environment
def kernel_env(kernel: str, base: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """``base`` (the process's environment) with every kernel switch removed, then the path's set."""
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in KERNEL_SWITCHES}
    env.update(KERNELS[kernel])
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def cpu_model() -> str:
    """The CPU's model name and the instruction-set extensions that pick kernels."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and ":" in line:
                name = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and ":" in line:
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "avx512_fp16", "amx_bf16") if f in flags]
    return f"{name} ({os.cpu_count()} CPUs; {', '.join(isa) or 'no AVX2'})"


def git_commit() -> Optional[str]:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                           cwd=Path(__file__).resolve().parent)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10, cwd=Path(__file__).resolve().parent).stdout.strip()
        return (r.stdout.strip() + ("+dirty" if dirty else "")) if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


# ============================================================================ plan
@dataclass
class Run:
    kernel: str
    seed: int
    run_dir: Path
    #: filled by collect
    status: str = "not run"
    reason: str = ""
    successes: Optional[int] = None
    episodes: Optional[int] = None
    outcomes: Dict[str, int] = field(default_factory=dict)
    grasp_err_cm: Dict[str, float] = field(default_factory=dict)
    metrics: Dict[str, float] = field(default_factory=dict)
    phases: Dict[str, float] = field(default_factory=dict)
    @cached_property
    def job(self) -> Job:
        return Job("spread", self.seed, self.run_dir)

    @property
    def changes(self) -> List[str]:
        """How the finished run's config differs from the one it would train with now (filled by :func:`stale`)."""
        return self.job.changes or []

    @property
    def rate(self) -> Optional[float]:
        return self.successes / self.episodes if self.episodes else None

    def to_dict(self) -> dict:
        lo, hi = wilson_interval(self.successes or 0, self.episodes or 0)
        return {"kernel": self.kernel, "env": KERNELS[self.kernel], "seed": self.seed, "run_dir": str(self.run_dir),
                "status": self.status, "reason": self.reason, "successes": self.successes, "episodes": self.episodes,
                "success_rate": self.rate, "ci95": [lo, hi] if self.episodes else None, "outcomes": self.outcomes,
                "grasp_xy_err_cm_median": self.grasp_err_cm, "metrics": self.metrics, "phases_s": self.phases}


def plan(cfg: SpreadConfig) -> List[Run]:
    root = Path(cfg.runs_dir).absolute() / (cfg.name or cfg.experiment)
    return [Run(k, s, root / k / f"seed{s}") for k in cfg.kernels for s in cfg.seeds]


def fit_overrides(cfg: SpreadConfig, run: Run) -> List[str]:
    """The run's ``affordvla.fit`` arguments."""
    return [f"experiment={cfg.experiment}", f"seed={run.seed}", f"run_dir={run.run_dir}",
            "trainer.enable_progress_bar=false", *cfg.overrides]


def fit_command(cfg: SpreadConfig, run: Run) -> List[str]:
    return fit_argv(fit_overrides(cfg, run))


def eval_settings(cfg: SpreadConfig) -> tuple[str, int]:
    """(sim, episodes) of the experiment's evaluation callback, which every run must have on."""
    # lazy: config.store imports Hydra (+80 ms), which `spread --help` (0.23 s) and a bad key answer without
    from affordvla.config.store import compose_config

    try:
        fc = compose_config([f"experiment={cfg.experiment}", *cfg.overrides])
    except Exception as exc:  # Hydra / OmegaConf composition errors name the key
        raise ConfigError(f"experiment={cfg.experiment} with overrides {cfg.overrides} does not compose: "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())}") from None
    # lazy: training.checks imports torch, Lightning and transformers (+4.5 s); `spread --help` takes 0.23 s
    from affordvla.training.checks import check_fit_config

    check_fit_config(fc)
    se = fc.callbacks.sim_eval
    if not se.enabled or not se.at_end:
        raise ConfigError(f"experiment={cfg.experiment}: callbacks.sim_eval must evaluate the final checkpoint "
                          "(callbacks.sim_eval.enabled=true callbacks.sim_eval.at_end=true) for a spread of success rates")
    return str(se.sim), int(se.trials)


def stale(cfg: SpreadConfig, run: Run) -> Run:
    """Fill ``run.changes``: a finished run trained with another config than the one ``cfg`` composes
    to now (a recipe changed since) is not this spread's run (:meth:`Job.stale`)."""
    run.job.stale(fit_overrides(cfg, run))
    return run


def finished(run: Run, sim: str, trials: int) -> bool:
    return run.job.finished and not run.changes and callback_result(run.job, sim, trials) is not None


# ============================================================================ probe
def probe_kernels(cfg: SpreadConfig, log=print) -> Dict[str, dict]:
    """Every kernel path's first training step (loss, gradient norm to every digit), in a fresh
    process each; ``changes_numbers``: the digits differ from the default path's."""
    out: Dict[str, dict] = {}
    kernels = list(dict.fromkeys(["default", *cfg.kernels]))
    for k in kernels:
        cmd = [sys.executable, "-m", "affordvla.ablation.kernel_probe", f"experiment={cfg.experiment}",
               f"seed={cfg.seeds[0]}", *cfg.overrides]
        r = subprocess.run(cmd, capture_output=True, text=True, env=kernel_env(k), timeout=1800)
        line = next((x for x in reversed(r.stdout.splitlines()) if x.startswith("KERNEL_PROBE ")), None)
        if r.returncode != 0 or line is None:
            out[k] = {"error": f"exit {r.returncode}: {(r.stderr or r.stdout).strip().splitlines()[-1:]}"}
        else:
            out[k] = json.loads(line[len("KERNEL_PROBE "):])
    ref = out.get("default", {})
    for k, v in out.items():
        if "error" not in v and "error" not in ref:
            v["changes_numbers"] = (v["loss"], v["grad_norm"]) != (ref["loss"], ref["grad_norm"])
        log(f"[spread] kernel path {k:12} {json.dumps(KERNELS[k])}: " +
            (v["error"] if "error" in v else f"first-step loss {v['loss']} grad norm {v['grad_norm']} "
             f"(ATen {v['cpu_capability']})" + (" <- differs from default" if v.get("changes_numbers") else "")))
    return out


# ============================================================================ run + collect
def train(cfg: SpreadConfig, run: Run, log=print) -> None:
    if run.run_dir.exists():
        shutil.rmtree(run.run_dir)
    run.job.changes = None  # the retrained run has the current config
    run.run_dir.mkdir(parents=True)
    cmd = fit_command(cfg, run)
    log_path = run.run_dir / "spread_fit.log"
    log(f"[spread] train {run.kernel} seed {run.seed} -> {run.run_dir}")
    rc, timed_out, wall = run_logged(cmd, log_path, cfg.fit_timeout_s, cfg.verbose, env=kernel_env(run.kernel))
    status = {"returncode": rc, "timed_out": timed_out, "wall_s": round(wall, 1), "command": cmd,
              "env": KERNELS[run.kernel], "kernel": run.kernel, "finished_unix": time.time()}
    if timed_out:
        status["reason"] = f"timed out after {cfg.fit_timeout_s:.0f}s"
    elif rc != 0:
        status["reason"] = f"exit {rc}: {failure_reason(log_path, 'no output')}"
    atomic_write_text(run.run_dir / "spread.json", json.dumps(status, indent=1))
    log(f"[spread] train {run.kernel} seed {run.seed}: " + (status.get("reason") or "ok") + f" ({wall:.0f}s)")
    if status.get("reason") and not cfg.verbose:
        log(tail(log_path, LOG_TAIL_LINES))


def collect(run: Run, sim: str, trials: int, rescore_keys: Sequence[str] = ()) -> Run:
    status = _read_json(run.run_dir / "spread.json") or {}
    if not run.job.finished:
        run.status = "failed" if status.get("reason") else "not run"
        run.reason = str(status.get("reason") or ("unfinished run folder" if run.run_dir.exists() else ""))
        return run
    if run.changes:
        run.status, run.reason = "failed", f"{stale_reason(run.changes)}; launch=missing retrains it"
        return run
    got = callback_result(run.job, sim, trials)
    if got is None:
        run.status, run.reason = "failed", f"no {sim} result over {trials} episodes in {run.run_dir / 'sim_eval'}"
        return run
    if rescore_keys:
        path = rescore_dir_of(run, rescore_keys) / "results.json"
        scored = _sim_from_result(_read_json(path), sim, trials)
        if scored is None:
            run.status, run.reason = "failed", f"no re-scored {sim} result over {trials} episodes in {path.parent}"
            return run
        got = (*scored, str(path))
    run.status, run.successes, run.episodes = "ok", got[0], got[1]
    res = _read_json(Path(got[2])) or {}
    oc = res.get("outcomes") or {}
    run.outcomes = dict(oc.get("counts") or {})
    run.grasp_err_cm = dict(oc.get("grasp_xy_err_cm_median") or {})
    run.metrics = _metrics(run.job)
    phases = _read_json(run.run_dir / "phases.json")
    if isinstance(phases, dict):
        run.phases = {k: float(v["seconds"]) for k, v in phases.items()
                      if isinstance(v, dict) and isinstance(v.get("seconds"), (int, float))}
    if not run.phases and status.get("wall_s"):
        run.phases = {"fit": float(status["wall_s"])}
    if rescore_keys and isinstance(res.get("wall_s"), (int, float)):
        run.phases["sim_eval"] = float(res["wall_s"])  # the re-scoring's evaluation, not the callback's
    return run


# ============================================================================ re-scoring
def rescore_tag(entries: Sequence[str]) -> str:
    """A file-name-safe name of the re-scoring keys (``noise_scale=0.5`` -> ``noise_scale-0.5``)."""
    return "_".join("".join(c if c.isalnum() or c in ".-_" else "-" for c in e.replace("=", "-")) for e in entries)


def _yaml(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_yaml(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v) if not v or any(c in v for c in " ,[]{}:'\"#=") else v
    return repr(v)


def rescore_args(result: dict, extra: Sequence[str]) -> List[str]:
    """``affordvla.evaluate`` arguments that repeat the evaluation of ``result`` (a results.json: its
    resolved ``config``) on the same checkpoint and episodes, with ``extra`` (key=value) on top."""
    dropped = ("out", "overwrite", "videos", "shard", *(e.split("=", 1)[0] for e in extra))
    args = [f"{k}={_yaml(v)}" for k, v in flatten(result["config"]).items()
            if not any(k == d or k.startswith(f"{d}.") for d in dropped)]
    return [*args, "videos=0", *extra]


def rescore_dir_of(run: Run, keys: Sequence[str]) -> Path:
    return run.run_dir / "rescore" / rescore_tag(keys)


def rescore_dir(cfg: SpreadConfig, run: Run) -> Path:
    return rescore_dir_of(run, cfg.rescore)


def rescore(cfg: SpreadConfig, run: Run, sim: str, trials: int, log=print) -> None:
    """Evaluate ``run``'s final checkpoint again: its callback's evaluation plus ``cfg.rescore``,
    under the run's kernel path (as the callback ran inside the training's environment)."""
    got = callback_result(run.job, sim, trials)
    out = rescore_dir(cfg, run)
    if got is None or run.changes or (cfg.launch != "all" and _sim_from_result(_read_json(out / "results.json"), sim, trials)):
        return
    res = _read_json(Path(got[2])) or {}
    if not isinstance(res.get("config"), dict):
        log(f"[spread] rescore {run.kernel} seed {run.seed}: {got[2]} has no config to repeat")
        return
    ckpt = Path(str(res["config"].get("checkpoint", "")))
    if not ckpt.exists() and "checkpoints" in ckpt.parts:  # the run folder moved: the same place under it
        res = {**res, "config": {**res["config"],
                                 "checkpoint": str(run.run_dir.joinpath(*ckpt.parts[ckpt.parts.index("checkpoints"):]))}}
    cmd = [sys.executable, "-m", "affordvla.evaluate", *rescore_args(res, cfg.rescore), f"out={out}", "overwrite=true"]
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.parent / f"{out.name}.log"
    log(f"[spread] rescore {run.kernel} seed {run.seed} ({' '.join(cfg.rescore)}) -> {out}")
    rc, timed_out, wall = run_logged(cmd, log_path, cfg.fit_timeout_s, cfg.verbose, env=kernel_env(run.kernel))
    if rc != 0 or timed_out:
        log(f"[spread] rescore {run.kernel} seed {run.seed}: " + (f"timed out after {cfg.fit_timeout_s:.0f}s" if timed_out
            else f"exit {rc}: {failure_reason(log_path, 'no output')}"))


# ============================================================================ table
def _pct(x: Optional[float]) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}%"


def _num(x: Optional[float], fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def summary(runs: Sequence[Run]) -> dict:
    ok = [r for r in runs if r.status == "ok"]
    rates = [r.rate for r in ok if r.rate is not None]
    out: dict = {"runs": len(runs), "evaluated": len(ok), "successes": sum(r.successes or 0 for r in ok),
                 "episodes": sum(r.episodes or 0 for r in ok)}
    if rates:
        out.update(mean=statistics.fmean(rates), min=min(rates), max=max(rates),
                   std=statistics.pstdev(rates) if len(rates) > 1 else 0.0)
        lo, hi = wilson_interval(out["successes"], out["episodes"])
        out["pooled_ci95"] = [lo, hi]
    for key in ("val/mask_iou/primary", "val/mask_iou/wrist", "val/action_mse"):
        vals = [r.metrics[key] for r in ok if key in r.metrics]
        if vals:
            out[key] = {"mean": statistics.fmean(vals), "min": min(vals), "max": max(vals)}
    return out


def render(cfg: SpreadConfig, runs: Sequence[Run], probe: Dict[str, dict], meta: dict) -> str:
    s = summary(runs)
    lines = [f"# Spread: experiment={cfg.experiment}" + (f" ({cfg.name})" if cfg.name else ""), "",
             f"- CPU: {meta['cpu']}; torch {meta['torch']}, {meta['threads']} threads; commit {meta['commit']}",
             f"- overrides: {' '.join(cfg.overrides) or '(none)'}; seeds {list(cfg.seeds)}; kernel paths "
             + ", ".join(f"`{k}` ({' '.join(f'{a}={b}' for a, b in KERNELS[k].items()) or 'no switch'})" for k in cfg.kernels),
             f"- evaluation: {meta['sim']}, {meta['trials']} held-out episodes per run (the same episodes for every run)"]
    if cfg.rescore:
        lines.append(f"- re-scored: every run's final checkpoint evaluated again with `{' '.join(cfg.rescore)}` on the "
                     "callback's own episodes and protocol (training unchanged: an inference-only setting)")
    if cfg.note:
        lines.append(f"- note: {cfg.note}")
    if probe:
        lines += ["", "First training step per kernel path (loss and gradient norm to every digit):", "",
                  "| kernel path | switches | ATen ISA | first-step loss | grad norm | changes the numbers |",
                  "|---|---|---|---|---|---|"]
        for k, v in probe.items():
            sw = " ".join(f"{a}={b}" for a, b in KERNELS[k].items()) or "(none)"
            if "error" in v:
                lines.append(f"| {k} | {sw} | | {v['error']} | | |")
            else:
                ch = "reference" if k == "default" else ("yes" if v.get("changes_numbers") else "**no**")
                lines.append(f"| {k} | {sw} | {v['cpu_capability']} | {v['loss']} | {v['grad_norm']} | {ch} |")
    lines += ["", "| kernel path | seed | success | 95% CI | mask IoU primary | mask IoU wrist | action MSE | failures | train+eval s |",
              "|---|---:|---:|---|---:|---:|---:|---|---:|"]
    for r in runs:
        if r.status != "ok":
            lines.append(f"| {r.kernel} | {r.seed} | {r.status} | {r.reason} | | | | | |")
            continue
        lo, hi = wilson_interval(r.successes or 0, r.episodes or 0)
        fails = ", ".join(f"{n} {k.replace('_', ' ')}" + (f" ({r.grasp_err_cm[k]:.1f} cm)" if k in r.grasp_err_cm else "")
                          for k, n in r.outcomes.items() if k != "success") or "none"
        wall = r.phases.get("train", 0.0) + r.phases.get("sim_eval", 0.0) or r.phases.get("fit", 0.0)
        lines.append(f"| {r.kernel} | {r.seed} | {r.successes}/{r.episodes} = {_pct(r.rate)} | [{_pct(lo)}, {_pct(hi)}] | "
                     f"{_num(r.metrics.get('val/mask_iou/primary'), '.3f')} | {_num(r.metrics.get('val/mask_iou/wrist'), '.3f')} | "
                     f"{_num(r.metrics.get('val/action_mse'), '.5f')} | {fails} | {wall:.0f} |")
    if s.get("evaluated"):
        def agg(key: str, name: str, fmt: str) -> str:
            v = s.get(key)
            return _num(v[name], fmt) if v else "n/a"

        lo, hi = s["pooled_ci95"]
        lines.append(f"| **mean** | {s['evaluated']} runs | **{_pct(s['mean'])}** | pooled {s['successes']}/{s['episodes']}: "
                     f"[{_pct(lo)}, {_pct(hi)}] | {agg('val/mask_iou/primary', 'mean', '.3f')} | "
                     f"{agg('val/mask_iou/wrist', 'mean', '.3f')} | {agg('val/action_mse', 'mean', '.5f')} | | |")
        lines.append(f"| **min** | | **{_pct(s['min'])}** | max {_pct(s['max'])}, std {100 * s['std']:.1f} pts | "
                     f"{agg('val/mask_iou/primary', 'min', '.3f')} | {agg('val/mask_iou/wrist', 'min', '.3f')} | "
                     f"{agg('val/action_mse', 'max', '.5f')} (max) | | |")
    return "\n".join(lines) + "\n"


def _spread(cfg: SpreadConfig) -> int:
    # lazy: torch costs +1.1 s; `spread --help` (0.23 s) and a bad key answer without it
    import torch

    sim, trials = eval_settings(cfg)
    runs = [stale(cfg, r) for r in plan(cfg)]
    root = runs[0].run_dir.parents[1]
    to_launch = [r for r in runs if cfg.launch == "all" or (cfg.launch == "missing" and not finished(r, sim, trials))]
    if cfg.dry_run:
        for r in runs:
            why = f", {stale_reason(r.changes)}" if r.changes else ""
            print(f"[spread] {r.kernel} seed {r.seed}: {'train' if r in to_launch else 'collect'} ({r.run_dir}{why})")
            if r in to_launch:
                env = " ".join(f"{a}={b}" for a, b in KERNELS[r.kernel].items())
                print("  " + (env + " " if env else "") + shlex.join(fit_command(cfg, r)))
        return 0
    probe_path = root / "probe.json"
    probe: Dict[str, dict] = _read_json(probe_path) or {}
    if cfg.probe and (cfg.probe_only or to_launch or not probe):
        probe = probe_kernels(cfg)
        atomic_write_text(probe_path, json.dumps(probe, indent=1))
    if cfg.probe_only:
        return 0 if all("error" not in v for v in probe.values()) else 1
    for r in to_launch:
        if r.changes and cfg.launch == "missing":
            print(f"[spread] {r.kernel} seed {r.seed}: {stale_reason(r.changes)}: retraining")
    try:
        if cfg.parallel > 1 and len(to_launch) > 1:
            run_parallel(lambda r: train(cfg, r), to_launch, cfg.parallel)  # each run is its own process group
        else:
            for r in to_launch:
                train(cfg, r)
    except KeyboardInterrupt:
        print("affordvla.spread: interrupted", file=sys.stderr)
        return 130
    runs = [stale(cfg, r) if r in to_launch else r for r in runs]  # the retrained runs: the current config
    if cfg.rescore:
        for r in runs:
            rescore(cfg, r, sim, trials)
    runs = [collect(r, sim, trials, cfg.rescore) for r in runs]
    meta = {"cpu": cpu_model(), "torch": torch.__version__, "threads": torch.get_num_threads(), "commit": git_commit(),
            "sim": sim, "trials": trials, "date": time.strftime("%Y-%m-%d %H:%M")}
    md = render(cfg, runs, probe, meta)
    payload = {"experiment": cfg.experiment, "name": cfg.name, "overrides": list(cfg.overrides),
               "rescore": list(cfg.rescore), "note": cfg.note, **meta,
               "probe": probe, "runs": [r.to_dict() for r in runs], "summary": summary(runs)}
    stem = "spread" + (f"_{rescore_tag(cfg.rescore)}" if cfg.rescore else "")
    atomic_write_text(root / f"{stem}.md", md)
    atomic_write_text(root / f"{stem}.json", json.dumps(payload, indent=1))
    if cfg.copy_to:
        dest = Path(cfg.copy_to)
        atomic_write_text(dest / f"{stem}.md", md)
        atomic_write_text(dest / f"{stem}.json", json.dumps(payload, indent=1))
    print(md)
    print(f"[spread] wrote {root / f'{stem}.md'}, {root / f'{stem}.json'}" + (f" (and in {cfg.copy_to})" if cfg.copy_to else ""))
    return 0 if all(r.status == "ok" for r in runs) else 1


COMMAND = cli.Command("spread", SpreadConfig, __doc__, parser=lambda argv: parse_args(argv), passthrough="overrides",
                      epilog=lambda: "kernel paths: " + "; ".join(
                          f"{k} ({' '.join(f'{a}={b}' for a, b in v.items()) or 'no switch'})" for k, v in KERNELS.items()),
                      body=_spread)
main = COMMAND.main


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    sys.exit(main())

"""``python -m affordvla.sweep FILE.sweep.yaml [dry_run=true] [max_runs=N] [preset=NAME] [-- FIT_OVERRIDE ...]``

Runs a wandb sweep file's grid offline, without a wandb server: the file is checked, the grid is
expanded in the order wandb's grid search uses (parameters sorted by name, the last name varying
fastest, constants (``value:``) included), and each run is started, one after the other, as
exactly the command a ``wandb agent`` would start: the sweep's ``command`` (default
``${env} ${interpreter} ${program} ${args}``) with

- ``${env}`` -> ``/usr/bin/env``, ``${interpreter}`` -> ``python``, ``${program}`` -> ``program``,
- ``${args}`` -> ``--key=value``, ``${args_no_hyphens}`` -> ``key=value`` (Hydra style),
  ``${args_no_equals}`` -> ``--key value``, ``${args_no_boolean_flags}``, ``${args_json}``,
  ``${args_json_file}``, ``${args_append_hydra}`` -> ``+key=value``, ``${args_override_hydra}`` -> ``++key=value``,
- ``${envvar:NAME}`` inside an argument -> the environment variable (its name when unset),

each ``key=value`` written as wandb writes it (``f"{key}={value}"``). ``python`` is looked up on
PATH as under an agent started in an activated venv: the folder of the interpreter running this
module is put first on the runs' PATH.

Options (``key=value``; ``--help`` lists them); every argument after ``--`` is a Hydra override
appended to every run, after the sweep's own arguments, so they win; ``dry_run=true`` prints the commands and runs nothing;
``max_runs=N`` stops after N runs (the sweep's ``run_cap`` applies too); ``preset=NAME`` appends
an ablation preset's scale (``scale=<scale>``) and row extras (``configs/ablate/NAME.yaml``, see
:mod:`affordvla.ablate`) for each run's ``experiment`` (not its sim evaluation: that is ``affordvla.ablate``'s job). Failed runs are reported and the sweep goes on; the summary lists
every run's exit code. Exit status: 0 all runs succeeded, 1 some failed, 2 invalid sweep file or
arguments (before anything runs).

Only ``method: grid`` runs offline: ``random`` and ``bayes`` draw runs from a wandb server's
controller (``wandb sweep FILE`` then ``wandb agent ENTITY/PROJECT/ID``).
"""
from __future__ import annotations

import itertools
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, List, Optional, Sequence

import yaml

from affordvla import cli
from affordvla.errors import ConfigError

#: top-level keys of a wandb sweep configuration (wandb's sweep config schema)
SWEEP_KEYS = ("apiVersion", "kind", "controller", "description", "program", "job", "image_uri", "entity", "project",
              "method", "command", "name", "run_cap", "metric", "metrics", "scheduler", "early_terminate", "parameters")
METHODS = ("grid", "random", "bayes", "custom")
DEFAULT_COMMAND = ("${env}", "${interpreter}", "${program}", "${args}")
MACROS = ("env", "interpreter", "program", "args", "args_no_hyphens", "args_no_equals", "args_no_boolean_flags",
          "args_json", "args_json_file", "args_append_hydra", "args_override_hydra")


@dataclass
class Sweep:
    path: Path
    config: dict[str, Any]
    command: list[str]
    program: str | None
    runs: list[dict[str, Any]]  # one ordered {parameter: value} per run, in wandb's grid order


@dataclass
class RunOutcome:
    index: int
    params: dict[str, Any]
    command: list[str]
    returncode: int | None = None
    wall_s: float = 0.0
    error: str = ""

    @property
    def ok(self) -> bool:
        return self.returncode == 0


def _err(path: Path, key: str, msg: str) -> ConfigError:
    return ConfigError(f"{path}: {key}: {msg}")


def _is_macro(chunk: str) -> bool:
    return chunk.startswith("${") and chunk.endswith("}") and not chunk.startswith("${envvar:")


def load_sweep(path: str | Path) -> Sweep:
    """Read and check a sweep file; the grid is expanded. :class:`ConfigError` names file and key."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such sweep file")
    try:
        cfg = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"{path}: a sweep file is a mapping of wandb sweep keys, got {type(cfg).__name__}")
    unknown = [k for k in cfg if k not in SWEEP_KEYS]
    if unknown:
        raise _err(path, ", ".join(map(str, unknown)), f"unknown top-level key(s); a wandb sweep file has: {', '.join(SWEEP_KEYS)}")
    method = cfg.get("method")
    if method is None:
        raise _err(path, "method", "missing; the offline runner needs method: grid")
    if method in ("random", "bayes", "custom"):
        raise _err(path, "method", f"method: {method} draws its runs from a wandb server's sweep controller "
                                   "(wandb sweep FILE, then wandb agent ENTITY/PROJECT/ID); the offline runner expands "
                                   "method: grid only")
    if method != "grid":
        raise _err(path, "method", f"{method!r} is not a wandb sweep method ({', '.join(METHODS)}); use grid")
    params = cfg.get("parameters")
    if not isinstance(params, dict) or not params:
        raise _err(path, "parameters", "missing or empty; give each swept key a list of values, e.g. "
                                       "parameters: {seed: {values: [0, 1, 2]}}")
    axes: list[tuple[str, list[Any]]] = []
    for name in sorted(params):  # wandb's grid orders the parameters by name
        spec = params[name]
        key = f"parameters.{name}"
        if not isinstance(spec, dict):
            raise _err(path, key, f"must be a mapping with values: [...] (or value: X), got {spec!r}")
        if "parameters" in spec:
            raise _err(path, key, "nested parameters are not supported by the offline runner; use a dotted name, "
                                  "e.g. optim.lr_rest")
        if "values" in spec:
            values = spec["values"]
            if not isinstance(values, list) or not values:
                raise _err(path, f"{key}.values", f"must be a non-empty list, got {values!r}")
            extra = [k for k in spec if k not in ("values", "distribution")]
            if extra or spec.get("distribution", "categorical") != "categorical":
                raise _err(path, key, f"a grid parameter has values (and optionally distribution: categorical); "
                                      f"got keys {sorted(spec)}")
            axes.append((str(name), list(values)))
        elif "value" in spec:
            axes.append((str(name), [spec["value"]]))
        else:
            raise _err(path, key, f"has no values: the offline grid needs a list (values: [...]) or a constant "
                                  f"(value: X); got keys {sorted(spec)} (distributions need a wandb server)")
    command = cfg.get("command", list(DEFAULT_COMMAND))
    if not isinstance(command, list) or not command or not all(isinstance(c, (str, int, float)) for c in command):
        raise _err(path, "command", f"must be a non-empty list of strings, got {command!r}")
    command = [str(c) for c in command]
    if "${args_no_hyphens}" not in command:
        raise _err(path, "command", "lacks ${args_no_hyphens}: affordvla.fit takes Hydra key=value overrides "
                                    "(wandb's ${args} would pass --key=value)")
    for c in command:
        if _is_macro(c) and c[2:-1] not in MACROS:
            raise _err(path, "command", f"unknown macro {c} (wandb's agent would drop it); known: "
                                        f"{', '.join('${' + m + '}' for m in MACROS)}")
    program = cfg.get("program")
    if "${program}" in command and not isinstance(program, str):
        raise _err(path, "program", "the command uses ${program} but program is missing (e.g. program: affordvla.fit)")
    run_cap = cfg.get("run_cap")
    if run_cap is not None and (isinstance(run_cap, bool) or not isinstance(run_cap, int) or run_cap < 1):
        raise _err(path, "run_cap", f"must be a positive integer, got {run_cap!r}")
    names = [n for n, _ in axes]
    if "experiment" in names:
        # lazy: config.store imports Hydra (+85 ms), over 40% of `sweep --help` (0.17 s)
        from affordvla.config.store import experiment_files

        known = experiment_files()
        for v in dict(axes)["experiment"]:
            if str(v) not in known:
                raise _err(path, "parameters.experiment.values",
                           f"no experiment {v!r} in experiments/ or ablations/; known: {', '.join(sorted(known))}")
    runs = [dict(zip(names, combo)) for combo in itertools.product(*(vals for _, vals in axes))]
    if run_cap is not None:
        runs = runs[:run_cap]
    return Sweep(path, cfg, command, program, runs)


def macro_values(params: dict[str, Any], program: str | None, json_file: str | None = None) -> dict[str, list[str]]:
    """What each whole-argument macro becomes for one run (as wandb's agent fills them in)."""
    pairs = [(k, v) for k, v in params.items()]
    return {
        "env": ["/usr/bin/env"],
        "interpreter": ["python"],
        "program": [program] if program else [],
        "args": [f"--{k}={v}" for k, v in pairs],
        "args_no_hyphens": [f"{k}={v}" for k, v in pairs],
        "args_no_equals": [x for k, v in pairs for x in (f"--{k}", str(v))],
        "args_no_boolean_flags": [(f"--{k}" if v else None) if isinstance(v, bool) else f"--{k}={v}" for k, v in pairs],
        "args_json": [json.dumps(dict(pairs))],
        "args_json_file": [json_file] if json_file else [],
        "args_append_hydra": [f"+{k}={v}" for k, v in pairs],
        "args_override_hydra": [f"++{k}={v}" for k, v in pairs],
    }


def _envvars(chunk: str) -> str:
    import re

    return re.sub(r"\$\{envvar:([A-Z0-9_]*)\}", lambda m: os.environ.get(m.group(1), m.group(1)), chunk)


def run_command(sweep: Sweep, params: dict[str, Any], extra: Sequence[str] = (), json_file: str | None = None) -> list[str]:
    """The argv of one run: the sweep's command with the macros filled in, then ``extra``."""
    values = macro_values(params, sweep.program, json_file)
    argv: list[str] = []
    for chunk in sweep.command:
        chunk = _envvars(chunk)
        if _is_macro(chunk):
            argv += [x for x in values.get(chunk[2:-1], []) if x is not None]
        else:
            argv.append(chunk)
    return argv + list(extra)


def child_env() -> dict[str, str]:
    """The runs' environment: ours, with this interpreter's folder first on PATH (``python`` = this venv's)."""
    env = dict(os.environ)
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + (os.pathsep + env["PATH"] if env.get("PATH") else "")
    return env


@dataclass
class SweepArgs:
    sweep: str = cli.option(help="the wandb sweep file (FILE.sweep.yaml; also accepted as the first bare argument)")
    dry_run: bool = cli.option(False, "print the commands and run nothing")
    max_runs: Optional[int] = cli.option(None, "stop after N runs (the sweep's run_cap applies too; null: the whole grid)")
    preset: Optional[str] = cli.option(None, "append the scale and row extras of configs/ablate/<preset>.yaml for each run's experiment")
    overrides: List[str] = cli.option(help="fit overrides appended to every run after the sweep's own arguments "
                                           "(also: every argument after --)", default_factory=list)

    @property
    def path(self) -> Path:
        return Path(self.sweep)


def parse_args(argv: Sequence[str]) -> SweepArgs:
    args: SweepArgs = cli.parse_config(SweepArgs, argv, positional="sweep", passthrough="overrides")
    if args.max_runs is not None and args.max_runs < 1:
        raise ConfigError(f"max_runs={args.max_runs}: expected a positive integer (or null: the whole grid)")
    for o in args.overrides:
        if "=" not in o:
            raise ConfigError(f"overrides entry {o!r} is not key=value")
    return args


def plan(args: SweepArgs) -> tuple[Sweep, list[tuple[dict[str, Any], list[str]]]]:
    """The sweep and each run's (parameters, argv), after max_runs; raises :class:`ConfigError`."""
    sweep = load_sweep(args.path)
    runs = sweep.runs[: args.max_runs] if args.max_runs else sweep.runs
    preset = None
    if args.preset is not None:
        # lazy: ablation.ablate (reporting.tables) costs +70 ms, over 40% of `sweep --help` (0.17 s)
        from affordvla.ablation.ablate import load_preset

        try:
            preset = load_preset(args.preset)
        except ConfigError as exc:
            raise ConfigError(f"preset={args.preset}: {exc}") from None
    out = []
    for params in runs:
        extra = list(args.overrides)
        if preset is not None:
            if "experiment" not in params:
                raise ConfigError(f"{args.path}: preset= needs an experiment parameter in the sweep")
            # lazy: as load_preset above (+70 ms on `sweep --help`, 0.17 s)
            from affordvla.ablation.ablate import preset_overrides

            extra = preset_overrides(preset, str(params["experiment"])) + extra
        out.append((params, run_command(sweep, params, extra, json_file="<args.json>")))
    return sweep, out


def _describe(params: dict[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in params.items())


def execute(sweep: Sweep, runs: list[tuple[dict[str, Any], list[str]]], dry_run: bool = False, log=print) -> list[RunOutcome]:
    outcomes: list[RunOutcome] = []
    total = len(runs)
    log(f"[sweep] {sweep.path}: {total} run(s) of {len(sweep.runs)} in the grid ({'dry run' if dry_run else 'running'})")
    env = child_env()
    for i, (params, argv) in enumerate(runs, 1):
        outcome = RunOutcome(i, params, argv)
        log(f"[sweep] run {i}/{total}: {shlex.join(argv)}")
        if dry_run:
            outcomes.append(outcome)
            continue
        json_path = None
        if "<args.json>" in argv:  # ${args_json_file}: the agent writes the run's parameters to a file
            fd, json_path = tempfile.mkstemp(prefix="sweep-args-", suffix=".json")
            with os.fdopen(fd, "w") as fh:
                fh.write(json.dumps(params))
            argv = [json_path if a == "<args.json>" else a for a in argv]
            outcome.command = argv
        t0 = time.perf_counter()
        try:
            outcome.returncode = subprocess.call(argv, env=env)
        except OSError as exc:
            outcome.returncode, outcome.error = 127, str(exc)
        finally:
            if json_path:
                Path(json_path).unlink(missing_ok=True)
        outcome.wall_s = time.perf_counter() - t0
        status = "ok" if outcome.ok else f"FAILED (exit {outcome.returncode}{': ' + outcome.error if outcome.error else ''})"
        log(f"[sweep] run {i}/{total} {status} in {outcome.wall_s:.1f}s: {_describe(params)}")
        outcomes.append(outcome)
    return outcomes


def summary(outcomes: list[RunOutcome]) -> str:
    lines = ["[sweep] summary:", "| run | parameters | exit | wall s |", "|---:|---|---:|---:|"]
    for o in outcomes:
        rc = "—" if o.returncode is None else str(o.returncode)
        lines.append(f"| {o.index} | {_describe(o.params)} | {rc} | {o.wall_s:.1f} |")
    failed = [o for o in outcomes if o.returncode not in (None, 0)]
    ran = [o for o in outcomes if o.returncode is not None]
    lines.append(f"[sweep] {len(ran) - len(failed)}/{len(ran)} run(s) succeeded" + (f"; failed: runs {', '.join(str(o.index) for o in failed)}" if failed else ""))
    return "\n".join(lines)


def _sweep(args: SweepArgs) -> int:
    sweep, runs = plan(args)
    try:
        outcomes = execute(sweep, runs, dry_run=args.dry_run)
    except KeyboardInterrupt:
        print("[sweep] interrupted", file=sys.stderr)
        return 130
    if args.dry_run:
        return 0
    print(summary(outcomes))
    return 0 if all(o.ok for o in outcomes) else 1


COMMAND = cli.Command("sweep", SweepArgs, __doc__, parser=parse_args, passthrough="overrides", body=_sweep)
main = COMMAND.main


if __name__ == "__main__":
    sys.exit(main())

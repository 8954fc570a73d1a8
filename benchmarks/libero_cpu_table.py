"""The LIBERO-at-CPU-scale integration table from finished runs, wherever they live.

``make reproduce-libero-cpu`` runs every row through ``affordvla.ablate``, which writes the table
itself. This script is for the runs that exist when the whole table has not been run: ablate's run
folders, and runs trained by ``affordvla.fit`` directly whose report was committed (a folder with
the evaluation's ``results.json`` and the run's ``metrics.json``). It renders the same table and
figure as ablate (pooled success, 95% Wilson intervals, the paper's LIBERO numbers beside them)
plus the per-task success of every run, and writes them with the inputs' paths::

    .venv/bin/python -m benchmarks.libero_cpu_table out=benchmarks/results/reproduce_libero_cpu/spatial \\
        runs=[ablation_afford_vla:0:benchmarks/results/libero_cpu/spatial_afford_vla_seed0,\\
              ablation_no_affordance:0:runs/ablate_libero_spatial/integration_cpu/ablation_no_affordance/seed0]

Each entry is ``EXPERIMENT:SEED:FOLDER``, or ``EXPERIMENT@VARIANT:SEED:FOLDER`` for a run of the row's
experiment trained with overrides (a schedule study: ``ablation_afford_vla@warmup168``). Variants
stay out of the paper's table; ``runs.md`` lists every group (row or variant) with its schedule as
the run's ``phases.json`` recorded it, its training time, pooled success and 95% interval, and
``per_task.md`` names them. A run folder's result is the training callback's
evaluation of its final checkpoint (as ablate collects it); every run must be evaluated on the same
sim with the same episodes per task, or the script stops and names the run that differs.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, List

from affordvla import cli
from affordvla.ablation.ablate import Job, _metrics, _read_json, _sim_from_result, callback_result
from affordvla.errors import ConfigError
from affordvla.reporting.figures import ablation_figure
from affordvla.reporting.tables import ABLATIONS, SeedResult, ablation_table
from affordvla.utils.io import atomic_write_text
from affordvla.utils.stats import wilson_interval


@dataclass
class TableArgs:
    #: the finished runs, each ``EXPERIMENT:SEED:FOLDER`` (a run folder, or a folder holding results.json + metrics.json)
    runs: List[str] = field(default_factory=list)
    #: folder the table, figure, per-task table and results.json are written to
    out: str = "benchmarks/results/reproduce_libero_cpu/spatial"
    #: the ablation table (affordvla/reporting/published/ablations.yaml)
    table: str = "integration_cpu"
    #: the sim every run was evaluated on
    sim: str = "libero"
    #: episodes per task of every run's evaluation
    trials: int = 10
    #: the caption's setting
    setting: str = "cpu_libero preset (LIBERO-Spatial, official init states 0..9 of each task)"


def _load(entry: str, sim: str, trials: int) -> tuple[str, SeedResult, dict[str, Any]]:
    try:
        name, seed, folder = entry.split(":", 2)
        seed_n = int(seed)
        experiment, _, variant = name.partition("@")
        if "@" in name and not variant:
            raise ValueError
    except ValueError:
        raise ConfigError(f"runs entry {entry!r}: expected EXPERIMENT:SEED:FOLDER or EXPERIMENT@VARIANT:SEED:FOLDER") from None
    path = Path(folder)
    job = Job(experiment, seed_n, path)
    got = callback_result(job, sim, trials)
    if got is not None:
        succ, eps, res_path = got
    else:
        res_path = str(path / "results.json")
        found = _sim_from_result(_read_json(Path(res_path)), sim, trials)
        if found is None:
            raise ConfigError(f"runs entry {entry!r}: neither {path}/sim_eval/results.jsonl nor {res_path} holds a "
                              f"finished {sim} evaluation with trials={trials}")
        succ, eps = found
    if not (path / "metrics.json").is_file():
        raise ConfigError(f"runs entry {entry!r}: {path / 'metrics.json'} is missing (the run's final metrics)")
    res = SeedResult(seed=seed_n, train="ok", sim="ok", successes=succ, episodes=eps, metrics=_metrics(job),
                     run_dir=str(path))
    return name, res, _read_json(Path(res_path)) or {}


def _schedule(run_dir: str) -> tuple[str, float | None]:
    """The stages a run trained (from its phases.json) as "name a-b, ...", and its training seconds."""
    phases = _read_json(Path(run_dir) / "phases.json") or {}
    stages = [phases[k] for k in sorted(phases) if k.startswith("stage") and isinstance(phases[k], dict)]
    text = ", ".join(f"{st.get('name', '?')} {st['steps'][0]}-{st['steps'][1]}" for st in stages if st.get("steps"))
    return text or "—", (phases.get("train") or {}).get("seconds")


def runs_table(groups: dict[str, list[SeedResult]]) -> str:
    """Markdown: one line per row or variant: schedule, pooled success [95% CI], per seed, mean and min."""
    lines = ["| run group | schedule (steps) | training s per seed | pooled success [95% CI] | per seed | mean, min |",
             "|---|---|---|---|---|---|"]
    for name, seeds in groups.items():
        scheds = {_schedule(r.run_dir)[0] for r in seeds}
        secs = ", ".join(f"{s:.0f}" if s else "—" for s in (_schedule(r.run_dir)[1] for r in seeds))
        k = sum(r.successes or 0 for r in seeds)
        n = sum(r.episodes or 0 for r in seeds)
        lo, hi = wilson_interval(k, n)
        rates = [100.0 * (r.successes or 0) / r.episodes for r in seeds if r.episodes]
        per_seed = ", ".join(f"s{r.seed}: {r.successes}/{r.episodes}" for r in seeds)
        lines.append(f"| {name} | {'; '.join(sorted(scheds))} | {secs} | **{k}/{n} = {100 * k / n:.1f}%** "
                     f"[{100 * lo:.1f}, {100 * hi:.1f}] | {per_seed} | {sum(rates) / len(rates):.1f}, {min(rates):.1f} |")
    return "\n".join(lines) + "\n"


def per_task_table(loaded: list[tuple[str, SeedResult, dict[str, Any]]]) -> str:
    """Markdown: one row per task, one column per run (successes/episodes)."""
    names = [f"{name} seed {res.seed}" for name, res, _ in loaded]
    tasks: dict[str, str] = {}
    for _, _, raw in loaded:
        for key, t in sorted((raw.get("per_task") or {}).items()):
            tasks.setdefault(key, str(t.get("instruction", "")))
    lines = ["| task | instruction | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for key, instruction in tasks.items():
        cells = []
        for _, _, raw in loaded:
            t = (raw.get("per_task") or {}).get(key)
            cells.append(f"{t['successes']}/{t['n']}" if t else "—")
        lines.append(f"| {key} | {instruction} | " + " | ".join(cells) + " |")
    totals = []
    for _, res, _ in loaded:
        lo, hi = wilson_interval(res.successes, res.episodes)
        totals.append(f"**{res.successes}/{res.episodes}** [{100 * lo:.1f}-{100 * hi:.1f}]")
    lines.append("| all | (95% Wilson interval) | " + " | ".join(totals) + " |")
    outcomes = [(raw.get("outcomes") or {}) for _, _, raw in loaded]
    classes = list(dict.fromkeys(c for oc in outcomes for c in (oc.get("counts") or {})))
    if classes:  # evaluations since affordvla_sim/outcomes.py; older ones show "—"
        lines += ["", "| outcome | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for c in classes:
            lines.append(f"| {c} | " + " | ".join(str((oc.get("counts") or {}).get(c, 0)) if oc else "—"
                                                  for oc in outcomes) + " |")
        lines.append("| closed nearest another object / closed | " + " | ".join(
            f"{oc['closed_nearest_to_another_object']}/{oc['closed']}" if oc.get("closed") else "—" for oc in outcomes) + " |")
    return "\n".join(lines) + "\n"


def build(args: TableArgs) -> int:
    if args.table not in ABLATIONS:
        raise ConfigError(f"table={args.table!r}: valid: {', '.join(sorted(ABLATIONS))}")
    if not args.runs:
        raise ConfigError("runs=[...] is empty: name at least one EXPERIMENT:SEED:FOLDER")
    loaded = [_load(e, args.sim, args.trials) for e in args.runs]
    results: dict[str, list[SeedResult]] = {}
    groups: dict[str, list[SeedResult]] = {}
    for name, res, _ in loaded:
        exp = name.partition("@")[0]
        try:
            ABLATIONS[args.table].row(exp)
        except KeyError as exc:
            raise ConfigError(f"runs entry {name!r}: {exc.args[0]}") from None
        groups.setdefault(name, []).append(res)
        if "@" not in name:
            results.setdefault(exp, []).append(res)
    out = Path(args.out)
    setting = f"{args.setting}; seeds " + ", ".join(f"{e}: {[r.seed for r in v]}" for e, v in results.items())
    atomic_write_text(out / "table.md", ablation_table(args.table, results, "markdown", sim=args.sim, setting=setting))
    atomic_write_text(out / "table.tex", ablation_table(args.table, results, "latex", sim=args.sim, setting=setting))
    atomic_write_text(out / "per_task.md", per_task_table(loaded))
    atomic_write_text(out / "runs.md", runs_table(groups))
    payload = {"table": args.table, "sim": args.sim, "trials": args.trials, "inputs": list(args.runs),
               "rows": {k: [r.to_dict() for r in v] for k, v in results.items()},
               "variants": {k: [r.to_dict() for r in v] for k, v in groups.items() if "@" in k}}
    atomic_write_text(out / "results.json", json.dumps(payload, indent=1))
    if not ablation_figure(ABLATIONS[args.table], results, out / "figure.png", sim=args.sim, setting=setting):
        (out / "figure.png").unlink(missing_ok=True)
    print((out / "table.md").read_text())
    print((out / "per_task.md").read_text())
    print((out / "runs.md").read_text())
    print(f"wrote {out}/table.md, table.tex, per_task.md, runs.md, results.json, figure.png")
    return 0


class _Script(cli.Command):
    @property
    def prog(self) -> str:
        return "benchmarks.libero_cpu_table"


COMMAND = _Script("libero_cpu_table", TableArgs, __doc__, body=build)

if __name__ == "__main__":
    sys.exit(COMMAND.main())

"""What a sim benchmark owns in an evaluation: the keys it reads, its episode plan, the protocol
facts it records, and the columns and table of the paper it reports into.

``python -m affordvla.evaluate`` asks :func:`benchmark_for` (``evaluate``'s ``task``) for one and
calls it in this order: :meth:`Benchmark.plan` (checks the benchmark's keys, no simulator),
:meth:`~Benchmark.run_name`, :meth:`~Benchmark.episodes`, :meth:`~Benchmark.protocol_info` and
:meth:`~Benchmark.plan_info`, then, once the episodes ran, :meth:`~Benchmark.entries` (also when shards
are merged) and :meth:`~Benchmark.tables`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from affordvla.errors import ConfigError
from affordvla.registry import Registry
from affordvla.utils.io import atomic_write_text

#: the evaluate keys that select a benchmark's episodes; a benchmark names those it reads
PLAN_KEYS = ("suite", "tasks", "categories", "tasks_per_category", "classification")


class Benchmark:
    """A single-task sim (pick_cube, ManiSkill's PickCube): ``trials`` episodes, episode i drawing
    its scene with ``seed + i``; no paper table. Suite benchmarks override the parts they own."""

    #: the evaluate keys of :data:`PLAN_KEYS` this benchmark reads (the others must stay unset)
    plan_keys: ClassVar[tuple[str, ...]] = ()
    #: the report keys :meth:`entries` writes (a merge of shards recomputes them)
    report_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, task: str) -> None:
        self.task = task

    # ------------------------------------------------------------------ before any episode
    def check_keys(self, cfg) -> None:
        set_keys = [k for k in PLAN_KEYS if k not in self.plan_keys and cfg.get(k) is not None]
        if set_keys:
            owners = [n for n in BENCHMARKS.names() if set(set_keys) & set(BENCHMARKS.get(n).plan_keys)]
            verb = "is" if len(set_keys) == 1 else "are"
            raise ConfigError(f"{'=, '.join(set_keys)}= {verb} for {' / '.join(f'sim={o}' for o in owners) or 'suite sims'}; "
                              f"task {self.task!r} has none")

    def plan(self, cfg) -> Any:
        """The benchmark's episode selection from ``cfg`` (checked; raises ConfigError), or None."""
        self.check_keys(cfg)
        return None

    def run_name(self, cfg, plan: Any) -> str:
        return str(cfg.sim)

    def episodes(self, cfg, plan: Any, spec: dict[str, Any], python: Path) -> list[dict[str, Any]]:
        """Every episode of the evaluation, in order, each with ``id`` and ``seed``. A task class
        that lists its own episodes (``plan_episodes``: SimplerEnv's scenes per env) is asked."""
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks import TASKS

        planner = getattr(TASKS[self.task][1], "plan_episodes", None)
        if planner is not None:
            return planner(spec, cfg.trials, int(cfg.seed), max_steps=cfg.max_steps)
        return [{"id": i, "seed": int(cfg.seed) + i} for i in range(cfg.trials)]

    def protocol_info(self, cfg, plan: Any, episodes: list[dict[str, Any]]) -> dict[str, Any]:
        """Facts of the protocol as run, recorded in results.json (e.g. the horizon per suite)."""
        if any("max_steps" in e for e in episodes):  # a task's own plan: the horizon per env
            return {"max_steps_used": {str(e.get("env_id", self.task)): int(e["max_steps"]) for e in episodes}}
        return {}

    def plan_info(self, cfg, plan: Any) -> dict[str, Any]:
        return {}

    # ------------------------------------------------------------------ after the episodes
    def entries(self, summary: dict[str, Any], episodes: list[dict], results: dict[int, dict]) -> dict[str, Any]:
        """The paper-table entries this evaluation contributes (``affordvla.tables`` renders them)."""
        return {}

    def tables(self, report: dict[str, Any], fmt: str) -> list[str]:
        """Our row under the paper's, in ``fmt`` (markdown or latex), from the report's entries."""
        return []


BENCHMARKS: Registry[Benchmark] = Registry("benchmark")


def benchmark_for(task: str) -> Benchmark:
    """The benchmark of a sim task (affordvla_sim's task name); single-task sims share the base."""
    cls = BENCHMARKS.get(task) if task in BENCHMARKS.names() else Benchmark
    return cls(task)


def suite_horizons(cfg, suites: list[str]) -> dict[str, int]:
    """``max_steps`` per suite: the command line's, else the protocol's ``max_steps_per_suite``."""
    per_suite = dict(cfg.protocol.max_steps_per_suite)
    steps = {}
    for s in suites:
        if cfg.max_steps is None and s not in per_suite:
            raise ConfigError(f"protocol.max_steps_per_suite has no entry for {s} (has {sorted(per_suite)}); "
                              f"set protocol.max_steps_per_suite.{s}=N or max_steps=N")
        steps[s] = int(cfg.max_steps if cfg.max_steps is not None else per_suite[s])
    return steps


def write_tables(out: Path, report: dict[str, Any]) -> None:
    """``table.md`` and ``table.tex`` beside results.json: our row under the paper's, as the
    report's benchmark renders it (LIBERO, SimplerEnv, LIBERO-Plus; none for single-task sims)."""
    bench = benchmark_for(str(report.get("task")))
    for fmt, name in (("markdown", "table.md"), ("latex", "table.tex")):
        parts = bench.tables(report, fmt)
        if parts:
            atomic_write_text(out / name, "\n".join(parts))

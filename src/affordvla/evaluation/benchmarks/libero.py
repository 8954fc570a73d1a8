"""LIBERO (``sim=libero``): suites x tasks x the suites' fixed init states, the horizon per suite,
and the paper's LIBERO table (spatial, object, goal, long)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from affordvla.errors import ConfigError
from affordvla.evaluation.benchmarks.base import BENCHMARKS, Benchmark, suite_horizons

#: the paper's LIBERO columns, by suite
COLUMNS = {"libero_spatial": "spatial", "libero_object": "object", "libero_goal": "goal", "libero_10": "long"}

#: (suite, task ids, max_steps) per suite, in order
SuitePlan = list[tuple[str, list[int], int]]


@BENCHMARKS.register("libero")
class LiberoBenchmark(Benchmark):
    plan_keys = ("suite", "tasks")
    report_keys = ("libero",)

    def plan(self, cfg) -> SuitePlan:
        self.check_keys(cfg)
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks.libero import INIT_STATES_PER_TASK, SUITES, resolve_suites

        suite = OmegaConf.to_container(cfg.suite) if OmegaConf.is_config(cfg.suite) else cfg.suite
        try:
            suites = resolve_suites(suite)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if cfg.trials > INIT_STATES_PER_TASK:
            raise ConfigError(f"trials={cfg.trials}: LIBERO has {INIT_STATES_PER_TASK} fixed init states per task")
        horizons = suite_horizons(cfg, suites)
        plan = []
        for s in suites:
            tasks = list(range(SUITES[s])) if cfg.tasks is None else [int(t) for t in cfg.tasks]
            bad = [t for t in tasks if not 0 <= t < SUITES[s]]
            if bad or not tasks:
                raise ConfigError(f"tasks={list(cfg.tasks or [])}: {s} has tasks 0..{SUITES[s] - 1}")
            plan.append((s, tasks, horizons[s]))
        return plan

    def run_name(self, cfg, plan: SuitePlan) -> str:
        return f"{cfg.sim}-{'+'.join(s.replace('libero_', '') for s, _, _ in plan)}"

    def episodes(self, cfg, plan: SuitePlan, spec: dict[str, Any], python: Path) -> list[dict[str, Any]]:
        """Suite, task, init state i (the suite's fixed init states; the seed is its index)."""
        episodes = [{"suite": s, "task_id": t, "init_state": i, "seed": i, "max_steps": ms}
                    for s, tasks, ms in plan for t in tasks for i in range(cfg.trials)]
        for n, e in enumerate(episodes):
            e["id"] = n
        return episodes

    def protocol_info(self, cfg, plan: SuitePlan, episodes: list[dict[str, Any]]) -> dict[str, Any]:
        return {"max_steps_used": {s: ms for s, _, ms in plan}}

    def entries(self, summary: dict[str, Any], episodes: list[dict], results: dict[int, dict]) -> dict[str, Any]:
        per_suite = summary.get("per_suite") or {}
        return {"libero": {COLUMNS[k]: v for k, v in per_suite.items() if k in COLUMNS}}

    def tables(self, report: dict[str, Any], fmt: str) -> list[str]:
        # lazy: reporting.tables costs ~50 ms, over 10% of `evaluate --help` (~0.3 s), which renders no table
        from affordvla.reporting.tables import libero_table

        return [libero_table(report["libero"], fmt=fmt)] if report.get("libero") else []

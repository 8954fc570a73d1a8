"""LIBERO-Plus (``sim=libero_plus``, in the LIBERO venv): tasks chosen per perturbation category
from upstream's classification, each run once from init state 0, and the paper's LIBERO-Plus table
(one column per category, assets that are missing reported with the command that fetches them)."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from affordvla.config.store import project_root
from affordvla.errors import ConfigError
from affordvla.evaluation.benchmarks.base import BENCHMARKS, Benchmark, suite_horizons
from affordvla.simulation.workers import sim_env


def _listify(value: Any) -> Any:
    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


def _pick(value: Any, every: tuple[str, ...], kind: str) -> list[str]:
    """``all``, one name or a list of names -> the names in order, each once; unknown ones fail."""
    value = _listify(value) if value is not None else "all"
    expanded = [x for n in ([value] if isinstance(value, str) else value) for x in (every if n == "all" else (n,))]
    unknown = [x for x in expanded if x not in every]
    if unknown:
        plural = "categories" if kind == "category" else f"{kind}s"
        raise ConfigError(f"unknown LIBERO-Plus {kind} {unknown[0]!r}; {plural}: {', '.join(every)} (or all)")
    return list(dict.fromkeys(expanded))


def select_plus_tasks(catalogue: list[dict], plan: dict[str, Any], per_category: int | None) -> list[dict]:
    """Per category (in ``plan`` order), its tasks of the chosen suites taken round-robin over the
    suites (suite order, then task order 0 within each), the first ``per_category`` (None: all)."""
    chosen = []
    for cat in plan["categories"]:
        by_suite = [[t for t in catalogue if t["suite"] == s and t["category"] == cat] for s in plan["suites"]]
        order = [t for group in zip(*[g + [None] * (max(map(len, by_suite)) - len(g)) for g in by_suite])
                 for t in group if t is not None]
        chosen += order if per_category is None else order[:per_category]
    return chosen


def plus_catalogue(python: Path, classification: str | None) -> dict[str, Any]:
    """The LIBERO-Plus task list with categories, from the installed package (in the LIBERO venv)."""
    # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
    from affordvla_sim.tasks.libero_plus import resolve_classification

    path = resolve_classification(classification, project_root())
    code = ("import sys; from affordvla_sim.tasks.libero_plus import main; "
            f"sys.exit(main(['catalogue'{', ' + repr(str(path)) if path else ''}]))")
    proc = subprocess.run([str(python), "-c", code], env=sim_env(), capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise ConfigError(f"LIBERO-Plus task list failed ({python}): {proc.stderr.strip()[-1500:]} "
                          "(run `bash tools/setup_libero_venv.sh`)")
    return json.loads(proc.stdout)


@BENCHMARKS.register("libero_plus")
class LiberoPlusBenchmark(Benchmark):
    plan_keys = ("suite", "categories", "tasks_per_category", "classification")
    report_keys = ("libero_plus",)

    def __init__(self, task: str) -> None:
        super().__init__(task)
        self._classification: str | None = None

    def plan(self, cfg) -> dict[str, Any]:
        """{"suites", "categories", "max_steps": {suite: n}}."""
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks.libero_plus import CATEGORIES, SUITES

        if cfg.tasks is not None:
            raise ConfigError("sim=libero_plus selects tasks by category: categories=[...] tasks_per_category=N "
                              "(tasks= is for sim=libero)")
        self.check_keys(cfg)
        if cfg.trials != 1:
            raise ConfigError(f"trials={cfg.trials}: LIBERO-Plus runs every task once (its protocol; layout tasks "
                              "have a single init state)")
        suites = _pick(cfg.suite, tuple(SUITES), "suite")
        categories = _pick(cfg.categories, tuple(CATEGORIES), "category")
        if cfg.tasks_per_category is not None and cfg.tasks_per_category < 1:
            raise ConfigError(f"tasks_per_category={cfg.tasks_per_category}: need at least 1 (null: every task)")
        return {"suites": suites, "categories": categories, "max_steps": suite_horizons(cfg, suites)}

    def run_name(self, cfg, plan: dict[str, Any]) -> str:
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks.libero_plus import CATEGORIES

        return str(cfg.sim) if plan["categories"] == list(CATEGORIES) else f"{cfg.sim}-{'+'.join(plan['categories'])}"

    def episodes(self, cfg, plan: dict[str, Any], spec: dict[str, Any], python: Path) -> list[dict[str, Any]]:
        """One episode per selected task, init state 0."""
        catalogue = plus_catalogue(python, cfg.classification)
        self._classification = catalogue["classification"]
        tasks = select_plus_tasks(catalogue["tasks"], plan, cfg.tasks_per_category)
        episodes = [{"suite": t["suite"], "task_index": t["task_index"], "task_name": t["task_name"],
                     "category": t["category"], "init_state": 0, "seed": 0, "max_steps": plan["max_steps"][t["suite"]],
                     **({"difficulty": t["difficulty"]} if t.get("difficulty") is not None else {})} for t in tasks]
        for n, e in enumerate(episodes):
            e["id"] = n
        return episodes

    def protocol_info(self, cfg, plan: dict[str, Any], episodes: list[dict[str, Any]]) -> dict[str, Any]:
        return {"max_steps_used": plan["max_steps"]}

    def plan_info(self, cfg, plan: dict[str, Any]) -> dict[str, Any]:
        return {"suites": plan["suites"], "categories": plan["categories"],
                "tasks_per_category": cfg.tasks_per_category, "classification": self._classification}

    def entries(self, summary: dict[str, Any], episodes: list[dict], results: dict[int, dict]) -> dict[str, Any]:
        """Per category: its counts, or {"status": "assets missing", "fix": ...}, or "not run"."""
        # lazy: affordvla_sim's task registry (+20 ms): at the top it made `evaluate --help` (~0.3 s) 14-20% slower
        from affordvla_sim.tasks.libero_plus import ASSETS_FIX, ASSETS_FIX_LINK

        cats: dict[str, list[int]] = {}
        for e in episodes:
            cats.setdefault(e["category"], []).append(int(e["id"]))
        per_category = summary.get("per_category") or {}
        entries: dict[str, Any] = {}
        for cat, ids in cats.items():
            missing = [i for i in ids if i in results and results[i].get("status") == "assets missing"]
            if cat in per_category:
                entries[cat] = dict(per_category[cat], **({"assets_missing_episodes": len(missing)} if missing else {}))
            elif missing:
                entries[cat] = {"status": "assets missing", "fix": ASSETS_FIX, "fix_offline": ASSETS_FIX_LINK,
                                "tasks": len(missing), "missing_example": results[missing[0]].get("missing")}
            else:
                entries[cat] = {"status": "not run", "lost_episodes": len([i for i in ids if i not in results])}
        return {"libero_plus": entries}

    def tables(self, report: dict[str, Any], fmt: str) -> list[str]:
        # lazy: reporting.tables costs ~50 ms, over 10% of `evaluate --help` (~0.3 s), which renders no table
        from affordvla.reporting.tables import libero_plus_table

        return [libero_plus_table(report["libero_plus"], fmt=fmt)] if report.get("libero_plus") else []

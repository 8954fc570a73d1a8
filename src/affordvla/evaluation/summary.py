"""Summaries of evaluation episodes: success with 95% Wilson intervals overall, per task, per
suite / category, failure outcomes and the markdown table (the paper-table files of a report's
benchmark: affordvla.evaluation.benchmarks.write_tables)."""

from __future__ import annotations

from typing import Any

import numpy as np

from affordvla.utils.stats import wilson_interval


def _task_key(r: dict) -> str:
    """Per-task grouping: the instruction, or ``<suite>/<task id>`` for suite sims (LIBERO;
    LIBERO-Plus: ``<suite>/<task index, 4 digits>``)."""
    if r.get("suite") and r.get("task_index") is not None:
        return f"{r['suite']}/{int(r['task_index']):04d}"
    return f"{r['suite']}/{int(r['task_id']):02d}" if r.get("suite") else r["instruction"]


def rate(entry: dict[str, Any]) -> dict[str, Any]:
    entry["success_rate"] = entry["successes"] / entry["n"] if entry["n"] else None
    entry["ci95"] = list(wilson_interval(entry["successes"], entry["n"]))
    return entry


def summarise(results: dict[int, dict], requested: list[int]) -> dict[str, Any]:
    """Counts over the finished episodes of ``requested``; an episode with a ``status`` (one the
    task could not run, e.g. LIBERO-Plus assets missing) is neither counted nor lost: it is listed
    under ``not_run``."""
    finished = [results[i] for i in requested if i in results]
    done = [r for r in finished if not r.get("status")]
    not_run: dict[str, list[int]] = {}
    for r in finished:
        if r.get("status"):
            not_run.setdefault(str(r["status"]), []).append(int(r["id"]))
    succ = sum(bool(r["success"]) for r in done)
    per_task: dict[str, dict[str, Any]] = {}
    for r in done:
        t = per_task.setdefault(_task_key(r), {"n": 0, "successes": 0})
        if r.get("suite") and r.get("task_index") is not None:
            t.update(suite=r["suite"], task_index=int(r["task_index"]), category=r.get("category"),
                     instruction=r["instruction"], task_name=r.get("task_name"))
        elif r.get("suite"):
            t.update(suite=r["suite"], task_id=int(r["task_id"]), instruction=r["instruction"],
                     task_name=r.get("task_name"))
        t["n"] += 1
        t["successes"] += int(bool(r["success"]))
        if r.get("outcome"):
            t.setdefault("outcomes", {})
            t["outcomes"][r["outcome"]] = t["outcomes"].get(r["outcome"], 0) + 1
    for t in per_task.values():
        rate(t)
    per_suite: dict[str, dict[str, Any]] = {}
    for r in done:
        if not r.get("suite"):
            continue
        e = per_suite.setdefault(r["suite"], {"n": 0, "successes": 0, "steps": 0, "wall_s": 0.0, "tasks": []})
        e["n"] += 1
        e["successes"] += int(bool(r["success"]))
        e["steps"] += int(r["steps"])
        e["wall_s"] += float(r.get("wall_s") or 0.0)
        if _task_key(r) not in e["tasks"]:
            e["tasks"].append(_task_key(r))
    for e in per_suite.values():
        rate(e)
        e["episode_wall_s_mean"] = e.pop("wall_s") / e["n"]
        e["steps_mean"] = e.pop("steps") / e["n"]
        e["tasks"] = sorted(e["tasks"])
    per_category: dict[str, dict[str, Any]] = {}
    for r in done:
        if r.get("category"):
            e = per_category.setdefault(r["category"], {"n": 0, "successes": 0})
            e["n"] += 1
            e["successes"] += int(bool(r["success"]))
    for e in per_category.values():
        rate(e)
        e["episodes"] = e["n"]
    outcomes = _outcomes(done)
    env_build = [r["env_build_s"] for r in done if r.get("env_build_s") is not None]
    env_reset = [r["env_reset_s"] for r in done if r.get("env_reset_s") is not None]
    steps = sum(r["steps"] for r in done)
    sim_ms = [r["sim_step_ms_mean"] for r in done if r.get("sim_step_ms_mean") is not None]
    infer = [r["infer_ms_mean"] for r in done if r.get("infer_ms_mean") is not None]
    rtt = [r["roundtrip_ms_mean"] for r in done if r.get("roundtrip_ms_mean") is not None]
    return {
        "episodes": len(done), "successes": succ,
        "success_rate": succ / len(done) if done else None,
        "success_ci95": list(wilson_interval(succ, len(done))),
        "per_task": dict(sorted(per_task.items())),
        "lost_episodes": [i for i in requested if i not in results],
        **({"not_run": not_run} if not_run else {}),
        **({"per_category": per_category} if per_category else {}),
        **({"outcomes": outcomes} if outcomes else {}),
        "sim_steps": steps,
        "timing": {"sim_step_ms_mean": float(np.mean(sim_ms)) if sim_ms else None,
                   "infer_ms_mean": float(np.mean(infer)) if infer else None,
                   "roundtrip_ms_mean": float(np.mean(rtt)) if rtt else None,
                   **({"env_build_s_mean": float(np.mean(env_build)), "env_builds": len(env_build)} if env_build else {}),
                   **({"env_reset_s_mean": float(np.mean(env_reset))} if env_reset else {})},
        **({"per_suite": dict(sorted(per_suite.items())),
            "suite_average": float(np.mean([e["success_rate"] for e in per_suite.values()]))} if per_suite else {}),
    }


def _outcomes(done: list[dict]) -> dict[str, Any]:
    """Failure analysis, for tasks whose episodes report an ``outcome`` (pick_cube): episodes per
    outcome class, and the gripper's xy offset from the target when it first closed, per class."""
    have = [r for r in done if r.get("outcome")]
    if not have:
        return {}
    counts: dict[str, int] = {}
    for r in have:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    out: dict[str, Any] = {"counts": dict(sorted(counts.items(), key=lambda kv: -kv[1]))}
    errs: dict[str, list[float]] = {}
    for r in have:
        if r.get("grasp_xy_err_cm") is not None:
            errs.setdefault(r["outcome"], []).append(float(r["grasp_xy_err_cm"]))
    if errs:
        out["grasp_xy_err_cm_median"] = {k: round(float(np.median(v)), 2) for k, v in sorted(errs.items())}
    wrong = [r for r in have if r.get("nearest_cube_at_close") and r.get("instruction")]
    if wrong:
        out["closed_nearest_to_another_cube"] = sum(r["nearest_cube_at_close"] not in r["instruction"] for r in wrong)
    closed = [r for r in have if isinstance(r.get("closed_near_target"), bool)]  # LIBERO (affordvla_sim.outcomes)
    if closed:
        out["closed_nearest_to_another_object"] = sum(not r["closed_near_target"] for r in closed)
        out["closed"] = len(closed)
    return out


def markdown(summary: dict[str, Any], header: str) -> str:
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f}%"

    lines = [f"### {header}", "", "| task | successes | episodes | success | 95% CI |", "|---|---:|---:|---:|---|"]
    for name, t in summary["per_task"].items():
        label = f"{name}: {t['instruction']}" if t.get("instruction") else name
        lines.append(f"| {label} | {t['successes']} | {t['n']} | {pct(t['success_rate'])} | "
                     f"[{pct(t['ci95'][0])}, {pct(t['ci95'][1])}] |")
    for name, e in (summary.get("per_suite") or {}).items():
        lines.append(f"| *{name}* | *{e['successes']}* | *{e['n']}* | *{pct(e['success_rate'])}* | "
                     f"[{pct(e['ci95'][0])}, {pct(e['ci95'][1])}] |")
    lo, hi = summary["success_ci95"]
    lines.append(f"| **all** | **{summary['successes']}** | **{summary['episodes']}** | "
                 f"**{pct(summary['success_rate'])}** | [{pct(lo)}, {pct(hi)}] |")
    if summary.get("suite_average") is not None:
        lines += ["", f"Suite average (mean of the suite success rates): {pct(summary['suite_average'])}"]
    if summary["lost_episodes"]:
        lines += ["", f"Lost (never finished, not counted): episodes {summary['lost_episodes']}"]
    for status, ids in (summary.get("not_run") or {}).items():
        lines += ["", f"Not run ({status}, not counted): {len(ids)} episodes"]
    oc = summary.get("outcomes")
    if oc:
        errs = oc.get("grasp_xy_err_cm_median", {})
        lines += ["", "| outcome | episodes | gripper xy offset from the target at first close (median cm) |",
                  "|---|---:|---:|"]
        for name, n in oc["counts"].items():
            e = errs.get(name)
            lines.append(f"| {name} | {n} | {'n/a' if e is None else f'{e:.2f}'} |")
        if oc.get("closed"):
            lines += ["", f"The gripper first closed nearer another object than the goal object in "
                          f"{oc['closed_nearest_to_another_object']} of the {oc['closed']} episodes where it closed."]
        by_task = {k: t["outcomes"] for k, t in summary["per_task"].items() if t.get("outcomes")}
        if len(by_task) > 1:
            names = list(oc["counts"])
            lines += ["", "| task | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
            lines += [f"| {k} | " + " | ".join(str(c.get(n, 0)) for n in names) + " |" for k, c in by_task.items()]
    return "\n".join(lines) + "\n"

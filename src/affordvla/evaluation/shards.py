"""Sharded evaluation: ``shard=i/n`` selects episodes i, i+n, ... of the plan; ``merge=[DIR,...]``
combines the shards' results into what one run gives, refusing shards that disagree."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from affordvla import cli
from affordvla.errors import ConfigError
from affordvla.evaluation.benchmarks import benchmark_for, write_tables
from affordvla.evaluation.summary import markdown, summarise
from affordvla.utils.io import atomic_write_text


def parse_shard(shard: str | None) -> tuple[int, int] | None:
    if shard is None:
        return None
    try:
        i, n = (int(x) for x in str(shard).split("/"))
    except ValueError:
        raise ConfigError(f"shard={shard!r}: expected i/n, e.g. shard=0/4 (shards 0..n-1)") from None
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"shard={shard!r}: need 0 <= i < n")
    return i, n


def plan_digest(episodes: list[dict]) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(episodes, sort_keys=True).encode()).hexdigest()


# ---- merging shards ---------------------------------------------------------------------------
#: what every shard of one evaluation must share (besides the plan)
MERGE_KEYS = ("checkpoint", "global_step", "sim", "task", "venv", "protocol", "spec")


def _shard_dirs(patterns: list[str]) -> list[Path]:
    import glob

    dirs: list[Path] = []
    for pat in patterns:
        hits = sorted(glob.glob(str(pat))) if any(ch in str(pat) for ch in "*?[") else [str(pat)]
        if not hits:
            raise ConfigError(f"merge: {pat!r} matches nothing")
        for h in hits:
            p = Path(h)
            if p.name == "results.json":
                p = p.parent
            if p not in dirs:
                dirs.append(p)
    return dirs


def merge_results(patterns: list[str], out: str | Path, overwrite: bool = False) -> dict[str, Any]:
    """Combine the results.json of the shards of one evaluation into one, as a single run gives it.

    Refused (ConfigError) when a folder has no shard results, the shards disagree on the checkpoint,
    sim, protocol, spec or plan, or an episode of the plan is in no shard or in two."""
    dirs = _shard_dirs(patterns)
    if not dirs:
        raise ConfigError("merge: no shard folders given")
    out = Path(out)
    if (out / "results.json").exists() and not overwrite:
        raise ConfigError(f"{out}/results.json exists; pass overwrite=true or another out=")
    reports = []
    for d in dirs:
        f = d / "results.json"
        if not f.is_file():
            raise ConfigError(f"merge: {f} does not exist")
        r = json.loads(f.read_text())
        if "shard" not in r:
            raise ConfigError(f"merge: {f} is not a shard's result (run with shard=i/n)")
        reports.append((d, r))
    d0, ref = reports[0]
    for d, r in reports[1:]:
        for key in (*MERGE_KEYS, "plan"):
            if json.dumps(r.get(key), sort_keys=True) != json.dumps(ref.get(key), sort_keys=True):
                raise ConfigError(f"merge: shards disagree on {key}: {d0} has {json.dumps(ref.get(key))[:300]}, "
                                 f"{d} has {json.dumps(r.get(key))[:300]}")
    total = int(ref["plan"]["episodes_total"])
    owner: dict[int, Path] = {}
    episodes: dict[int, dict] = {}
    results: dict[int, dict] = {}
    for d, r in reports:
        sh = r["shard"]
        for e in sh["episodes"]:
            i = int(e["id"])
            if i in owner:
                raise ConfigError(f"merge: episode {i} is in two shards: {owner[i]} and {d} (shard {sh['spec']})")
            owner[i] = d
            episodes[i] = e
        results.update({int(k): v for k, v in sh["episode_results"].items()})
    missing = [i for i in range(total) if i not in owner]
    if missing or len(owner) != total:
        counts = sorted({r["shard"]["count"] for _, r in reports})
        have = sorted(r["shard"]["spec"] for _, r in reports)
        hint = ""
        if len(counts) == 1:
            n = counts[0]
            want = [f"{i}/{n}" for i in range(n) if f"{i}/{n}" not in have]
            hint = f"; missing shards: {', '.join(want)}" if want else ""
        raise ConfigError(f"merge: {len(missing)} of the plan's {total} episodes are in no shard "
                         f"(e.g. ids {missing[:10]}); shards given: {', '.join(have)}{hint}")
    ordered = [episodes[i] for i in range(total)]
    if plan_digest(ordered) != ref["plan"]["sha256"]:
        raise ConfigError("merge: the shards' episodes do not make up the plan they name (sha256 differs)")
    summary = summarise(results, list(range(total)))
    report = {k: v for k, v in ref.items() if k not in ("shard", "media", "worker_failures", "out")}
    bench = benchmark_for(ref["task"])
    for key in ("per_suite", "suite_average", "per_category", "not_run", *bench.report_keys):
        report.pop(key, None)
    report.update(summary)
    report.update(bench.entries(summary, ordered, results))
    report["seeds"] = [e["seed"] for e in ordered]
    report["worker_failures"] = [dict(f, shard=r["shard"]["spec"]) for _, r in reports for f in r.get("worker_failures", [])]
    report["merged_from"] = [{"dir": str(d.resolve()), "shard": r["shard"]["spec"], "episodes": len(r["shard"]["episodes"]),
                              "wall_s": r.get("wall_s"), "episodes_wall_s": r.get("episodes_wall_s"), "workers": r.get("workers")}
                             for d, r in reports]
    report["media"] = {k: [str(Path(d.resolve()) / m) for d, r in reports for m in (r.get("media") or {}).get(k, [])]
                       for k in ("videos", "overlays")}
    walls = [r.get("episodes_wall_s") or 0.0 for _, r in reports]
    report["episodes_wall_s"] = max(walls)
    report["wall_s"] = max(r.get("wall_s") or 0.0 for _, r in reports)
    report["episodes_per_min"] = 60.0 * summary["episodes"] / max(walls) if max(walls) > 0 else None
    report["sim_steps_per_s"] = summary["sim_steps"] / max(walls) if max(walls) > 0 else None
    report["workers"] = sum(int(r.get("workers") or 0) for _, r in reports)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "results.json", json.dumps(report, indent=1))
    write_tables(out, report)
    md = markdown(summary, f"{ref['sim']}: {Path(ref['checkpoint']).name} (step {ref['global_step']}), "
                           f"{summary['episodes']} episodes, merged from {len(reports)} shards")
    atomic_write_text(out / "results.md", md)
    report["out"] = str(out)
    return report


@dataclass
class MergeConfig:
    merge: Any = cli.option(help="the shards' folders (or results.json files): a list [DIR,...] or a glob 'eval/x-shard*'")
    out: str = cli.option(help="folder of the merged results.json / results.md")
    overwrite: bool = cli.option(False, "replace an existing out/results.json")


def _merge(cfg: MergeConfig) -> int:
    pats = [str(p) for p in cli.as_list(cfg.merge)]
    report = merge_results(pats, cfg.out, cfg.overwrite)
    print((Path(report["out"]) / "results.md").read_text())
    print(f"[affordvla] merged {len(report['merged_from'])} shards into {report['out']}/results.json")
    return 0

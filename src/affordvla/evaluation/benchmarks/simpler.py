"""SimplerEnv WidowX/Bridge (``sim=simpler_bridge``, ManiSkill3): the task class lists its episodes
(scenes per env, horizons); the paper's SimplerEnv table has one column per env."""
from __future__ import annotations

from typing import Any

from affordvla.evaluation.benchmarks.base import BENCHMARKS, Benchmark
from affordvla.evaluation.summary import rate

#: the paper's four SimplerEnv columns, by ManiSkill env id
COLUMNS = {"PutSpoonOnTableClothInScene-v1": "put_spoon", "PutCarrotOnPlateInScene-v1": "put_carrot",
           "StackGreenCubeOnYellowCubeBakedTexInScene-v1": "stack_block", "PutEggplantInBasketScene-v1": "put_eggplant"}


@BENCHMARKS.register("simpler_bridge")
class SimplerBridgeBenchmark(Benchmark):
    report_keys = ("simpler",)

    def entries(self, summary: dict[str, Any], episodes: list[dict], results: dict[int, dict]) -> dict[str, Any]:
        per_env: dict[str, dict[str, Any]] = {}
        for e in episodes:
            col = COLUMNS.get(str(e.get("env_id")))
            r = results.get(int(e["id"]))
            if col is None or r is None or r.get("status"):
                continue
            t = per_env.setdefault(col, {"n": 0, "successes": 0})
            t["n"] += 1
            t["successes"] += int(bool(r["success"]))
        return {"simpler": {k: rate(v) for k, v in per_env.items()}}

    def tables(self, report: dict[str, Any], fmt: str) -> list[str]:
        # lazy: reporting.tables costs ~50 ms, over 10% of `evaluate --help` (~0.3 s), which renders no table
        from affordvla.reporting.tables import simpler_table

        return [simpler_table(report["simpler"], fmt=fmt)] if report.get("simpler") else []

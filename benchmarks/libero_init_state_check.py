"""Recorded initial states vs LIBERO's official init states: for each episode of a dataset recorded
by ``affordvla.record task=libero``, the smallest max-abs qpos difference to any of its task's 50
official init states (0 would mean the recording started from an evaluation scene). Runs in the
LIBERO venv:

    .venv-libero/bin/python benchmarks/libero_init_state_check.py data/libero_spatial [--out FILE.json]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from affordvla_sim.tasks.libero import _import_libero

    meta = json.loads((args.dataset / "meta" / "affordvla_record.json").read_text())
    z = np.load(args.dataset / "meta" / "init_states.npz")
    states, index = z["init_state"], list(z["episode_index"])
    benchmark, _ = _import_libero()
    suites: dict = {}
    per_task: dict[str, list[float]] = {}
    for ep, state in zip(index, states):
        info = meta["episodes"][int(ep)]
        suite, tid = info["suite"], int(info["task_id"])
        if suite not in suites:
            suites[suite] = benchmark.get_benchmark_dict()[suite]()
        official = np.asarray(suites[suite].get_task_init_states(tid))
        if official.shape[1] != state.shape[0]:
            raise SystemExit(f"episode {ep}: state length {state.shape[0]} != official {official.shape[1]}")
        # qpos only: the layout is (time, qpos, qvel) with len(qpos) >= len(qvel); compare the first half
        nq = (state.shape[0] - 1) // 2
        d = float(np.abs(official[:, 1:1 + nq] - state[1:1 + nq]).max(axis=1).min())
        per_task.setdefault(f"{suite}/{tid}", []).append(d)
    summary = {k: {"episodes": len(v), "min_distance": min(v), "median_distance": float(np.median(v))}
               for k, v in per_task.items()}
    overall = min(s["min_distance"] for s in summary.values())
    out = {"dataset": str(args.dataset), "fingerprint": meta["fingerprint"], "episodes": len(index),
           "min_distance_any": overall, "equal_to_an_official_state": overall < 1e-6, "per_task": summary}
    print(json.dumps(out, indent=1))
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A recorded LIBERO dataset's expert success, per task, as a markdown table (from its
``meta/affordvla_record.json``, written by ``python -m affordvla.record task=libero ...``).

    .venv/bin/python benchmarks/libero_recording_table.py data/libero_spatial [--out FILE.md]

Per task: the instruction, the expert's success with its 95% Wilson interval, the episodes kept,
the failure reasons; then the totals (episodes, frames, sim steps, wall time, steps/s, workers)
and the dataset's fingerprint, so a table names the recording it describes."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from affordvla.utils.io import atomic_write_text
from affordvla.utils.stats import wilson_interval


def table(root: Path) -> str:
    meta_path = root / "meta" / "affordvla_record.json"
    if not meta_path.is_file():
        raise SystemExit(f"{meta_path}: no recording metadata (record the dataset with python -m affordvla.record)")
    meta = json.loads(meta_path.read_text())
    per_task = meta.get("per_task") or {}
    kept: dict[str, int] = {}
    for ep in meta.get("episodes", []):
        key = f"{ep.get('suite')}/{ep.get('task_id')}"
        kept[key] = kept.get(key, 0) + 1
    lines = ["| task | instruction | expert success [95% CI] | kept | failures |", "|---|---|---|---|---|"]
    for key, row in per_task.items():
        lo, hi = wilson_interval(row["successes"], row["episodes"])
        why = "; ".join(f"{n}x {w}" for w, n in row.get("failures", {}).items()) or "-"
        lines.append(f"| {key} | {row['instruction']} | {row['successes']}/{row['episodes']} = "
                     f"{100 * row['rate']:.0f}% [{100 * lo:.0f}-{100 * hi:.0f}] | {kept.get(key, 0)} | {why} |")
    es = meta["expert_success"]
    lo, hi = es["wilson95"]
    wall = meta["wall_s"]
    lines += ["", f"All tasks: expert success {es['successes']}/{es['episodes']} = {100 * es['rate']:.1f}% "
                  f"[{100 * lo:.1f}-{100 * hi:.1f}]; kept {meta['episodes_kept']} episodes, {meta['frames']} frames "
                  f"({meta['fps']} fps); {meta['steps']} sim steps in {wall['workers']:.0f} s with {meta['workers']} "
                  f"workers ({meta['steps_per_s']:.1f} steps/s), conversion {wall['convert']:.0f} s, total "
                  f"{wall['total'] / 60:.1f} min; spec {json.dumps(meta['spec'], sort_keys=True)}; "
                  f"fingerprint {meta['fingerprint'][:12]}; created {meta['created']}."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path, help="a dataset recorded by affordvla.record task=libero")
    ap.add_argument("--out", type=Path, default=None, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    md = table(args.dataset)
    print(md, end="")
    if args.out:
        atomic_write_text(args.out, md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

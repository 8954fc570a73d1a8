#!/usr/bin/env python
"""How long the data's start-up check takes, fast (the default) vs deep (``data.deep_check=true``).

The fast pass reads every parquet column and checks widths, NaN/inf, episodes and tasks, opens every
mask PNG's header and indexes every video's packets (no decoding). The deep pass also decodes every
video frame and reads every mask in full. Both are timed on the same dataset, one after the other,
in this process (``DataModule.check_data``, what ``python -m affordvla.validate`` and fit's start-up
run), and the per-frame cost is extrapolated to LIBERO's size (the four suites in LeRobot format:
1,693 episodes, 273,465 frames x 2 views of 256x256): the fast pass by frames, the deep pass's
decoding also by pixels (decoding cost grows with the frame area). Nothing is asserted.

    .venv/bin/python benchmarks/bench_validate.py [--dataset data/pick_cube] [--out benchmarks/results/validate.json]

Without --dataset it uses data/pick_cube (``make demo`` records it).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LIBERO_FRAMES = 273_465  # the four LIBERO suites in LeRobot format (frames; each has 2 camera views)


def _time(cfg_overrides: list[str]) -> tuple[float, int, int]:
    from affordvla.data.datamodule import build_datamodule
    from affordvla.config.store import compose_config

    cfg = compose_config(cfg_overrides)
    dm = build_datamodule(cfg.data, cfg.action_head)
    t0 = time.perf_counter()
    dm.check_data()
    wall = time.perf_counter() - t0
    reader = dm.readers[0]
    hw = reader.frame_hw(reader.camera_keys[0])
    return wall, reader.num_frames, len(dm.reports[0].bad_rows), hw


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default=str(ROOT / "data" / "pick_cube"))
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    root = Path(args.dataset)
    if not (root / "meta" / "info.json").is_file():
        print(f"no LeRobot dataset at {root}: run `make demo` (it records data/pick_cube) or pass --dataset", file=sys.stderr)
        return 2
    torch.set_num_threads(2)
    base = ["scale=cpu", "record.enabled=false", f"data.sources=[{{root: '{root}'}}]"]
    rows = {}
    for mode, extra in (("fast", []), ("deep", ["data.deep_check=true"])):
        wall, frames, bad, hw = _time([*base, *extra])
        rows[mode] = {"seconds": wall, "frames": frames, "views": 2, "frame_hw": list(hw), "bad_rows": bad,
                      "ms_per_frame": 1e3 * wall / frames}
    fast_pf = rows["fast"]["seconds"] / rows["fast"]["frames"]
    decode_pf = max(rows["deep"]["seconds"] / rows["deep"]["frames"] - fast_pf, 0.0)
    area = 256 * 256 / (hw[0] * hw[1])
    rows["fast"]["libero_extrapolated_min"] = fast_pf * LIBERO_FRAMES / 60
    rows["deep"]["libero_extrapolated_min"] = (fast_pf + decode_pf * area) * LIBERO_FRAMES / 60
    result = {"dataset": str(root), "machine": f"{platform.node()} ({torch.get_num_threads()} threads)", "modes": rows}
    print(f"dataset {root}: {rows['fast']['frames']} frames x 2 views of {hw[0]}x{hw[1]}")
    print("| mode | seconds | ms / frame | LIBERO-sized (273K frames of 256x256), extrapolated |")
    print("|---|---:|---:|---:|")
    for mode, r in rows.items():
        print(f"| {mode} | {r['seconds']:.2f} | {r['ms_per_frame']:.2f} | {r['libero_extrapolated_min']:.1f} min |")
    print(f"deep / fast: {rows['deep']['seconds'] / rows['fast']['seconds']:.1f}x")
    if args.out:
        from affordvla.utils.io import atomic_write_text

        atomic_write_text(args.out, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

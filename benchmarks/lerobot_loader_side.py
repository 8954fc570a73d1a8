#!/usr/bin/env python
"""LeRobot's own loader on a dataset, timed (run with the side venv: .venv-lerobot/bin/python).

    .venv-lerobot/bin/python benchmarks/lerobot_loader_side.py ROOT --batch-size 16 --workers 0 --batches 20

Loads ROOT with ``LeRobotDataset`` (its default video backend, torchcodec), the current frame of
every camera plus an action chunk through ``delta_timestamps``, and prints one JSON line:
{"samples_per_s": ..., "batches": ..., "warmup": ...}. Never imported by affordvla.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("root")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    torch.set_num_threads(args.threads)
    meta = LeRobotDatasetMetadata("local/bench", root=args.root)
    deltas = {"action": [i / meta.fps for i in range(args.chunk)]}
    ds = LeRobotDataset("local/bench", root=args.root, delta_timestamps=deltas)
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=args.workers,
                                         generator=torch.Generator().manual_seed(0), drop_last=True,
                                         persistent_workers=args.workers > 0)
    n = 0
    it = iter(loader)
    for _ in range(args.warmup):
        next(it)
    t0 = time.perf_counter()
    for _ in range(args.batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        n += len(batch["action"])
    dt = time.perf_counter() - t0
    print(json.dumps({"samples_per_s": n / dt, "samples": n, "seconds": dt, "backend": ds.video_backend,
                      "action_shape": list(batch["action"].shape)}))


if __name__ == "__main__":
    main()

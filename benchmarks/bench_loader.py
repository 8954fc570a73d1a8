#!/usr/bin/env python
"""Loader throughput: affordvla's LeRobot loader vs LeRobot's own ``LeRobotDataset``, same files.

Generates a LeRobot v3.0 dataset (AV1 video, LeRobot's default codec; 2 views, mask PNGs and
mask columns), then measures samples/s of full training samples (2 decoded views + 2 masks +
an 8-step action chunk with its padding mask), batch 16, with 0 and 2 DataLoader workers, in this
process; and LeRobot's loader (2 decoded views + an 8-step action chunk via delta_timestamps; it
has no masks) in the side venv (.venv-lerobot, `bash tools/setup_lerobot_venv.sh`) on the same
files. Prints a table with the ratio ours / LeRobot; writes JSON (--out). Nothing is asserted.

    make bench-loader     # = .venv/bin/python benchmarks/bench_loader.py
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from affordvla.config.schema import DataConfig, DatasetSourceConfig  # noqa: E402
from affordvla.data.lerobot import LeRobotReader  # noqa: E402
from affordvla.data.lerobot.samples import LeRobotChunkDataset  # noqa: E402
from affordvla.data.batch import collate_batch  # noqa: E402
from affordvla.data.synthetic_lerobot import LIBERO_CAMERAS, write_synthetic_lerobot  # noqa: E402
from affordvla.utils.io import atomic_write_text  # noqa: E402

HERE = Path(__file__).resolve().parent
SIDE_PY = HERE.parent / ".venv-lerobot" / "bin" / "python"


def ours(root: Path, batch_size: int, workers: int, batches: int, warmup: int, chunk: int) -> float:
    data = OmegaConf.structured(DataConfig)
    data.modality.cameras = list(LIBERO_CAMERAS.values())
    source = DatasetSourceConfig(root=str(root))
    reader = LeRobotReader(root)
    ds = LeRobotChunkDataset(reader, source, data.modality, list(LIBERO_CAMERAS), [e.index for e in reader.episodes],
                             chunk_size=chunk, mask_keys=["masks"], image_size=None)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, num_workers=workers, collate_fn=collate_batch,
                                         generator=torch.Generator().manual_seed(0), drop_last=True,
                                         persistent_workers=workers > 0)
    it = iter(loader)
    for _ in range(warmup):
        next(it)
    n, t0 = 0, time.perf_counter()
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        n += len(batch["instruction"])
    return n / (time.perf_counter() - t0)


def lerobot(root: Path, batch_size: int, workers: int, batches: int, warmup: int, chunk: int) -> float | None:
    if not SIDE_PY.exists():
        return None
    out = subprocess.run([str(SIDE_PY), str(HERE / "lerobot_loader_side.py"), str(root), "--batch-size", str(batch_size),
                          "--workers", str(workers), "--batches", str(batches), "--warmup", str(warmup), "--chunk", str(chunk)],
                         capture_output=True, text=True, timeout=1200)
    if out.returncode != 0:
        raise RuntimeError(f"LeRobot side run failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["samples_per_s"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--frames", type=int, default=60, help="frames per episode")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--batches", type=int, default=15)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(HERE / "results" / "loader.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="affordvla-bench-") as tmp:
        root = Path(tmp) / "ds"
        t0 = time.perf_counter()
        write_synthetic_lerobot(root, episode_lengths=(args.frames,) * args.episodes, image_size=args.image_size, codec="av1")
        print(f"[bench] wrote {args.episodes}x{args.frames} frames, 2 views {args.image_size}px AV1 in {time.perf_counter() - t0:.1f} s",
              flush=True)
        rows = []
        for w in args.workers:
            a = ours(root, args.batch_size, w, args.batches, args.warmup, 8)
            b = lerobot(root, args.batch_size, w, args.batches, args.warmup, 8)
            rows.append({"workers": w, "affordvla_samples_per_s": a, "lerobot_samples_per_s": b, "ratio": a / b if b else None})
            print(f"[bench] workers={w}: affordvla {a:.1f}/s, lerobot {b if b is None else round(b, 1)}/s", flush=True)
    print("\n| workers | affordvla samples/s (2 views + masks + chunk) | LeRobotDataset samples/s (2 views + chunk) | ratio |")
    print("|---:|---:|---:|---:|")
    for r in rows:
        lb = "n/a (no side venv)" if r["lerobot_samples_per_s"] is None else f"{r['lerobot_samples_per_s']:.1f}"
        ratio = "n/a" if r["ratio"] is None else f"{r['ratio']:.2f}x"
        print(f"| {r['workers']} | {r['affordvla_samples_per_s']:.1f} | {lb} | {ratio} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps({"settings": vars(args), "rows": rows}, indent=1))
    print(f"results written to {args.out}")


if __name__ == "__main__":
    sys.exit(main())

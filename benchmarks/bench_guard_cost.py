#!/usr/bin/env python
"""What the non-finite guard (affordvla.training.guards) costs a training step: the loss check and
the per-group gradient norms, timed against the step's forward + backward + grad-norm clip on the
quickstart config (its recorded pick_cube dataset, stage-2 step: predicted pooling, both losses),
in one run. Reported, never asserted.

Usage (repository root; the dataset is the demo's, ``make demo`` records it)::

    .venv/bin/python benchmarks/bench_guard_cost.py [--steps 10] [--threads 2] [--experiment quickstart]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import lightning as L  # noqa: E402
import torch  # noqa: E402

from affordvla.config.store import compose_config  # noqa: E402
from affordvla.data.datamodule import build_datamodule  # noqa: E402
from affordvla.models.build import build_policy  # noqa: E402
from affordvla.training.guards import NonFiniteGuard  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--experiment", default="quickstart")
    ap.add_argument("--steps", type=int, default=10, help="timed steps (after 2 warm-up steps)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.steps < 1 or args.threads < 1:
        ap.error("--steps and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    cfg = compose_config([f"experiment={args.experiment}", "data.cache=none", "data.num_workers=0"])
    L.seed_everything(0, verbose=False)
    dm = build_datamodule(cfg.data, cfg.action_head)
    policy = build_policy(cfg, dm.stats())
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    groups, guard = policy.parameter_groups(), NonFiniteGuard(0)
    step_t, guard_t = [], []
    for i in range(args.steps + 2):
        policy.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        out = policy(batch, pool_with="predicted")
        loss = out.loss_act + out.loss_aff
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        t1 = time.perf_counter()
        guard.check_loss(None, loss, {"loss_act": out.loss_act, "loss_aff": out.loss_aff})
        guard.check_gradients(None, groups)
        t2 = time.perf_counter()
        if i >= 2:
            step_t.append(t1 - t0)
            guard_t.append(t2 - t1)
    s, g = statistics.median(step_t), statistics.median(guard_t)
    print(f"{platform.processor() or platform.machine()}, {args.threads} threads, experiment={args.experiment}, batch "
          f"{len(batch['instruction'])}, {sum(p.numel() for p in policy.parameters()) / 1e6:.2f}M parameters, {args.steps} steps")
    print(f"forward + backward + clip: median {s * 1e3:.1f} ms; guard (loss check + per-group gradient norms): "
          f"median {g * 1e3:.2f} ms = {100 * g / s:.2f}% of it")


if __name__ == "__main__":
    main()

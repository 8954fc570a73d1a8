"""The first training step's loss and gradient norm, printed to every digit, under whatever CPU
kernel switches the environment holds (``ATEN_CPU_CAPABILITY``, ``ONEDNN_MAX_CPU_ISA``,
``MKL_ENABLE_INSTRUCTIONS``, ``OMP_NUM_THREADS``): two kernel paths that print the same digits round alike on this
machine, two that differ will train different weights from the same seed.

    python -m affordvla.ablation.kernel_probe experiment=quickstart [seed=0] [fit overrides ...]

It builds what ``fit`` builds in the order ``fit`` builds it (seed, data, stats, policy), draws the
first training batch and runs the first stage's forward and backward once; it records the demo's
dataset first when the config records and the data is not there yet. Prints one JSON line.
``affordvla.spread`` runs it once per kernel path before training (``spread.json``: ``probe``).
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path
from typing import Sequence

from affordvla.errors import InputError

#: the environment switches that pick other CPU kernels (and so another rounding) on one machine
KERNEL_SWITCHES = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS", "OMP_NUM_THREADS")


def probe(overrides: Sequence[str]) -> dict:
    # lazy: spread imports KERNEL_SWITCHES from here, and `spread --help` (0.23 s) answers without torch and Lightning
    import lightning as L
    import torch

    # lazy: the training stack (torch, Lightning, transformers: +4.5 s), for the same reason
    from affordvla.training.checks import check_fit_config
    from affordvla.data.datamodule import build_datamodule
    from affordvla.models.build import build_policy
    from affordvla.config.store import compose_config
    from affordvla.training.fit import ensure_recorded
    from affordvla.training.module import joint_loss

    cfg = compose_config([*overrides, "data.cache=none"])
    if cfg.record.enabled:
        ensure_recorded(cfg)
    schedule = check_fit_config(cfg)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    torch.set_float32_matmul_precision("high")
    dm = build_datamodule(cfg.data, cfg.action_head)
    dm.check_data()
    policy = build_policy(cfg, dm.stats())
    policy.train()
    stage = schedule.stages[0]
    batch = next(iter(dm.train_dataloader()))
    out = policy(batch, pool_with=stage.pool_with, action_grad=stage.act_loss_weight > 0)
    loss = joint_loss(out, stage)
    loss.backward()
    grad_sq = sum(float(p.grad.double().square().sum()) for p in policy.parameters() if p.grad is not None)
    return {
        "loss": repr(float(loss)),
        "loss_aff": None if out.loss_aff is None else repr(float(out.loss_aff)),
        "loss_act": None if out.loss_act is None else repr(float(out.loss_act)),
        "grad_norm": repr(math.sqrt(grad_sq)),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "switches": {k: os.environ[k] for k in KERNEL_SWITCHES if k in os.environ},
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in args):
        print(__doc__)
        return 0
    try:
        result = probe(args)
    except InputError as exc:
        print(f"affordvla.ablation.kernel_probe: {exc}", file=sys.stderr)
        return 2
    print("KERNEL_PROBE " + json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    sys.exit(main())

"""``dry_run=true``: everything ``fit`` would check and build, without weights, data loading or
training (the typed config and its cross-field checks, the data's start-up pass where the data is
here, the policy on the meta device, the strategy, batch plan and a ZeRO memory estimate)."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from omegaconf import DictConfig
from omegaconf.errors import MissingMandatoryValue

from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.data.lerobot import DatasetFormatError
from affordvla.models.build import build_policy
from affordvla.training.optim import GROUP_LR
from affordvla.training.strategies import build_deepspeed_strategy
from affordvla.utils.io import atomic_write_text


def dry_run(cfg: DictConfig, run_dir: Path) -> dict:
    """Everything ``fit`` would check and build, without weights, data loading or training: the
    typed config and its cross-field checks; the data's start-up pass when the data is there (else
    said so); the policy built on the meta device from the architecture fields (so a 4B model costs
    no memory) with parameters per group and peak LRs; the strategy, precision, batch plan and a
    ZeRO memory estimate. Writes ``<run_dir>/dry_run.json``."""

    report: dict = {"name": cfg.name, "run_dir": str(run_dir), "checked": [], "not_checked": []}
    if not cfg.backbone.pretrained_path and not cfg.backbone.allow_random_init:
        report["not_checked"].append(f"backbone weights: backbone.pretrained_path is not set (env AFFORDVLA_QWEN3VL_4B); "
                                     f"fit refuses to start without them")
        cfg = cfg.copy()
        cfg.backbone.allow_random_init = True
    missing = [f"data.sources[{i}].root={s.root}" for i, s in enumerate(cfg.data.sources)
               if cfg.data.name == "lerobot" and not cfg.record.enabled and not Path(str(s.root)).is_dir()]
    schedule = check_fit_config(cfg, check_data_paths=not missing)
    t = cfg.trainer
    report["checked"].append("config: typed, cross-field checks")
    report["schedule"] = [{"name": s.name, "steps": [s.start, s.end], "pool_with": s.pool_with, "freeze": list(s.freeze),
                           "warmup_steps": schedule.warmup_steps(s, cfg.optim.warmup_steps, cfg.optim.warmup_ratio)}
                          for s in schedule.stages]
    # data: checked when it is here (the cluster's paths usually are not)
    stats = None
    if cfg.record.enabled:
        report["not_checked"].append("data: recorded by fit (record.enabled)")
    elif missing:
        report["not_checked"].append("data: not on this machine: " + ", ".join(missing))
    else:
        try:
            dm = build_datamodule(cfg.data, cfg.action_head)
            dm.check_data()
            stats = dm.stats()
            report["checked"].append("data: start-up pass (schema, dims, NaN/inf, masks, videos)")
        except Exception as exc:  # noqa: BLE001 - reported, not raised: the data may live on the cluster only
            if not isinstance(exc, (DatasetFormatError, FileNotFoundError, MissingMandatoryValue)):
                raise
            report["not_checked"].append(f"data: {str(exc).splitlines()[0]}")
    if stats is None:  # shapes only
        ah = cfg.action_head
        stats = {"state": {"min": [-1.0] * ah.state_dim, "max": [1.0] * ah.state_dim, "mean": [0.0] * ah.state_dim, "std": [1.0] * ah.state_dim},
                 "action": {"min": [-1.0] * ah.action_dim, "max": [1.0] * ah.action_dim, "mean": [0.0] * ah.action_dim, "std": [1.0] * ah.action_dim}}
    # the model: the architecture the config describes, on the meta device
    arch = cfg.copy()
    bb_path = arch.backbone.pretrained_path
    if bb_path:
        if not (Path(bb_path) / "config.json").is_file():
            report["not_checked"].append(f"backbone weights: {bb_path}/config.json not found here")
        else:
            report["checked"].append(f"backbone folder: {bb_path} has config.json")
    arch.backbone.pretrained_path = None
    arch.backbone.allow_random_init = True
    with torch.device("meta"):
        policy = build_policy(arch, stats)

    groups = policy.parameter_groups()
    report["parameters"] = {k: sum(p.numel() for p in v) for k, v in groups.items()}
    report["parameters"]["total"] = sum(p.numel() for p in policy.parameters())
    report["peak_lr"] = {k: float(getattr(cfg.optim, GROUP_LR[k])) for k in groups if groups[k]}
    report["checked"].append("model: built on the meta device (shapes, parameter groups)")
    # the strategy and batch plan
    devices = t.devices if t.devices != -1 else "all visible"
    world = t.devices * t.num_nodes if t.devices != -1 else None
    per_device = cfg.data.batch_size
    report["batch"] = {"per_device": per_device, "devices_per_node": devices, "nodes": t.num_nodes,
                       "accumulate_grad_batches": t.accumulate_grad_batches,
                       "effective": per_device * world * t.accumulate_grad_batches if world else None}
    report["strategy"] = {"name": t.strategy, "precision": t.precision, "accelerator": t.accelerator}
    if t.strategy == "deepspeed":
        strat = build_deepspeed_strategy(t)
        report["strategy"]["deepspeed_config"] = strat.config
        n = report["parameters"]["total"]
        trainable = n  # every group is in the optimizer (a frozen stage's at LR 0): its state exists
        shards = world or 1
        half = t.precision.startswith(("bf16", "16"))
        # ZeRO-2: the (bf16) weights replicated; sharded: the fp32 gradient partition, the fp32 master
        # copy (bf16 only: in fp32 the weights are the master) and Adam's two fp32 moments
        per_param = (4 + 4 + 8) if half else (4 + 8)
        report["memory_estimate_gib_per_device"] = round(((2 if half else 4) * n + per_param * trainable / shards) / 2**30, 1)
        report["memory_estimate"] = {"weights_gib": round((2 if half else 4) * n / 2**30, 1),
                                     "sharded_gib": round(per_param * trainable / shards / 2**30, 1),
                                     "sharded_bytes_per_param": per_param, "shards": shards,
                                     "excludes": "activations, DeepSpeed's gradient buckets, the CUDA context"}
        report["checked"].append("strategy: DeepSpeed config built")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "dry_run.json", json.dumps(report, indent=1, default=str))
    lines = [f"[affordvla] dry run of {cfg.name!r}: nothing trained"]
    lines += [f"  checked: {c}" for c in report["checked"]]
    lines += [f"  NOT checked: {c}" for c in report["not_checked"]]
    lines.append("  schedule: " + "; ".join(f"{s['name']} steps {s['steps'][0]}-{s['steps'][1]} (warmup {s['warmup_steps']}, "
                                             f"pool {s['pool_with']}, frozen {s['freeze'] or 'none'})" for s in report["schedule"]))
    lines.append("  parameters: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in report["parameters"].items()))
    lines.append("  peak LR: " + ", ".join(f"{k} {v:g}" for k, v in report["peak_lr"].items()))
    b = report["batch"]
    lines.append(f"  batch: {b['per_device']} per device x {b['devices_per_node']} device(s) x {b['nodes']} node(s) x "
                 f"{b['accumulate_grad_batches']} accumulation = {b['effective'] or 'per device x all visible GPUs'}")
    lines.append(f"  strategy: {t.strategy}, precision {t.precision}, accelerator {t.accelerator}"
                 + (f"; ~{report['memory_estimate_gib_per_device']} GiB per device for weights, gradients and "
                    "optimizer state (activations extra)" if "memory_estimate_gib_per_device" in report else ""))
    print("\n".join(lines), flush=True)
    return {"run_dir": str(run_dir), "dry_run": report, "checkpoint": None, "metrics": {}}

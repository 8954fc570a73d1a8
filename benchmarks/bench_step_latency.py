#!/usr/bin/env python
"""Train-step and inference latency: the no-affordance baseline vs full Afford-VLA, in one run.

For each preset (``tiny``, ``small``) two policies are built from the composed ``fit`` config:

* ``baseline``: ``affordance=none schedule=one_stage_pred`` (no <AFF> tokens, no affordance head);
* ``full``:     ``affordance=internal schedule=one_stage_pred pooling=topk_st`` (the paper's model).

Both see the same fixed training batch and the same single observation. Measured, with warm-up
iterations excluded and baseline/full repeats interleaved (alternating which goes first) so that
slow drifts of a shared machine hit both variants alike:

* train step: zero_grad + forward + backward + grad-norm clip (``trainer.gradient_clip_val``, as
  Lightning does) + AdamW step + LR-scheduler step, with the optimizer and param groups of
  :mod:`affordvla.training.optim`;
* inference: ``policy.predict_action`` on one observation (B=1) -> one action chunk;
* vision-encoder passes: a forward hook on ``policy.backbone.visual`` counts calls per train step
  and per ``predict_action``; every call must count exactly 1 (the affordance pathway reuses the
  patch features of the single backbone pass). This is the only assertion; timings are reported,
  never asserted.

Usage (repository root)::

    make bench     # or: .venv/bin/python benchmarks/bench_step_latency.py \
        [--presets tiny small] [--repeats 20] [--warmup 3] [--batch-size 2] [--threads 2] [--budget-s 120] [--out PATH]

See ``benchmarks/README.md`` for how to read the output.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# Idle OpenMP workers sleep instead of spin-waiting. On a small machine shared with other jobs,
# spinning intra-op threads that get descheduled make small ops 10x slower and very noisy. This
# must be set before torch is imported; export OMP_WAIT_POLICY=ACTIVE to measure the spinning mode.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

_HERE = Path(__file__).resolve().parent

import numpy as np  # noqa: E402
import torch  # noqa: E402

from affordvla.models.build import build_policy  # noqa: E402
from affordvla.training.checks import check_fit_config  # noqa: E402
from affordvla.data.datamodule import build_datamodule  # noqa: E402
from affordvla.config.store import compose_config  # noqa: E402
from affordvla.training.optim import build_optimizer  # noqa: E402
from affordvla.training.module import joint_loss  # noqa: E402
from affordvla.utils.io import atomic_write_text  # noqa: E402

PRESETS: dict[str, list[str]] = {
    "tiny": ["backbone=tiny", "affordance_head=tiny", "action_head=dit_tiny"],
    "small": ["backbone=small", "affordance_head=two_way", "action_head=dit_tiny", "data.image_size=256"],
}
VARIANTS: dict[str, list[str]] = {
    "baseline": ["affordance=none", "schedule=one_stage_pred"],
    "full": ["affordance=internal", "schedule=one_stage_pred", "pooling=topk_st"],
}
DEFAULT_OUT = _HERE / "results" / "step_latency.json"
#: measured rounds always completed before the --budget-s time budget may stop a preset
MIN_ROUNDS = 5


# ----------------------------------------------------------------------------- helpers
def percentile(values: list[float], q: float) -> float:
    """Linear-interpolated percentile (numpy's default), ``q`` in [0, 100]."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q))


def summarize(ms: list[float]) -> dict[str, Any]:
    return {
        "n": len(ms),
        "median": percentile(ms, 50),
        "p90": percentile(ms, 90),
        "mean": float(np.mean(ms)),
        "min": float(np.min(ms)),
        "max": float(np.max(ms)),
        "samples": [round(x, 4) for x in ms],
    }


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    """Milliseconds of one call of ``fn`` with the garbage collector paused."""
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        cuda = torch.cuda.is_available() and torch.cuda.is_initialized()
        if cuda:  # kernels queued before the call are not this call's
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        result = fn()
        if cuda:  # a CUDA call returns when its kernels are queued, not done
            torch.cuda.synchronize()
        elapsed = (time.perf_counter() - t0) * 1e3
    finally:
        if gc_was_enabled:
            gc.enable()
    return elapsed, result


class VisionPassCounter:
    """Counts forward calls of a module (here: the Qwen3-VL vision encoder)."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.calls = 0
        self._handle = module.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output) -> None:
        self.calls += 1

    def measure(self, fn: Callable[[], Any]) -> tuple[int, Any]:
        before = self.calls
        result = fn()
        return self.calls - before, result

    def close(self) -> None:
        self._handle.remove()


@dataclass
class Variant:
    preset: str
    name: str
    overrides: list[str]
    policy: Any
    optimizer: Any
    scheduler: Any
    stage: Any
    clip: float
    params: int
    trainable: int
    counter: VisionPassCounter
    train_ms: list[float] = field(default_factory=list)
    infer_ms: list[float] = field(default_factory=list)
    train_passes: list[int] = field(default_factory=list)
    infer_passes: list[int] = field(default_factory=list)
    losses: list[float] = field(default_factory=list)


# ----------------------------------------------------------------------------- setup
def compose(preset: str, variant: str, batch_size: int) -> tuple[list[str], Any, Any]:
    overrides = PRESETS[preset] + VARIANTS[variant] + [f"data.batch_size={batch_size}", "data.num_workers=0", "logger=none"]
    cfg = compose_config(overrides)
    schedule = check_fit_config(cfg)  # ConfigError names the offending key
    return overrides, cfg, schedule


def build_variant(preset: str, variant: str, cfg, schedule, overrides: list[str], stats: dict, seed: int) -> Variant:
    torch.manual_seed(seed)
    policy = build_policy(cfg, stats)
    policy.train()
    optimizer, scheduler = build_optimizer(policy.parameter_groups(), cfg.optim, schedule)
    stage = schedule.stages[0]
    if stage.freeze:  # one_stage_pred freezes nothing; keep the check honest if configs change
        raise RuntimeError(f"{preset}/{variant}: stage {stage.name!r} freezes {list(stage.freeze)}; the benchmark assumes none")
    return Variant(
        preset=preset,
        name=variant,
        overrides=overrides,
        policy=policy,
        optimizer=optimizer,
        scheduler=scheduler,
        stage=stage,
        clip=float(cfg.trainer.gradient_clip_val or 0.0),
        params=sum(p.numel() for p in policy.parameters()),
        trainable=sum(p.numel() for p in policy.parameters() if p.requires_grad),
        counter=VisionPassCounter(policy.backbone.visual),
    )


def train_step(v: Variant, batch: dict) -> float:
    """One optimisation step as the LightningModule runs it; returns the joint loss."""
    st = v.stage
    v.optimizer.zero_grad(set_to_none=True)
    out = v.policy(batch, pool_with=st.pool_with, action_grad=st.act_loss_weight > 0)
    loss = joint_loss(out, st)
    loss.backward()
    if v.clip > 0:
        torch.nn.utils.clip_grad_norm_([p for g in v.optimizer.param_groups for p in g["params"]], v.clip)
    v.optimizer.step()
    v.scheduler.step()
    return float(loss.detach())


def infer(v: Variant, observation: dict, seed: int) -> torch.Tensor:
    device = next(v.policy.parameters()).device  # the noise is drawn where the policy runs
    out = v.policy.predict_action(observation, generator=torch.Generator(device=device).manual_seed(seed))
    return out["actions"]


def run_once(v: Variant, batch: dict, observation: dict, record: bool, seed: int) -> None:
    """One train step and one inference call of ``v``, vision passes counted for both."""
    ms, (passes, loss) = timed(lambda: v.counter.measure(lambda: train_step(v, batch)))
    if not math.isfinite(loss):
        raise RuntimeError(f"{v.preset}/{v.name}: non-finite training loss {loss}")
    v.train_passes.append(passes)
    if record:
        v.train_ms.append(ms)
        v.losses.append(loss)
    ms, (passes, actions) = timed(lambda: v.counter.measure(lambda: infer(v, observation, seed)))
    if not torch.isfinite(actions).all():
        raise RuntimeError(f"{v.preset}/{v.name}: non-finite predicted actions")
    v.infer_passes.append(passes)
    if record:
        v.infer_ms.append(ms)


def bench_preset(preset: str, args, deadline: float) -> tuple[list[Variant], dict]:
    composed = {name: compose(preset, name, args.batch_size) for name in VARIANTS}
    data_cfgs = {name: c[1].data for name, c in composed.items()}
    first = next(iter(data_cfgs.values()))
    if any(d != first for d in data_cfgs.values()):
        raise RuntimeError(f"{preset}: variants compose different data configs; the comparison would not be on the same batch")
    cfg0 = composed["baseline"][1]
    datamodule = build_datamodule(cfg0.data, cfg0.action_head)
    stats = datamodule.stats()
    batch = next(iter(datamodule.train_dataloader()))
    observation = {"images": batch["images"][:1], "instruction": batch["instruction"][:1], "state": batch["state"][:1]}
    variants = [build_variant(preset, name, c[1], c[2], c[0], stats, args.seed) for name, c in composed.items()]
    info = {
        "batch_size": len(batch["instruction"]),
        "image_size": int(cfg0.data.image_size),
        "resize_to": list(cfg0.backbone.image.resize_to),
        "views": list(cfg0.data.views),
        "chunk_size": int(cfg0.action_head.chunk_size),
        "num_inference_steps": int(cfg0.action_head.num_inference_steps),
        "repeated_diffusion_steps": int(cfg0.action_head.repeated_diffusion_steps),
    }

    # Warm-up then measured rounds; each round runs every variant once, in alternating order.
    # Past ``deadline`` (the --budget-s share of this preset) no new round starts once
    # MIN_ROUNDS measured rounds exist, so a heavily loaded machine cannot stretch the run.
    total = args.warmup + args.repeats
    min_rounds = min(args.repeats, MIN_ROUNDS)
    truncated = False
    for r in range(total):
        if args.budget_s > 0 and r >= args.warmup + min_rounds and time.perf_counter() > deadline:
            truncated = True
            print(
                f"[bench] {preset}: time budget reached, stopping after {r - args.warmup} of {args.repeats} measured rounds",
                file=sys.stderr,
                flush=True,
            )
            break
        order = variants if r % 2 == 0 else variants[::-1]
        for v in order:
            run_once(v, batch, observation, record=r >= args.warmup, seed=r)
        gc.collect()
        if args.verbose:
            print(f"  [{preset}] round {r + 1}/{total}{' (warm-up)' if r < args.warmup else ''}", file=sys.stderr, flush=True)

    info["measured_rounds"] = len(variants[0].train_ms)
    info["truncated_by_budget"] = truncated
    for v in variants:
        v.counter.close()
        for where, counts in (("train step", v.train_passes), ("predict_action", v.infer_passes)):
            if any(c != 1 for c in counts):  # explicit raise: survives ``python -O``
                raise AssertionError(
                    f"{preset}/{v.name}: vision encoder ran {sorted(set(counts))} times per {where} "
                    f"(over {len(counts)} calls); expected exactly 1"
                )
    return variants, info


# ----------------------------------------------------------------------------- reporting
def variant_record(v: Variant) -> dict:
    return {
        "preset": v.preset,
        "variant": v.name,
        "overrides": v.overrides,
        "params": v.params,
        "trainable_params": v.trainable,
        "train_step_ms": summarize(v.train_ms),
        "infer_ms": summarize(v.infer_ms),
        "vision_passes": {
            "train_step": v.train_passes[-1],
            "predict_action": v.infer_passes[-1],
            "checked_calls": len(v.train_passes) + len(v.infer_passes),
        },
        "loss_first": v.losses[0],
        "loss_last": v.losses[-1],
    }


def ratios(base: dict, full: dict, base_v: Variant, full_v: Variant) -> dict:
    def paired(a: list[float], b: list[float]) -> float:
        return float(np.median(np.asarray(b) / np.asarray(a)))

    return {
        "train_step_median": full["train_step_ms"]["median"] / base["train_step_ms"]["median"],
        "infer_median": full["infer_ms"]["median"] / base["infer_ms"]["median"],
        "train_step_paired_median": paired(base_v.train_ms, full_v.train_ms),
        "infer_paired_median": paired(base_v.infer_ms, full_v.infer_ms),
    }


def markdown(records: list[dict], preset_ratios: dict[str, dict]) -> str:
    lines = [
        "| preset | variant | params (M) | train step ms (median/p90) | infer ms (median/p90) | vision passes (train/infer) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for r in records:
        t, i, vp = r["train_step_ms"], r["infer_ms"], r["vision_passes"]
        lines.append(
            f"| {r['preset']} | {r['variant']} | {r['params'] / 1e6:.2f} | {t['median']:.1f} / {t['p90']:.1f} | "
            f"{i['median']:.1f} / {i['p90']:.1f} | {vp['train_step']} / {vp['predict_action']} |"
        )
    lines += [
        "",
        "| preset | train step full/baseline (median; paired) | infer full/baseline (median; paired) |",
        "|---|---:|---:|",
    ]
    for preset, q in preset_ratios.items():
        lines.append(
            f"| {preset} | {q['train_step_median']:.2f}x; {q['train_step_paired_median']:.2f}x | "
            f"{q['infer_median']:.2f}x; {q['infer_paired_median']:.2f}x |"
        )
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--presets", nargs="+", choices=list(PRESETS), default=list(PRESETS), help="model presets to benchmark")
    p.add_argument("--repeats", type=int, default=20, help="measured rounds (each: one train step + one predict_action per variant)")
    p.add_argument("--warmup", type=int, default=3, help="warm-up rounds excluded from the statistics")
    p.add_argument("--batch-size", type=int, default=2, help="training batch size (inference always uses B=1)")
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument(
        "--budget-s",
        type=float,
        default=120.0,
        help="soft wall-clock budget (s) for all timed rounds, shared among presets; once a preset's share is spent "
        f"it stops after at least {MIN_ROUNDS} measured rounds (0: no budget)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for model init and inference noise")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON results path (written atomically)")
    p.add_argument("--verbose", action="store_true", help="progress on stderr")
    args = p.parse_args(argv)
    for name in ("repeats", "batch_size", "threads"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.budget_s < 0:
        p.error("--budget-s must be >= 0")
    if args.warmup < 0:
        p.error("--warmup must be >= 0")
    args.presets = list(dict.fromkeys(args.presets))  # drop duplicates, keep order
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    t_start = time.perf_counter()
    torch.set_num_threads(args.threads)
    records: list[dict] = []
    preset_ratios: dict[str, dict] = {}
    preset_info: dict[str, dict] = {}
    budget_end = time.perf_counter() + args.budget_s
    for k, preset in enumerate(args.presets):
        t0 = time.perf_counter()
        # this preset's share of what is left of the budget (unused time passes to later presets)
        deadline = t0 + max(0.0, budget_end - t0) / (len(args.presets) - k)
        variants, info = bench_preset(preset, args, deadline)
        recs = {v.name: variant_record(v) for v in variants}
        records += list(recs.values())
        by_name = {v.name: v for v in variants}
        preset_ratios[preset] = ratios(recs["baseline"], recs["full"], by_name["baseline"], by_name["full"])
        info["wall_s"] = round(time.perf_counter() - t0, 2)
        preset_info[preset] = info
        del variants, by_name
        gc.collect()
        print(f"[bench] preset {preset} done in {info['wall_s']:.1f} s", file=sys.stderr, flush=True)

    wall = time.perf_counter() - t_start
    table = markdown(records, preset_ratios)
    print(table)
    rounds = ", ".join(
        f"{p}: {i['measured_rounds']}{' (cut by --budget-s)' if i['truncated_by_budget'] else ''}" for p, i in preset_info.items()
    )
    print(
        f"\nmeasured rounds {rounds} (of --repeats {args.repeats}) after {args.warmup} warm-up; train batch {args.batch_size}, "
        f"infer B=1, torch threads {torch.get_num_threads()}; wall {wall:.1f} s. All vision-pass counts == 1."
    )
    result = {
        "benchmark": "step_latency",
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "settings": {
            "presets": args.presets,
            "repeats": args.repeats,
            "warmup": args.warmup,
            "budget_s": args.budget_s,
            "batch_size": args.batch_size,
            "infer_batch_size": 1,
            "threads": torch.get_num_threads(),
            "seed": args.seed,
            "device": "cpu",
            "train_step": "zero_grad + forward + backward + clip_grad_norm(trainer.gradient_clip_val) + AdamW.step + LR scheduler step",
            "interleaving": "each round runs baseline and full once, order alternating per round",
        },
        "environment": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "transformers": __import__("transformers").__version__,
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        },
        "presets": preset_info,
        "results": records,
        "ratios_full_over_baseline": preset_ratios,
        "wall_s": round(wall, 2),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"results written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

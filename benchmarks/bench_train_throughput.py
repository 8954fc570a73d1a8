#!/usr/bin/env python
"""Quickstart training throughput on the recorded pick_cube dataset: where a step's time goes,
and samples/s before vs after the data cache and the fused vision encoder, in one run.

Variants (all on the quickstart's config, ``experiment=quickstart``, its stage-2 step: predicted
top-k ST pooling, both losses, everything trainable):

* ``before``: ``data.cache=none backbone.fused_vision=false`` (per-sample video decoding and PNG
  reads in the training process, transformers' per-image vision attention and Conv3d patch embed);
* ``cache``:  ``data.cache=memory`` only;
* ``fused``:  ``backbone.fused_vision=true`` only;
* ``after``:  both (the quickstart's settings).

A step is what the trainer does: next batch from the real loader + forward + backward + grad-norm
clip + AdamW + LR-scheduler step. Variants run interleaved in rounds (the order rotates every
round) so slow drifts of a shared 2-core machine hit them alike; the medians and the ratios to
``before`` are reported, never asserted. The profile splits one ``after`` step into its parts by
timing each part's forward and backward on detached inputs (so the parts add up to about a step).

Usage (repository root; the dataset is the demo's, ``make demo`` or
``python -m affordvla.record task=pick_cube episodes=100 workers=2`` writes it)::

    .venv/bin/python benchmarks/bench_train_throughput.py [--dataset data/pick_cube] [--rounds 6] [--steps 5]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import torch  # noqa: E402

from affordvla.models.build import build_policy  # noqa: E402
from affordvla.training.checks import check_fit_config  # noqa: E402
from affordvla.data.datamodule import build_datamodule  # noqa: E402
from affordvla.config.store import compose_config  # noqa: E402
from affordvla.training.compile import compile_parts, compile_seconds  # noqa: E402
from affordvla.training.module import joint_loss  # noqa: E402
from affordvla.training.optim import build_optimizer  # noqa: E402
from affordvla.utils.io import atomic_write_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
_EAGER = ["trainer.compile=[]", "optim.foreach=null"]
VARIANTS = {
    "before": ["data.cache=none", "backbone.fused_vision=false", *_EAGER],
    "cache": ["data.cache=memory", "backbone.fused_vision=false", *_EAGER],
    "fused": ["data.cache=none", "backbone.fused_vision=true", *_EAGER],
    "after": ["data.cache=memory", "backbone.fused_vision=true", *_EAGER],
    # issue 20's features, each on top of `after`, then all together (the demo's settings since)
    "foreach": ["data.cache=memory", "backbone.fused_vision=true", "trainer.compile=[]", "optim.foreach=true"],
    "compile_head": ["data.cache=memory", "backbone.fused_vision=true", "trainer.compile=[action_head]",
                     "optim.foreach=null"],
    "compiled": ["data.cache=memory", "backbone.fused_vision=true", "optim.foreach=true",
                 "trainer.compile=[action_head,language_model]"],
    # + the vision blocks (no graph break per block since the backbone says its images are of one
    # size: affordvla.models.fused_vision.equal_size_images), then + the affordance head
    "compiled_vision": ["data.cache=memory", "backbone.fused_vision=true", "optim.foreach=true",
                        "trainer.compile=[action_head,language_model,vision]"],
    "compiled_all": ["data.cache=memory", "backbone.fused_vision=true", "optim.foreach=true",
                     "trainer.compile=[action_head,language_model,vision,affordance_head]"],
    # the demo's compiled step under bf16 autocast (Lightning's bf16-mixed on CPU: AMX/AVX512-BF16)
    "bf16": ["data.cache=memory", "backbone.fused_vision=true", "optim.foreach=true",
             "trainer.compile=[action_head,language_model]", "trainer.precision=bf16-mixed"],
    "bf16_eager": ["data.cache=memory", "backbone.fused_vision=true", *_EAGER, "trainer.precision=bf16-mixed"],
}
#: the variants a plain run measures: the baseline, issue 12's cache + fused vision, and the demo's settings (others: --variants)
DEFAULT_VARIANTS = ["before", "after", "compiled_all"]


class Variant:
    def __init__(self, name: str, overrides: list[str], dataset: Path, extra: list[str]):
        self.name = name
        cfg = compose_config(["experiment=quickstart", "record.enabled=false", f"data.sources.0.root={dataset}", *overrides, *extra])
        self.schedule = check_fit_config(cfg)
        self.cfg = cfg
        t0 = time.perf_counter()
        self.dm = build_datamodule(cfg.data, cfg.action_head)
        self.dm.check_data()
        stats = self.dm.stats()
        self.setup_s = time.perf_counter() - t0
        torch.manual_seed(cfg.seed)
        self.policy = build_policy(cfg, stats)
        self.policy.train()
        self.compiled = list(cfg.trainer.compile)
        if self.compiled:
            compile_parts(self.policy, self.compiled, cfg.trainer.compile_mode)
        self.warmup_s: list[float] = []
        self.compile_s = 0.0
        self.opt, self.sched = build_optimizer(self.policy.parameter_groups(), cfg.optim, self.schedule)
        self.stage = self.schedule.stages[-1]
        self.clip = float(cfg.trainer.gradient_clip_val or 0.0)
        self.loader = self.dm.train_dataloader()
        self.it = iter(self.loader)
        self.batch_size = cfg.data.batch_size
        self.times: list[float] = []
        # trainer.precision=bf16-mixed: the forward under CPU bf16 autocast, as Lightning runs it
        self.autocast = str(cfg.trainer.precision).startswith("bf16-mixed")

    def next_batch(self):
        try:
            return next(self.it)
        except StopIteration:
            self.it = iter(self.loader)
            return next(self.it)

    def step(self, batch=None) -> float:
        t0 = time.perf_counter()
        batch = self.next_batch() if batch is None else batch
        self.opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.autocast):
            out = self.policy(batch, pool_with=self.stage.pool_with)
            loss = joint_loss(out, self.stage)
        loss.backward()
        if self.clip:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.clip)
        self.opt.step()
        self.sched.step()
        return time.perf_counter() - t0


def profile_parts(v: Variant, repeats: int) -> dict[str, float]:
    """Median ms of each part of one step (forward + backward of each on detached inputs)."""
    from affordvla.models.policy import masks_to_patch_grid

    pol = v.policy
    parts: dict[str, list[float]] = {k: [] for k in ("loader", "backbone", "affordance_head", "pooling", "action_head", "optimizer")}
    for _ in range(repeats):
        t0 = time.perf_counter()
        batch = v.next_batch()
        parts["loader"].append(time.perf_counter() - t0)
        v.opt.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        enc = pol.backbone(batch["images"], batch["instruction"])
        (enc.hidden.square().mean() + enc.patch_features.square().mean() + enc.aff_states.square().mean()).backward()
        parts["backbone"].append(time.perf_counter() - t0)
        hidden, patches, aff = (x.detach().requires_grad_() for x in (enc.hidden, enc.patch_features, enc.aff_states))
        b, nv = patches.shape[:2]
        t0 = time.perf_counter()
        logits = pol.affordance_head(aff.flatten(0, 1), patches.flatten(0, 1), enc.grid).reshape(b, nv, *enc.grid)
        target = masks_to_patch_grid(batch["masks"], enc.grid)
        torch.nn.functional.binary_cross_entropy_with_logits(logits, target).backward()
        parts["affordance_head"].append(time.perf_counter() - t0)
        lg = logits.detach().requires_grad_()
        t0 = time.perf_counter()
        cond = pol.source.condition(pol.embedder, patches, lg.flatten(2), {"masks": target.flatten(2)}, "predicted")
        cond.tokens.square().mean().backward()
        parts["pooling"].append(time.perf_counter() - t0)
        z = torch.cat([hidden, cond.tokens.detach()], dim=1)
        zm = torch.cat([enc.hidden_mask, torch.ones(cond.tokens.shape[:2], dtype=torch.bool)], dim=1)
        state = pol.normalizer.state.normalize(batch["state"].float())
        actions = pol.normalizer.action.normalize(batch["actions"].float())
        t0 = time.perf_counter()
        pol.action_head(z, zm, state, actions, action_mask=batch["action_mask"]).backward()
        parts["action_head"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(pol.parameters(), v.clip)
        v.opt.step()
        v.sched.step()
        parts["optimizer"].append(time.perf_counter() - t0)
    return {k: round(statistics.median(x) * 1e3, 1) for k, x in parts.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default=str(ROOT / "data" / "pick_cube"))
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=5, help="timed steps per variant per round")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--profile-repeats", type=int, default=8)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--compile-warmup", type=int, default=5, help="extra warm-up steps of compiled variants")
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS))
    ap.add_argument("--override", action="append", default=[], help="extra fit override for every variant")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_throughput.json"))
    args = ap.parse_args(argv)
    dataset = Path(args.dataset)
    if not (dataset / "meta" / "info.json").is_file():
        print(f"{dataset} is not a recorded dataset; run `make demo` or "
              f"`python -m affordvla.record task=pick_cube episodes=100 workers=2 out={dataset}` first", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    variants = [Variant(n, VARIANTS[n], dataset, args.override) for n in args.variants]
    for v in variants:
        # compiled variants: extra warm-up steps, so the recompile at the first new sequence length
        # (dynamic shapes from then on) happens before timing; compile time is reported on its own
        c0 = compile_seconds()
        for _ in range(args.warmup + (args.compile_warmup if v.compiled else 0)):
            v.warmup_s.append(v.step())
        v.compile_s = compile_seconds() - c0
    for r in range(args.rounds):
        order = variants[r % len(variants):] + variants[: r % len(variants)]
        for v in order:
            v.times += [v.step() for _ in range(args.steps)]
    base = next((v for v in variants if v.name == "before"), variants[0])
    base_med = statistics.median(base.times)
    rows = {}
    for v in variants:
        med = statistics.median(v.times)
        rows[v.name] = {
            "overrides": VARIANTS[v.name], "steps": len(v.times), "step_ms_median": round(med * 1e3, 1),
            "step_ms_p90": round(sorted(v.times)[int(0.9 * (len(v.times) - 1))] * 1e3, 1),
            "samples_per_s": round(v.batch_size / med, 1), "speedup_vs_before": round(base_med / med, 2),
            "data_setup_s": round(v.setup_s, 1), "compile_s": round(v.compile_s, 1),
            "warmup_s": round(sum(v.warmup_s), 1),
        }
    prof_v = next((v for v in variants if v.name == "after"), variants[-1])
    profile = profile_parts(prof_v, args.profile_repeats)
    result = {
        "benchmark": "train_throughput", "date": _dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version(),
                    "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset: libgomp spins, then sleeps)")},
        "dataset": str(dataset), "frames": len(base.dm._datasets()[0][0]), "batch_size": base.batch_size,
        "rounds": args.rounds, "steps_per_round": args.steps, "variants": rows,
        "profile_variant": prof_v.name, "profile_ms": profile, "profile_sum_ms": round(sum(profile.values()), 1),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(args.out), json.dumps(result, indent=1))
    print(f"{'variant':12} {'step ms':>8} {'p90':>7} {'samples/s':>10} {'x before':>9} {'compile s':>10}")
    for name, row in rows.items():
        print(f"{name:12} {row['step_ms_median']:8.1f} {row['step_ms_p90']:7.1f} {row['samples_per_s']:10.1f} "
              f"{row['speedup_vs_before']:9.2f} {row['compile_s']:10.1f}")
    print("profile of one step (ms, median):", ", ".join(f"{k} {v}" for k, v in profile.items()),
          f"| sum {result['profile_sum_ms']}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m affordvla.fit experiment=NAME [overrides]``: compose, validate, train.

Everything is checked before any model or data is built: Hydra rejects unknown keys, group
options and experiment names (listing the valid ones), and :func:`affordvla.config.validate.validate`
rejects inconsistent combinations. The resolved config is written to ``<run_dir>/config.yaml``
and into every checkpoint, together with the normalisation stats (``<run_dir>/norm_stats.json``).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import warnings
from pathlib import Path
from typing import Sequence

from omegaconf import DictConfig, OmegaConf

from affordvla import cli
from affordvla.config.schema import FitConfig
from affordvla.config.store import config_dir, register_configs
from affordvla.config.validate import validate
from affordvla.errors import ConfigError, InputError
from affordvla.utils.io import atomic_write_text

log = logging.getLogger("affordvla")


def compose_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The composed ``fit`` config (compose API, for tests and tools); Hydra errors propagate."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_configs()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(config_dir()), version_base="1.3"):
        return compose("fit", overrides=list(overrides), return_hydra_config=False)


class _DropMessages(logging.Filter):
    def __init__(self, *needles: str) -> None:
        super().__init__()
        self.needles = needles

    def filter(self, record: logging.LogRecord) -> bool:
        return not any(n in record.getMessage() for n in self.needles)


def quiet_third_party() -> None:
    """Silence known-harmless notices from dependencies (not our own warnings)."""
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_DropMessages("litlogger", "LitLogger"))


def run(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """Train with a composed config. Returns final metrics and paths."""
    import lightning as L
    import torch

    quiet_third_party()
    from affordvla.models.build import build_policy, checkpoint_meta
    from affordvla.training.trainer import build_trainer
    from affordvla.data.datamodule import build_datamodule
    from affordvla.training.module import AffordVLAModule

    run_dir = Path(run_dir or cfg.run_dir)
    if cfg.dry_run:
        return dry_run(cfg, run_dir)
    ckpt_path, run_dir = _resume_target(cfg, run_dir)
    if ckpt_path is not None and _rank_zero():
        from affordvla.training.resume import remove_stale_checkpoint_temps

        remove_stale_checkpoint_temps(run_dir / "checkpoints")
    if cfg.record.enabled:
        ensure_recorded(cfg, run_dir)
    schedule = validate(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    torch.set_float32_matmul_precision("high")

    datamodule = build_datamodule(cfg.data, cfg.action_head)
    datamodule.validate()  # the data's start-up pass: every defect named with file/episode/frame
    stats = datamodule.stats()
    atomic_write_text(run_dir / "norm_stats.json", json.dumps(stats, indent=1))
    policy = build_policy(cfg, stats)
    if cfg.trainer.compile:
        from affordvla.training.compile import compile_parts

        log.info("torch.compile for training: %s (mode %s)", ", ".join(compile_parts(
            policy, list(cfg.trainer.compile), cfg.trainer.compile_mode)), cfg.trainer.compile_mode or "default")
    module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
    n_params = sum(p.numel() for p in policy.parameters())
    log.info("run dir %s | %.2fM parameters | schedule %s", run_dir, n_params / 1e6,
             ", ".join(f"{s.name}[{s.start}:{s.end}] pool={s.pool_with}" for s in schedule.stages))
    resume_info = None
    if ckpt_path is not None:
        from affordvla.training.resume import stored_run_info

        resume_info = stored_run_info(ckpt_path)
    trainer = build_trainer(cfg, run_dir, resume=resume_info)
    if trainer.is_global_zero:
        _print_batch_plan(cfg, trainer, ckpt_path)
    # weights_only: a checkpoint holds tensors and plain containers only; nothing arbitrary is unpickled
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    skipped = getattr(datamodule, "bad_frames_skipped", lambda: 0)()
    if skipped:
        metrics["data/bad_frames_skipped"] = float(skipped)
        log.warning("%d frame(s) failed to decode during training and were skipped (data.skip_bad_frames=true; "
                    "each is named in the log above)", skipped)
    result: dict = {"run_dir": str(run_dir)}
    if cfg.trainer.compile and trainer.is_global_zero:
        from affordvla.training.compile import compile_seconds
        from affordvla.training.progress import record_phase

        record_phase(run_dir, "compile", compile_seconds(), parts=list(cfg.trainer.compile),
                     note="inside train (the first steps of each graph), not added to it")
    from affordvla.training.ema import WeightEMA

    for cb in trainer.callbacks:
        if isinstance(cb, WeightEMA):  # the final validation, the report and metrics.json: the average
            cb.hold(module)
    if cfg.report.enabled:
        # every rank: trainer.validate is collective under DDP/DeepSpeed (rank 0 alone would hang)
        metrics.update(_final_validation(trainer, module, datamodule))
        if trainer.is_global_zero:
            result["report"] = str(_write_report(cfg, run_dir, module, datamodule, metrics, schedule))
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=1, sort_keys=True))
    ckpt_dir = run_dir / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    if last.is_dir() and cfg.trainer.deepspeed.consolidate_at_end:
        trainer.strategy.barrier("affordvla_before_consolidate")
        if trainer.is_global_zero:
            from affordvla.inference.checkpoint import consolidate

            consolidate(last, ckpt_dir / "last.consolidated.ckpt")
        trainer.strategy.barrier("affordvla_after_consolidate")
        last = ckpt_dir / "last.consolidated.ckpt"
    result.update(metrics=metrics, checkpoint=str(last) if last.exists() else None)
    return result


def dry_run(cfg: DictConfig, run_dir: Path) -> dict:
    """Everything ``fit`` would check and build, without weights, data loading or training: the
    typed config and its cross-field checks; the data's start-up pass when the data is there (else
    said so); the policy built on the meta device from the architecture fields (so a 4B model costs
    no memory) with parameters per group and peak LRs; the strategy, precision, batch plan and a
    ZeRO memory estimate. Writes ``<run_dir>/dry_run.json``."""
    import torch

    from affordvla.models.build import build_policy

    report: dict = {"name": cfg.name, "run_dir": str(run_dir), "checked": [], "not_checked": []}
    if not cfg.backbone.pretrained_path and not cfg.backbone.allow_random_init:
        report["not_checked"].append(f"backbone weights: backbone.pretrained_path is not set (env AFFORDVLA_QWEN3VL_4B); "
                                     f"fit refuses to start without them")
        cfg = cfg.copy()
        cfg.backbone.allow_random_init = True
    missing = [f"data.sources[{i}].root={s.root}" for i, s in enumerate(cfg.data.sources)
               if cfg.data.name == "lerobot" and not cfg.record.enabled and not Path(str(s.root)).is_dir()]
    schedule = validate(cfg, check_data_paths=not missing)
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
            from affordvla.data.datamodule import build_datamodule

            dm = build_datamodule(cfg.data, cfg.action_head)
            dm.validate()
            stats = dm.stats()
            report["checked"].append("data: start-up pass (schema, dims, NaN/inf, masks, videos)")
        except Exception as exc:  # noqa: BLE001 - reported, not raised: the data may live on the cluster only
            from omegaconf.errors import MissingMandatoryValue

            from affordvla.data.lerobot import DatasetFormatError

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
    from affordvla.training.optim import GROUP_LR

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
        from affordvla.training.strategies import build_deepspeed_strategy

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


def _rank_zero() -> bool:
    """This process is (local) rank 0 of a launched job, or the only one."""
    return int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")) or 0) == 0


def _resume_target(cfg: DictConfig, run_dir: Path) -> tuple[Path | None, Path]:
    """(checkpoint to resume from or None, run dir to write into). ``resume=auto`` continues the
    newest earlier run of the same name in its own folder."""
    if cfg.ckpt_path:
        path = Path(cfg.ckpt_path)
        if not path.exists():
            raise ConfigError(f"ckpt_path={cfg.ckpt_path!r} does not exist")
        return path, run_dir
    if cfg.resume != "auto":
        return None, run_dir
    from affordvla.training.resume import find_resume_checkpoint

    found = find_resume_checkpoint(run_dir, cfg.name)
    if found is None:
        log.info("resume=auto: no earlier checkpoint of %r; starting fresh in %s", cfg.name, run_dir)
        return None, run_dir
    target = found.parent.parent
    if target != run_dir:
        log.info("resume=auto: continuing %s from %s", target, found)
        print(f"[affordvla] resume=auto: continuing {target} from {found.name}", flush=True)
    return found, target


def _print_batch_plan(cfg: DictConfig, trainer, ckpt_path: Path | None) -> None:
    per_device = cfg.data.batch_size
    world = trainer.world_size
    accum = trainer.accumulate_grad_batches
    msg = (f"[affordvla] effective batch size {per_device * world * accum} = {per_device} per device x {world} "
           f"device(s) x {accum} accumulation step(s); strategy {type(trainer.strategy).__name__}, "
           f"precision {cfg.trainer.precision}")
    if ckpt_path is not None:
        msg += f"; resuming from {ckpt_path}"
    print(msg, flush=True)


def ensure_recorded(cfg: DictConfig, run_dir: Path | None = None) -> None:
    """``record.enabled``: record or reuse the sim task's dataset, and train on it (``cfg.data``'s
    source root is set to it); with ``run_dir``, the phase's time goes to its phase log."""
    import time

    from affordvla.data.record import ensure_dataset
    from affordvla.training.progress import record_phase

    if cfg.data.name != "lerobot" or len(cfg.data.sources) != 1:
        raise ConfigError(f"record.enabled trains on the recorded dataset: it needs data.name=lerobot with one "
                          f"source (e.g. data=pick_cube), got data.name={cfg.data.name!r} with {len(cfg.data.sources)} sources")
    rec = OmegaConf.to_container(cfg.record, resolve=True)
    rec.pop("enabled")
    if not rec.get("out"):
        rec.pop("out", None)
    t0 = time.perf_counter()
    lines: list[str] = []

    def say(msg: str) -> None:
        lines.append(msg)
        print(msg, flush=True)

    try:
        root = ensure_dataset(rec, log=say)
    except ConfigError as exc:
        raise ConfigError(f"record: {exc}") from None
    cfg.data.sources[0].root = str(root)
    if run_dir is None:
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    meta_path = Path(root) / "meta" / "affordvla_record.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    record_phase(run_dir, "record", time.perf_counter() - t0, dataset=str(root),
                 reused=bool(lines) and "reusing" in lines[0],
                 episodes=meta.get("episodes_kept"), expert_success=(meta.get("expert_success") or {}).get("rate"))


def _final_validation(trainer, module, datamodule) -> dict[str, float]:
    """Held-out metrics of the final weights (the report's mask IoU per view, action MSE)."""
    out = trainer.validate(module, datamodule=datamodule, verbose=False)
    return {k: float(v) for k, v in (out[0] if out else {}).items()}


def _write_report(cfg: DictConfig, run_dir: Path, module, datamodule, metrics: dict, schedule) -> Path:
    import torch

    from affordvla.reporting.report import write_report
    from affordvla.training.progress import record_phase

    sim_result, sim_status = None, None
    lines = run_dir / "sim_eval" / "results.jsonl"
    if lines.exists():
        entries = [json.loads(x) for x in lines.read_text().splitlines() if x.strip()]
        if entries:
            sim_status = max(entries, key=lambda e: (e.get("step", -1), e.get("status") == "ok"))
            ok = [e for e in entries if e.get("status") == "ok"]
            if ok:
                last = max(ok, key=lambda e: e.get("step", -1))
                res_path = Path(last["out"]) / "results.json"
                if res_path.exists():
                    sim_result = json.loads(res_path.read_text())
                    sim_result["out"] = str(res_path.parent)
                    record_phase(run_dir, "sim_eval", last.get("wall_s") or sim_result.get("wall_s", 0.0),
                                 step=sim_result.get("global_step"),
                                 episodes=sim_result.get("episodes"), workers=sim_result.get("workers"))
    elif cfg.callbacks.sim_eval.enabled:
        sim_status = {"status": "no evaluation finished"}
    val_batch = None
    try:
        val_batch = next(iter(datamodule.val_dataloader()))
    except StopIteration:
        pass
    module.policy.eval()
    with torch.inference_mode():
        path = write_report(run_dir, final_metrics=metrics, stages=[s.__dict__ for s in schedule.stages],
                            views=list(cfg.data.views), policy=module.policy, val_batch=val_batch,
                            sim_result=sim_result, sim_status=sim_status,
                            targets=OmegaConf.to_container(cfg.report.targets), title=f"affordvla report: {cfg.name}")
    return path


def compose_checked(argv: Sequence[str]) -> DictConfig:
    """The composed fit config for command-line overrides, Hydra's errors as :class:`ConfigError`
    (exit 2) naming the key and the valid keys or options. Hydra's own flags (``-m``, ``--cfg``) and
    ``hydra.*`` keys are left to Hydra."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    overrides = [a for a in argv if not a.startswith("-") and not a.lstrip("+~").startswith("hydra.")]
    try:
        return compose_config(overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(_hydra_message(exc)) from None


def _hydra_message(exc: BaseException) -> str:
    """Hydra's composition error in one paragraph: an unknown key as the shared runner words it
    (did-you-mean, the valid keys of its section), a bad value with the converter's reason, a bad
    group option with Hydra's list of the available ones."""
    import re

    msg = str(exc)
    cause = str(exc.__cause__ or "").strip().splitlines()
    m = re.search(r"Could not override '([^']+)'", msg)
    if m:
        key = m.group(1).lstrip("+~")
        if not any(k.key == key or k.key.endswith(".KEY") and key.startswith(k.key[:-3]) for k in cli.keys(FitConfig)):
            return cli.unknown_key_message(FitConfig, key)
    m = re.search(r"Error merging override (\S+)", msg)
    if m and cause:
        return f"{m.group(1)}: {cause[0]}"
    msg = msg.split("Config search path:")[0]
    lines = [ln.strip() for ln in msg.strip().splitlines() if ln.strip() and not ln.startswith("See https://hydra.cc")]
    return " ".join(lines) + (f" ({cause[0]})" if cause and cause[0] not in msg else "")


def _groups_help() -> str:
    from affordvla.config.store import experiment_files

    groups = sorted(p for p in config_dir().iterdir() if p.is_dir() and p.name != "ablate")
    lines = ["config groups (group=option; fit.yaml's defaults in configs/fit.yaml):"]
    for g in groups:
        lines.append(f"  {g.name:<16} " + ", ".join(sorted(x.stem for x in g.glob("*.yaml"))))
    import textwrap

    lines += textwrap.wrap(", ".join(sorted(experiment_files())), 110, initial_indent=f"  {'experiment':<16} ",
                           subsequent_indent=" " * 19)
    lines.append("Hydra's flags pass through (-m/--multirun, --cfg job, hydra.run.dir=...).")
    return "\n".join(lines)


def _fit_body(argv: Sequence[str] | None):
    def body(cfg: DictConfig) -> int:
        args = sys.argv[1:] if argv is None else list(argv)
        if not cfg.dry_run and not {"-m", "--multirun"} & set(args):
            validate(cfg)  # a config that cannot run stops here, before Hydra creates the run folder
        if argv is not None:
            sys.argv = [sys.argv[0], *argv]
        _hydra_main()
        return 0

    return body


def fit_command(name: str, doc: str | None, body=None) -> cli.Command:
    """fit's and validate's command: the FitConfig schema, Hydra's composition as the parser."""
    return cli.Command(name, FitConfig, doc or "", parser=compose_checked, epilog=_groups_help, body=body)


COMMAND = fit_command("fit", __doc__)


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    return cli.run(COMMAND, _fit_body(None if argv is None else list(argv)), argv)


def _hydra_main() -> None:
    import hydra

    register_configs()

    @hydra.main(config_path=str(config_dir()), config_name="fit", version_base="1.3")
    def main(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig

        try:
            result = run(cfg, Path(HydraConfig.get().runtime.output_dir))
        except InputError as exc:
            print(f"affordvla.fit: {exc}", file=sys.stderr)
            sys.exit(2)
        if result.get("dry_run") is not None:
            print(f"[affordvla] dry run written to {result['run_dir']}/dry_run.json")
            return
        if _rank_zero():
            print(f"[affordvla] finished: {result['run_dir']}  checkpoint: {result['checkpoint']}")
        if result.get("report"):
            print(f"[affordvla] report: {result['report']}")

    main()


if __name__ == "__main__":
    sys.exit(main())

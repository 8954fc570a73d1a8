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

from affordvla.config.store import config_dir, register_configs
from affordvla.config.validate import ConfigError, validate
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
    from affordvla.build import build_policy, build_trainer, checkpoint_meta
    from affordvla.data.datamodule import build_datamodule
    from affordvla.training.module import AffordVLAModule

    schedule = validate(cfg)
    run_dir = Path(run_dir or cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    torch.set_float32_matmul_precision("high")

    datamodule = build_datamodule(cfg.data, cfg.action_head)
    datamodule.validate()  # the data's start-up pass: every defect named with file/episode/frame
    stats = datamodule.stats()
    atomic_write_text(run_dir / "norm_stats.json", json.dumps(stats, indent=1))
    policy = build_policy(cfg, stats)
    module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
    n_params = sum(p.numel() for p in policy.parameters())
    log.info("run dir %s | %.2fM parameters | schedule %s", run_dir, n_params / 1e6,
             ", ".join(f"{s.name}[{s.start}:{s.end}] pool={s.pool_with}" for s in schedule.stages))
    trainer = build_trainer(cfg, run_dir)
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.ckpt_path)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if getattr(v, "numel", lambda: 1)() == 1}
    atomic_write_text(run_dir / "metrics.json", json.dumps(metrics, indent=1, sort_keys=True))
    ckpt_dir = run_dir / "checkpoints"
    return {"run_dir": str(run_dir), "metrics": metrics, "checkpoint": str(ckpt_dir / "last.ckpt") if (ckpt_dir / "last.ckpt").exists() else None}


def _hydra_main() -> None:
    import hydra

    register_configs()

    @hydra.main(config_path=str(config_dir()), config_name="fit", version_base="1.3")
    def main(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig

        from affordvla.data.lerobot import DatasetFormatError

        try:
            result = run(cfg, Path(HydraConfig.get().runtime.output_dir))
        except ConfigError as exc:
            print(f"affordvla.fit: invalid configuration: {exc}", file=sys.stderr)
            sys.exit(2)
        except DatasetFormatError as exc:
            print(f"affordvla.fit: invalid data: {exc}", file=sys.stderr)
            sys.exit(2)
        print(f"[affordvla] finished: {result['run_dir']}  checkpoint: {result['checkpoint']}")

    main()


if __name__ == "__main__":
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    _hydra_main()

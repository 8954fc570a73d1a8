"""Two-stage training (parts frozen after DDP wraps the model) under 2-process DDP on CPU (gloo).

Run by tests/training/test_distributed.py as a subprocess: Lightning's DDP launcher re-executes this script.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import TEST_SCALE  # noqa: E402

from affordvla.models.build import build_policy, checkpoint_meta
from affordvla.training.trainer import build_trainer
from affordvla.training.checks import check_fit_config  # noqa: E402
from affordvla.data.datamodule import build_datamodule  # noqa: E402
from affordvla.config.store import compose_config  # noqa: E402
from affordvla.training.module import AffordVLAModule  # noqa: E402

cfg = compose_config([*TEST_SCALE, "schedule=two_stage", "schedule.stages.0.fraction=null", "schedule.stages.0.steps=2",
                      "trainer.max_steps=4", "optim.warmup_ratio=null", "optim.warmup_steps=0", "logger=none",
                      "trainer.strategy=ddp", "trainer.devices=2"])
schedule = check_fit_config(cfg)
dm = build_datamodule(cfg.data, cfg.action_head)
policy = build_policy(cfg, dm.stats())
module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
trainer = build_trainer(cfg, Path(sys.argv[1]), checkpointing=False)
trainer.fit(module, datamodule=dm)
print(f"DDP OK rank {trainer.global_rank} step {trainer.global_step}", flush=True)

"""The Lightning loop: stages, freezing, LR groups, checkpoints, resume, every experiment file."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml

from affordvla.models.build import build_policy, checkpoint_meta
from affordvla.training.trainer import build_trainer
from affordvla.inference.checkpoint import load_policy, read_checkpoint
from affordvla.config.store import experiment_files
from affordvla.training.checks import check_fit_config
from affordvla.data.datamodule import build_datamodule
from affordvla.training.fit import run
from affordvla.training.module import AffordVLAModule


def _parts(cfg):
    schedule = check_fit_config(cfg)
    dm = build_datamodule(cfg.data, cfg.action_head)
    policy = build_policy(cfg, dm.stats())
    module = AffordVLAModule(policy, schedule, cfg.optim, checkpoint_meta(cfg, policy))
    return module, dm, schedule


class _Snapshot(L.Callback):
    """Copies of the parameter groups at every step boundary."""

    def __init__(self) -> None:
        self.states: dict[int, dict[str, list[torch.Tensor]]] = {}

    def _take(self, module):
        return {name: [p.detach().clone() for p in ps] for name, ps in module.policy.parameter_groups().items()}

    def on_train_batch_start(self, trainer, module, batch, batch_idx):
        self.states[trainer.global_step] = self._take(module)

    def on_train_end(self, trainer, module):
        self.states[trainer.global_step] = self._take(module)


def _moved(a, b) -> bool:
    return any(not torch.equal(x, y) for x, y in zip(a, b))


def test_two_stage_freezes_then_unfreezes(compose, tmp_path):
    cfg = compose("schedule=two_stage", "schedule.stages.0.fraction=null", "schedule.stages.0.steps=3", "trainer.max_steps=6",
                  "optim.warmup_ratio=null", "optim.warmup_steps=0", "logger=none")
    module, dm, schedule = _parts(cfg)
    assert [(s.start, s.end) for s in schedule.stages] == [(0, 3), (3, 6)]
    snap = _Snapshot()
    trainer = build_trainer(cfg, tmp_path, extra_callbacks=[snap], checkpointing=False)
    trainer.fit(module, datamodule=dm)
    s0, s3, s6 = snap.states[0], snap.states[3], snap.states[6]
    for frozen in ("vlm", "action_head", "w_aff"):
        assert not _moved(s0[frozen], s3[frozen]), f"{frozen} moved during the stage-1 warmup"
        assert _moved(s3[frozen], s6[frozen]), f"{frozen} did not train in stage 2"
    for trained in ("affordance_head", "aff_queries"):
        assert _moved(s0[trained], s3[trained]), f"{trained} did not train in stage 1"
    assert all(p.requires_grad for ps in module.policy.parameter_groups().values() for p in ps)


def test_lr_groups_carry_their_learning_rates(compose):
    cfg = compose("optim=adamw", "optim.warmup_ratio=null", "optim.warmup_steps=0", "trainer.max_steps=10")
    module, _, _ = _parts(cfg)
    opt = module.configure_optimizers()["optimizer"]
    lrs = {g["name"]: g["initial_lr"] for g in opt.param_groups}  # peaks (stage 1 runs frozen parts at LR 0)
    assert lrs == {"vlm": 1e-5, "action_head": 1e-4, "w_aff": 2.5e-5, "affordance_head": 2.5e-5, "aff_queries": 2.5e-5}
    assert opt.defaults["betas"] == (0.9, 0.95)
    parts = module.policy.parameter_groups()
    by_group = {g["name"]: {id(p) for p in g["params"]} for g in opt.param_groups}
    assert by_group["vlm"] == {id(p) for p in parts["vlm"]}
    assert by_group["action_head"] == {id(p) for p in parts["action_head"]}
    for n in ("w_aff", "affordance_head", "aff_queries"):
        assert by_group[n] == {id(p) for p in parts[n]}
    # every trainable parameter is in exactly one group
    assert sum(len(v) for v in by_group.values()) == len({id(p) for p in module.policy.parameters() if p.requires_grad})


def test_lr_schedule_warms_up_and_decays_to_min_per_stage(compose):
    from affordvla.training.optim import lr_factor

    cfg = compose("optim=adamw", "optim.warmup_ratio=null", "optim.warmup_steps=2", "trainer.max_steps=20",
                  "schedule.stages.0.fraction=null", "schedule.stages.0.steps=10")
    schedule = check_fit_config(cfg)
    peak = cfg.optim.lr_rest
    f = [lr_factor(s, peak, cfg.optim, schedule) * peak for s in range(20)]
    assert f[0] == pytest.approx(peak / 2) and f[1] == pytest.approx(peak)  # warmup
    assert f[2] > f[5] > f[9] >= cfg.optim.min_lr  # cosine down within stage 1
    assert f[10] == pytest.approx(peak / 2)  # stage 2 warms up again
    assert f[19] == pytest.approx(cfg.optim.min_lr, rel=0.2)
    # the parts stage 1 freezes have LR 0 there (exact freezing under sharded optimizers), not in stage 2
    for part in schedule.stages[0].freeze:
        assert lr_factor(3, peak, cfg.optim, schedule, part) == 0.0
        assert lr_factor(12, peak, cfg.optim, schedule, part) == pytest.approx(lr_factor(12, peak, cfg.optim, schedule))
    assert lr_factor(3, peak, cfg.optim, schedule, "affordance_head") == lr_factor(3, peak, cfg.optim, schedule)


def test_stage_one_action_loss_has_no_graph(compose):
    cfg = compose()
    module, dm, _ = _parts(cfg)
    batch = next(iter(dm.train_dataloader()))
    out = module.policy(batch, pool_with="gt", action_grad=False)
    assert out.loss_act is not None and not out.loss_act.requires_grad
    assert out.loss_aff.requires_grad


# the paper-scale runs (4B backbone, GPUs) get a dry run instead: tests/config/test_paper_experiments.py
PAPER_SCALE = {"libero_afford_vla", "bridge_afford_vla"}


@pytest.mark.parametrize("name", sorted(set(experiment_files()) - PAPER_SCALE))
def test_fast_dev_run_every_experiment_file(compose, tmp_path, name):
    cfg = compose(f"experiment={name}", "trainer.fast_dev_run=2", "logger=none")
    result = run(cfg, tmp_path)
    assert (tmp_path / "config.yaml").is_file()
    written = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert written["name"] == name
    assert any(k.startswith("train/loss") for k in result["metrics"])
    assert all(v == v for v in result["metrics"].values()), "NaN metric"


def test_fit_logs_both_losses_and_checkpoint_carries_config_and_stats(compose, tmp_path):
    cfg = compose("experiment=ablation_pooling_soft", "trainer.max_steps=4", "trainer.val_check_interval=4", "trainer.limit_val_batches=1")
    result = run(cfg, tmp_path)
    metrics_csv = (tmp_path / "logs" / "metrics.csv").read_text()
    assert "train/loss_act" in metrics_csv and "train/loss_aff" in metrics_csv
    for key in ("val/mask_iou", "val/mask_iou/primary", "val/mask_iou/wrist", "val/mask_hit", "val/action_mse"):
        assert 0.0 <= result["metrics"][key] <= (1.0 if "mask" in key else 100.0), key
    ckpt = read_checkpoint(result["checkpoint"])
    meta = ckpt["affordvla"]
    assert meta["config"]["pooling"]["name"] == "soft"
    assert meta["config"]["name"] == "ablation_pooling_soft"
    stats = json.loads((tmp_path / "norm_stats.json").read_text())
    assert meta["norm_stats"]["action"]["min"] == pytest.approx(stats["action"]["min"])
    assert meta["stage"] == 1 and len(meta["schedule"]) == 2
    # reloading rebuilds the same policy: identical actions for the same noise
    policy, loaded_cfg = load_policy(result["checkpoint"])
    assert loaded_cfg.pooling.name == "soft"
    dm = build_datamodule(cfg.data, cfg.action_head)
    obs = next(iter(dm.val_dataloader()))
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(0))["actions"]
    module, _, _ = _parts(cfg)
    module.policy.load_state_dict(policy.state_dict())
    b = module.policy.predict_action(obs, generator=torch.Generator().manual_seed(0))["actions"]
    assert torch.allclose(a, b)
    assert a.shape == (obs["state"].shape[0], cfg.action_head.chunk_size, cfg.action_head.action_dim)


def test_resume_restores_stage_and_freezing(compose, tmp_path):
    cfg = compose("schedule.stages.0.fraction=null", "schedule.stages.0.steps=2", "optim.warmup_ratio=null",
                  "optim.warmup_steps=0", "callbacks.checkpoint_every_n_steps=1", "logger=none",
                  "trainer.limit_val_batches=0", "trainer.max_steps=4")

    class StopAt(L.Callback):  # a crash right after the stage-1 checkpoint at step 2
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step >= 2:
                trainer.should_stop = True

    module, dm, _ = _parts(cfg)
    build_trainer(cfg, tmp_path / "a", extra_callbacks=[StopAt()]).fit(module, datamodule=dm)
    ckpt = tmp_path / "a" / "checkpoints" / "last.ckpt"
    assert read_checkpoint(ckpt)["global_step"] == 2
    assert read_checkpoint(ckpt)["affordvla"]["stage"] == 1  # the next step belongs to stage 2

    module, dm, _ = _parts(cfg)
    assert module._applied_stage is None
    seen = []

    class Probe(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            seen.append((trainer.global_step, pl_module._applied_stage,
                         all(p.requires_grad for p in pl_module.policy.parameter_groups()["vlm"])))

    trainer = build_trainer(cfg, tmp_path / "b", extra_callbacks=[Probe()], checkpointing=False)
    trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt))
    # resumed at step 2 directly into stage 2 with the VLM trainable, and ran to max_steps
    assert seen[0] == (3, 1, True) and seen[-1][0] == 4


def test_checkpoint_with_other_action_dims_is_rejected(compose, tmp_path):
    cfg = compose("trainer.max_steps=1", "logger=none", "trainer.limit_val_batches=0", "schedule=one_stage_pred")
    ckpt = run(cfg, tmp_path / "a")["checkpoint"]
    cfg2 = compose("trainer.max_steps=2", "logger=none", "trainer.limit_val_batches=0", "schedule=one_stage_pred",
                   "action_head.action_dim=6")
    module, dm, _ = _parts(cfg2)
    trainer = build_trainer(cfg2, tmp_path / "b", checkpointing=False)
    with pytest.raises((ValueError, RuntimeError)) as err:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    assert "action" in str(err.value)

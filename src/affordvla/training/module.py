"""The LightningModule: L_joint = w_act * L_act + w_aff * L_aff under a stage schedule.

It receives a built :class:`AffordVLAPolicy` and a :class:`TrainingSchedule`; it does not build
parts from strings. Stage changes (freezing, pooling source, loss weights) are applied at the
start of every batch from the global step, so they also hold after a resume.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
from torchmetrics.classification import BinaryJaccardIndex

from affordvla.config.schema import OptimConfig
from affordvla.models.build import CHECKPOINT_KEY
from affordvla.models.policy import AffordVLAPolicy, PolicyOutput
from affordvla.training.guards import NonFiniteGuard, check_finite_weights
from affordvla.training.optim import build_optimizer
from affordvla.training.schedule import FREEZABLE, Stage, TrainingSchedule


def _key(view: str) -> str:
    """A module-name-safe key for a view name (ModuleDict keys cannot contain '.')."""
    return view.replace(".", "_")


def joint_loss(out: PolicyOutput, stage: Stage) -> torch.Tensor:
    """L_joint = w_act * L_act + w_aff * L_aff with the stage's weights."""
    loss = stage.act_loss_weight * out.loss_act
    if out.loss_aff is not None:
        loss = loss + stage.aff_loss_weight * out.loss_aff
    return loss


class AffordVLAModule(L.LightningModule):
    def __init__(
        self,
        policy: AffordVLAPolicy,
        schedule: TrainingSchedule,
        optim: OptimConfig,
        checkpoint_meta: dict[str, Any] | None = None,
        skip_nonfinite_steps: int = 0,
    ) -> None:
        super().__init__()
        self.guard = NonFiniteGuard(skip_nonfinite_steps)
        self.policy = policy
        self.schedule = schedule
        self.optim_cfg = optim
        self.checkpoint_meta = dict(checkpoint_meta or {})
        self._applied_stage: int | None = None
        self._parts = policy.parameter_groups()
        self.val_iou = BinaryJaccardIndex(threshold=0.5)
        self.val_iou_per_view = torch.nn.ModuleDict({_key(v): BinaryJaccardIndex(threshold=0.5) for v in policy.view_names})

    # ----------------------------------------------------------------- stages
    @property
    def stage(self) -> Stage:
        return self.schedule.stage_at(self.global_step)

    def apply_stage(self, stage: Stage) -> None:
        """Freeze the stage's ``freeze`` parts and unfreeze the rest (idempotent)."""
        for part in FREEZABLE:
            trainable = part not in stage.freeze
            for p in self._parts[part]:
                p.requires_grad_(trainable)
        self._applied_stage = stage.index

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        stage = self.stage
        if stage.index != self._applied_stage:
            if self._applied_stage is not None:
                self.print(f"[affordvla] step {self.global_step}: entering stage {stage.index} {stage.name!r}")
            self.apply_stage(stage)

    # ----------------------------------------------------------------- steps
    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        stage = self.stage
        out = self.policy(batch, pool_with=stage.pool_with, action_grad=stage.act_loss_weight > 0)
        loss = joint_loss(out, stage)
        bs = len(batch["instruction"])
        if out.loss_act is not None:
            self.log("train/loss_act", out.loss_act.detach(), prog_bar=True, batch_size=bs)
        if out.loss_aff is not None:
            self.log("train/loss_aff", out.loss_aff.detach(), prog_bar=True, batch_size=bs)
        if out.conditioning.empty is not None:
            self.log("train/empty_selection", out.conditioning.empty.float().mean(), batch_size=bs)
        self.log("train/loss", loss.detach(), batch_size=bs)
        self.log("train/stage", float(stage.index), batch_size=bs)
        if not loss.requires_grad:
            raise RuntimeError(f"stage {stage.name!r} has nothing to train: check its freeze list and loss weights")
        if self.guard.check_loss(self._trainer, loss, {"loss_act": out.loss_act, "loss_aff": out.loss_aff}):
            # a skipped step: a zero loss over every trainable weight, so each rank's backward (and its
            # gradient all-reduce) still runs; on_before_optimizer_step drops the (zero) gradients
            loss = torch.stack([p.sum() for p in self.parameters() if p.requires_grad]).sum() * 0.0
        if self.guard.limit:
            self.log("train/nonfinite_skipped", float(self.guard.skipped), batch_size=bs)
        return loss

    def on_before_optimizer_step(self, optimizer) -> None:
        """The gradients of this step (reduced across ranks) are finite, or the step is skipped or stopped."""
        if not type(self._trainer.strategy).__name__.endswith("DeepSpeedStrategy"):  # ZeRO holds its own gradients
            self.guard.check_gradients(self._trainer, self._parts)
        self.guard.drop_gradients_if_skipped(self.parameters())

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        bs = len(batch["instruction"])
        out = self.policy(batch, pool_with="predicted")
        if out.loss_act is not None:
            self.log("val/loss_act", out.loss_act, batch_size=bs, sync_dist=True)
        if out.loss_aff is not None:
            self.log("val/loss_aff", out.loss_aff, batch_size=bs, sync_dist=True)
        if out.logits is not None and out.target_masks is not None:
            prob, target = torch.sigmoid(out.logits), (out.target_masks >= 0.5).long()
            valid = batch["mask_valid"].bool() if "mask_valid" in batch else torch.ones(prob.shape[:2], dtype=torch.bool, device=prob.device)
            self.val_iou.update(prob[valid].flatten(), target[valid].flatten())
            self.log("val/mask_iou", self.val_iou, batch_size=bs)
            for v, name in enumerate(self.policy.view_names):
                if valid[:, v].any():
                    metric = self.val_iou_per_view[_key(name)]
                    metric.update(prob[:, v][valid[:, v]].flatten(), target[:, v][valid[:, v]].flatten())
                    self.log(f"val/mask_iou/{name}", metric, batch_size=bs)
            # pointing accuracy: the highest-logit patch of a view lies on the target (threshold-free)
            top = out.logits.flatten(2).argmax(-1, keepdim=True)
            hit = (out.target_masks.flatten(2).gather(2, top).squeeze(-1) > 0).float()
            self.log("val/mask_hit", hit.mean(), batch_size=bs, sync_dist=True)
        pred = self.policy.predict_action(batch, generator=torch.Generator(device=self.device).manual_seed(batch_idx))["actions"]
        valid = batch["action_mask"].bool() if "action_mask" in batch else torch.ones(pred.shape[:2], dtype=torch.bool, device=pred.device)
        err = ((pred - batch["actions"].float()) ** 2).mean(-1)
        self.log("val/action_mse", (err * valid).sum() / valid.sum().clamp_min(1), batch_size=bs, sync_dist=True)

    # ----------------------------------------------------------------- optim
    def configure_optimizers(self):
        opt, sched = build_optimizer(self._parts, self.optim_cfg, self.schedule)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}

    # ----------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        # before anything is written: a checkpoint with NaN weights never replaces a good one
        check_finite_weights(self.policy.named_parameters(), f"the checkpoint of step {self.global_step}")
        checkpoint[CHECKPOINT_KEY] = {
            **self.checkpoint_meta,
            "norm_stats": self.policy.normalizer.describe(),
            "schedule": self.schedule.describe(),
            "stage": self.stage.index,
            "nonfinite_skipped": self.guard.skipped,
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        meta = checkpoint.get(CHECKPOINT_KEY)
        if meta is None:
            raise KeyError("checkpoint has no 'affordvla' metadata; it was not written by affordvla")
        mine = self.policy.normalizer.describe()
        theirs = meta.get("norm_stats", {})
        for key in ("state", "action"):
            if key in theirs and len(theirs[key]["min"]) != len(mine[key]["min"]):
                raise ValueError(
                    f"checkpoint {key} has {len(theirs[key]['min'])} dims but the data has {len(mine[key]['min'])}"
                )
        mine_cfg = (self.checkpoint_meta.get("config") or {}).get("data", {})
        theirs_cfg = (meta.get("config") or {}).get("data", {})
        for key in ("views",):
            if key in mine_cfg and key in theirs_cfg and list(mine_cfg[key]) != list(theirs_cfg[key]):
                raise ValueError(f"checkpoint was trained on data.{key}={theirs_cfg[key]} but the data has {mine_cfg[key]}")
        for key in ("state", "action"):
            a = (mine_cfg.get("modality") or {}).get(key)
            b = (theirs_cfg.get("modality") or {}).get(key)
            if a and b and a != b:
                raise ValueError(f"checkpoint {key} key is {b!r} but the data's is {a!r} (data.modality.{key})")
        self._applied_stage = None  # re-applied from global_step at the next batch
        self.guard.skipped = int(meta.get("nonfinite_skipped", 0))

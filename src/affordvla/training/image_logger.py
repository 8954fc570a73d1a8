"""Mask overlay images of held-out frames, logged at every validation (wandb, TensorBoard).

One grid per validation: a column per sample, a row per view; the predicted mask tint, the
selected top-k patches and the ground-truth outline (:func:`affordvla.reporting.figures.mask_grid`). The
draw happens inside validation, whose RNG use :class:`~affordvla.training.resume.ExactResume`
undoes, so logging images never changes training.
"""

from __future__ import annotations

import logging
import warnings

import lightning as L

from affordvla.reporting.figures import mask_grid

log = logging.getLogger("affordvla")


class MaskImageLogger(L.Callback):
    def __init__(self, max_samples: int = 4) -> None:
        self.max_samples = int(max_samples)

    def on_validation_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx: int,
                                dataloader_idx: int = 0) -> None:
        if batch_idx != 0 or trainer.sanity_checking or not trainer.is_global_zero or not trainer.loggers:
            return
        try:
            grid = mask_grid(pl_module.policy, batch, self.max_samples)
        except Exception as exc:  # noqa: BLE001 - an image is never worth a failed run
            warnings.warn(f"mask image logging failed at step {trainer.global_step}: {exc}", stacklevel=2)
            return
        finally:
            pl_module.policy.eval()  # still validating
        if grid is None:
            return
        step = trainer.global_step
        for lg in trainer.loggers:
            name = type(lg).__name__
            try:
                if name == "WandbLogger":
                    lg.log_image(key="val/masks", images=[grid], step=step,
                                 caption=[f"step {step}: predicted mask (tint), top-k patches (boxes), GT (outline)"])
                elif name == "TensorBoardLogger":
                    lg.experiment.add_image("val/masks", grid, global_step=step, dataformats="HWC")
            except Exception as exc:  # noqa: BLE001
                warnings.warn(f"{name} could not log the mask image at step {step}: {exc}", stacklevel=2)


__all__ = ["MaskImageLogger"]

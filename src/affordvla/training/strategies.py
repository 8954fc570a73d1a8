"""DeepSpeed ZeRO through Lightning, on GPU and (for CI and laptops) on CPU.

``trainer.strategy=deepspeed`` (or ``trainer=deepspeed_zero2``) builds :class:`AffordDeepSpeedStrategy`:

* Lightning's :class:`~lightning.pytorch.strategies.DeepSpeedStrategy` refuses a CPU accelerator.
  This subclass accepts one: it sets up the environment the way DDP does, skips the CUDA
  device-index check, and uses gloo. ZeRO-2 then really shards optimizer state and gradients
  across CPU processes (DeepSpeed's CPU accelerator), so CI exercises the sharded path.
* Gradient accumulation and clipping come from the Trainer (``trainer.accumulate_grad_batches``,
  ``trainer.gradient_clip_val``); Lightning writes them into the DeepSpeed config.
* Checkpoints are DeepSpeed folders (``<name>.ckpt/checkpoint/*.pt``). Each is written into a
  temporary folder and swapped in when every rank has finished, so a crash while saving leaves
  the previous checkpoint usable. :func:`~affordvla.inference.checkpoint.consolidate` turns a folder into one ordinary
  checkpoint file for evaluation and serving (``python -m affordvla.consolidate``), and
  :func:`affordvla.inference.checkpoint.read_checkpoint` does that on the fly for a folder.
"""

from __future__ import annotations

import errno
import logging
import shutil
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.utilities.seed import reset_seed
from lightning.pytorch.accelerators import CPUAccelerator
from lightning.pytorch.strategies import DDPStrategy, DeepSpeedStrategy

from affordvla.training.resume import checkpoint_write_error
from affordvla.utils.io import folder_temp, swap_folder

log = logging.getLogger("affordvla")


class AffordDeepSpeedStrategy(DeepSpeedStrategy):
    strategy_name = "affordvla_deepspeed"

    def _on_cpu(self) -> bool:
        return isinstance(self.accelerator, CPUAccelerator)

    def setup_environment(self) -> None:
        if self._on_cpu():
            DDPStrategy.setup_environment(self)  # accelerator device setup + our setup_distributed
        else:
            super().setup_environment()

    def setup_distributed(self) -> None:
        if not self._on_cpu():
            return super().setup_distributed()
        reset_seed()
        self.set_world_ranks()
        self._init_deepspeed_distributed()

    @property
    def root_device(self) -> torch.device:
        # DeepSpeed reads the device index as the process's device rank; a plain "cpu" has none
        if self._on_cpu():
            return torch.device("cpu", self.local_rank)
        return super().root_device

    def _get_process_group_backend(self) -> str:
        backend = "gloo" if self._on_cpu() else super()._get_process_group_backend()
        if self.global_rank == 0:
            print(f"[affordvla] DeepSpeed process group backend: {backend}", flush=True)
        return backend

    # ----------------------------------------------------------------- checkpoints
    def save_checkpoint(self, checkpoint: dict, filepath, storage_options: Any | None = None) -> None:
        target = Path(self.broadcast(str(filepath)))
        tmp = folder_temp(target)  # ``.<name>.tmp``: resume's STALE_PATTERNS clear it after a kill
        if self.is_global_zero and tmp.exists():
            shutil.rmtree(tmp)
        self.barrier("affordvla_ckpt_tmp_clean")
        error: OSError | None = None
        try:
            super().save_checkpoint(checkpoint, tmp, storage_options)
        except OSError as exc:  # a full disk: every rank learns of it (no rank waits at the barrier below)
            error = exc
        if self.reduce_boolean_decision(error is not None, all=False):
            if self.is_global_zero:
                shutil.rmtree(tmp, ignore_errors=True)
            need = sum(f.stat().st_size for f in target.rglob("*") if f.is_file()) if target.is_dir() else None
            err = error or OSError(errno.ENOSPC, "another rank could not write its part")
            raise checkpoint_write_error(target, err, need) from error
        self.barrier("affordvla_ckpt_written")
        if self.is_global_zero:
            swap_folder(tmp, target)  # the previous checkpoint waits as ``.<name>.old`` until this one is in place
        self.barrier("affordvla_ckpt_swapped")


def build_deepspeed_strategy(trainer_cfg) -> AffordDeepSpeedStrategy:
    ds = trainer_cfg.deepspeed
    return AffordDeepSpeedStrategy(
        stage=int(ds.stage),
        offload_optimizer=bool(ds.offload_optimizer),
        overlap_comm=bool(ds.overlap_comm),
        contiguous_gradients=bool(ds.contiguous_gradients),
        allgather_bucket_size=int(ds.allgather_bucket_size),
        reduce_bucket_size=int(ds.reduce_bucket_size),
    )


__all__ = ["AffordDeepSpeedStrategy", "build_deepspeed_strategy"]

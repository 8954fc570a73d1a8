"""Exact resume and safe checkpoint files.

Lightning restores weights, optimizer, LR scheduler, loop progress (and with it the schedule's
stage, which is a function of the step) and the data-loader position (:mod:`affordvla.data.sampler`).
:class:`ExactResume` adds what it does not: the RNG states of torch (CPU and CUDA), numpy and
Python, restored right before the first resumed training batch, and the logger's run id, so a
resumed wandb run continues the same run. :class:`AtomicCheckpointIO` writes every checkpoint
file to a temporary file in the same folder, fsyncs it and renames it over the old one, so a crash
while saving leaves the previous checkpoint usable. Checkpoints are loaded with ``weights_only``
(no arbitrary unpickling): everything stored here is tensors and plain containers.
"""

from __future__ import annotations

import logging
import random
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO

from affordvla.errors import CheckpointWriteError
from affordvla.models.build import CHECKPOINT_KEY
from affordvla.utils.io import atomic_torch_save

log = logging.getLogger("affordvla")

RNG_KEY = "affordvla_rng"
RUN_KEY = "affordvla_run"


def capture_rng() -> dict[str, Any]:
    """Every RNG a training step can draw from, as tensors and plain lists (``weights_only``-loadable)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "python": {"version": int(py_version), "state": list(py_state), "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        else:
            log.warning("resume: checkpoint has CUDA RNG states of %d devices, this process sees %d; CUDA RNG not restored",
                        len(cuda), torch.cuda.device_count())


#: a rank's torch seeds are the shared seed plus this times its rank (rank 0 keeps the shared one)
RANK_SEED_STRIDE = 1_000_003


def _rank_states(trainer: L.Trainer) -> dict[str, torch.Tensor]:
    """Every rank's torch CPU (and CUDA) generator state, gathered: [world, bytes] uint8 tensors."""
    states = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state()
    device = trainer.strategy.root_device
    return {k: trainer.strategy.all_gather(v.to(device)).reshape(trainer.world_size, -1).cpu() for k, v in states.items()}


class ExactResume(L.Callback):
    """Saves RNG states and the logger run id in every checkpoint; restores the RNG states right
    before the first training batch after a resume, so the resumed run draws the same noise,
    flow-matching times and dropout masks as an uninterrupted one.

    With several processes, each rank draws from its own torch stream: ``seed_everything`` seeds
    every rank alike, so rank r > 0 re-seeds with ``seed + r * RANK_SEED_STRIDE`` when training
    starts (otherwise every rank would draw the same flow-matching noise and times for its
    different samples). Every rank's stream is gathered into the checkpoint and each rank gets its
    own back on resume."""

    def __init__(self) -> None:
        self._pending_rng: dict[str, Any] | None = None
        self.resumed_from_step: int | None = None

    def state_dict(self) -> dict[str, Any]:  # no callback state of its own; the RNG goes in the top level
        return {}

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.world_size > 1 and trainer.global_rank > 0 and self._pending_rng is None:
            seed = torch.initial_seed() + RANK_SEED_STRIDE * trainer.global_rank
            torch.manual_seed(seed)  # CPU and every CUDA device

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        checkpoint[RNG_KEY] = capture_rng()
        if trainer.world_size > 1:  # every rank runs this hook: the gather is collective
            checkpoint[RNG_KEY]["per_rank"] = _rank_states(trainer)
        checkpoint[RUN_KEY] = {"logger_ids": logger_ids(trainer), "global_step": int(trainer.global_step)}

    def on_load_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict[str, Any]) -> None:
        self._pending_rng = checkpoint.get(RNG_KEY)
        self.resumed_from_step = int(checkpoint.get("global_step", 0))
        if self._pending_rng is None:
            log.warning("resume: the checkpoint has no RNG states (written before exact resume); the resumed run's "
                        "random draws will differ from an uninterrupted run")

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch: Any, batch_idx: int) -> None:
        if self._pending_rng is not None:
            state = dict(self._pending_rng)
            per_rank = state.pop("per_rank", None)
            restore_rng(state)
            if per_rank is not None and trainer.world_size > 1:
                if per_rank["torch"].shape[0] == trainer.world_size:
                    torch.set_rng_state(per_rank["torch"][trainer.global_rank].clone())
                    if "cuda" in per_rank and torch.cuda.is_available():
                        torch.cuda.set_rng_state(per_rank["cuda"][trainer.global_rank].clone())
                else:
                    log.warning("resume: the checkpoint holds RNG streams of %d ranks, this run has %d; rank %d "
                                "continues from a re-seeded stream", per_rank["torch"].shape[0], trainer.world_size,
                                trainer.global_rank)
                    if trainer.global_rank > 0:
                        torch.manual_seed(torch.initial_seed() + RANK_SEED_STRIDE * trainer.global_rank)
            self._pending_rng = None

    # validation (its flow-matching noise) must not move the training RNG streams: otherwise a run
    # resumed from a checkpoint written at a validation step would draw differently afterwards
    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._rng_before_val = capture_rng()

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        state = getattr(self, "_rng_before_val", None)
        if state is not None:
            restore_rng(state)
            self._rng_before_val = None


def logger_ids(trainer: L.Trainer) -> dict[str, str]:
    """{logger class name: run id/version} for loggers that have a resumable id (wandb)."""
    out: dict[str, str] = {}
    for lg in trainer.loggers:
        name = type(lg).__name__
        if name == "WandbLogger":
            try:
                out[name] = str(lg.version)
            except Exception:  # noqa: BLE001 - an id is a convenience for resume, never a reason to fail a save
                pass
    return out


def stored_run_info(ckpt_path: str | Path) -> dict[str, Any]:
    """``{"logger_ids": {...}, "global_step": N, "meta": {...}}`` saved in a checkpoint: the ids reopen
    the same wandb run and the step continues the CSV log on resume; ``meta`` is affordvla's
    metadata (config, schedule, data fingerprint) the resumed run is compared with."""
    path = Path(ckpt_path)
    if path.is_dir():  # a DeepSpeed checkpoint folder: the client state lives in the model-states file
        files = sorted(path.glob("checkpoint/mp_rank_*_model_states.pt"))
        if not files:
            return {"logger_ids": {}, "global_step": None, "meta": None}
        path = files[0]
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # noqa: BLE001
        log.warning("resume: could not read logger ids from %s: %s", path, exc)
        return {"logger_ids": {}, "global_step": None, "meta": None}
    return {"logger_ids": dict((ckpt.get(RUN_KEY) or {}).get("logger_ids") or {}), "global_step": ckpt.get("global_step"),
            "meta": ckpt.get(CHECKPOINT_KEY)}


def tensor_bytes(obj: Any) -> int:
    """The bytes of every tensor in a (nested) checkpoint: about what its file needs."""
    if isinstance(obj, torch.Tensor):
        return obj.nelement() * obj.element_size()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v) for v in obj)
    return 0


def checkpoint_write_error(path, exc: OSError, need: int | None) -> OSError:
    """A failed checkpoint write as :class:`CheckpointWriteError` naming the path, the bytes it
    needed and the space left (no space, a quota, a file-size limit); other OSErrors are returned as they are."""
    import errno
    import shutil

    if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return exc
    path = Path(path)
    try:
        free = f"{shutil.disk_usage(path.parent).free / 1e6:.1f} MB free there"
    except OSError:
        free = "free space unknown"
    need_text = f"about {need / 1e6:.1f} MB ({need} bytes)" if need else "an unknown number of bytes"
    kind = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "the disk quota is exhausted",
            errno.EFBIG: "the file-size limit was reached"}[exc.errno]
    previous = f"the previous {path.name} is intact" if path.exists() else f"no earlier {path.name} existed"
    return CheckpointWriteError(
        exc.errno, f"cannot write checkpoint {path}: {kind} (it needs {need_text}; {free}); nothing was replaced, "
        f"{previous}. Free space under {path.parent}, point run_dir at a larger file system, or keep fewer "
        "checkpoints (callbacks.save_top_k, callbacks.checkpoint_every_n_steps)")


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file beside the target, fsync, then ``os.replace``: a reader
    (or a crash) never sees a half-written checkpoint, and the previous file stays until the new
    one is complete."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"AtomicCheckpointIO does not take storage_options (got {storage_options!r})")
        # 0600 like the mkstemp file it always was; the folder is fsynced too: the rename is durable
        try:
            atomic_torch_save(checkpoint, path, fsync=True, fsync_dir=True, mode=0o600)
        except OSError as exc:
            raise checkpoint_write_error(path, exc, tensor_bytes(checkpoint)) from exc

    def load_checkpoint(self, path, map_location: Any = None, weights_only: bool | None = None) -> dict[str, Any]:
        return super().load_checkpoint(path, map_location=map_location or "cpu",
                                       weights_only=True if weights_only is None else weights_only)


class StepCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` whose ``last.ckpt`` always holds the final step: Lightning's skips the
    end-of-training save once any earlier checkpoint was written (max_steps not a multiple of the interval)."""

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.save_last and self._last_global_step_saved != trainer.global_step and not trainer.fast_dev_run:
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
            self._last_global_step_saved = trainer.global_step
        else:
            super().on_train_end(trainer, pl_module)


def find_resume_checkpoint(run_dir: Path, name: str, runs_root: Path | None = None) -> Path | None:
    """``resume=auto``: ``<run_dir>/checkpoints/last.ckpt`` if it exists, else the newest
    ``last.ckpt`` of an earlier run of the same ``name`` under ``runs/<name>/``."""
    own = run_dir / "checkpoints" / "last.ckpt"
    if own.exists():
        return own
    root = runs_root if runs_root is not None else run_dir.parent
    if root.name != name or not root.is_dir():
        return None
    found = [p for p in root.glob("*/checkpoints/last.ckpt") if p.parent.parent != run_dir]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


__all__ = ["ExactResume", "StepCheckpoint", "AtomicCheckpointIO", "capture_rng", "restore_rng", "find_resume_checkpoint", "stored_run_info",
           "RNG_KEY", "RUN_KEY"]


#: what an interrupted save leaves beside its target: the ``.<name>.<random>.tmp`` files of
#: AtomicCheckpointIO and of consolidation (affordvla.utils.io's temporary names) and the DeepSpeed
#: strategy's ``.<name>.tmp`` folders
STALE_PATTERNS = (".*.ckpt.*.tmp", ".*.ckpt.tmp")


def remove_stale_checkpoint_temps(ckpt_dir: Path) -> list[tuple[Path, int]]:
    """Delete the temporary files and folders a run killed while saving left in ``ckpt_dir``
    (never a checkpoint: their names start with a dot and end in ``.tmp``). Returns (path, bytes)."""
    import shutil

    removed: list[tuple[Path, int]] = []
    if not ckpt_dir.is_dir():
        return removed
    for pattern in STALE_PATTERNS:
        for path in sorted(ckpt_dir.glob(pattern)):
            if path.is_dir():
                size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
                shutil.rmtree(path, ignore_errors=True)
            else:
                size = path.stat().st_size
                path.unlink(missing_ok=True)
            removed.append((path, size))
    for path, size in removed:
        log.warning("removed %s (%.1f MB), left by a run killed while saving a checkpoint", path, size / 1e6)
    return removed

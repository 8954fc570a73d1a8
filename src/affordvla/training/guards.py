"""Non-finite values never reach the weights or a checkpoint.

:class:`NonFiniteGuard` is used by :class:`~affordvla.training.module.AffordVLAModule`:

- the loss of every step is checked before its backward pass; a NaN or inf names the loss
  (``loss_act`` / ``loss_aff``) that is not finite;
- the gradient norm of every parameter group (the policy's parts) is checked after the backward
  pass, before the optimizer step (not under DeepSpeed, whose ZeRO partitions hold the gradients);
- with ``trainer.skip_nonfinite_steps=N`` up to N such steps in the whole run are skipped: the
  backward pass gets a zero loss (every rank takes part, so no collective waits) and every gradient
  is dropped before the optimizer step, so neither the weights nor the optimizer moments move, as
  a gradient scaler skips an overflowing step (the LR schedule and step counter advance); the count
  is logged as ``train/nonfinite_skipped`` and kept in the checkpoint;
- otherwise (or past N) the run stops with :class:`~affordvla.errors.TrainingDiverged` naming the
  step, what was not finite, and the last good checkpoint;
- a checkpoint whose weights are not finite is never written (:func:`check_finite_weights` in the
  module's ``on_save_checkpoint``, which runs before anything is written).

With several processes the decision is taken together (one all-reduce of a flag per step), so all
ranks skip or stop at the same step.
"""

from __future__ import annotations

from typing import Any

import torch

from affordvla.errors import TrainingDiverged


def last_good_checkpoint(trainer: Any) -> str:
    cb = getattr(trainer, "checkpoint_callback", None)
    path = getattr(cb, "last_model_path", "") or getattr(cb, "best_model_path", "")
    step = getattr(cb, "_last_global_step_saved", 0)
    if not path or not step:
        return "no checkpoint was written before it"
    return f"the last good checkpoint is {path} (step {step}; resume from it with ckpt_path={path} or resume=auto)"


FIX = ("lower optim.lr, check the data (python -m affordvla.validate data.deep_check=true), or set "
       "trainer.skip_nonfinite_steps=N to skip up to N such steps")


def _any_rank(trainer: Any, flag: bool, device: torch.device) -> bool:
    if trainer is None or trainer.world_size <= 1:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    return bool(trainer.strategy.reduce(t, reduce_op="sum").item() > 0)


class NonFiniteGuard:
    def __init__(self, limit: int = 0) -> None:
        if limit < 0:
            raise ValueError(f"skip_nonfinite_steps={limit} must be >= 0")
        self.limit = int(limit)
        self.skipped = 0
        self.skip_pending = False

    def _skip_or_raise(self, trainer: Any, what: str) -> None:
        step = int(trainer.global_step) + 1 if trainer is not None else "?"
        if self.skipped < self.limit:
            self.skipped += 1
            self.skip_pending = True
            return
        past = f" (trainer.skip_nonfinite_steps={self.limit} already skipped)" if self.limit else ""
        raise TrainingDiverged(f"training step {step}: {what}{past}; stopped before the weights were updated, "
                               f"{last_good_checkpoint(trainer)}. To go on: {FIX}")

    def check_loss(self, trainer: Any, loss: torch.Tensor, parts: dict[str, torch.Tensor | None]) -> bool:
        """True when this step must be skipped (its backward gets a zero loss); raises past the limit."""
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not _any_rank(trainer, bad, loss.device):
            return False
        if bad:
            vals = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in parts.items() if v is not None)
            names = [k for k, v in parts.items() if v is not None and not bool(torch.isfinite(v.detach()).all())]
            what = f"the loss is not finite ({vals}: {', '.join(names) or 'the weighted sum'} not finite)"
        else:
            what = "the loss is not finite on another rank"
        self._skip_or_raise(trainer, what)
        return True

    def check_gradients(self, trainer: Any, groups: dict[str, list[torch.nn.Parameter]]) -> None:
        """After backward (gradients already reduced across ranks): a non-finite norm in any group
        skips the step (gradients dropped) or raises."""
        if self.skip_pending:
            return
        names, norms = [], []
        for name, params in groups.items():
            grads = [p.grad for p in params if p.grad is not None]
            if grads:
                names.append(name)
                norms.append(torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))))
        if not norms:
            return
        norms_t = torch.stack([n.float() for n in norms])
        finite = torch.isfinite(norms_t)
        if bool(finite.all()):
            return
        bad = [f"{n} (norm {float(v):.4g})" for n, v, ok in zip(names, norms_t.tolist(), finite.tolist()) if not ok]
        self._skip_or_raise(trainer, f"the gradient norm is not finite in parameter group(s) {', '.join(bad)}")

    def drop_gradients_if_skipped(self, params) -> bool:
        """Drop every gradient of a skipped step (the optimizer then leaves weights and moments alone)."""
        if not self.skip_pending:
            return False
        for p in params:
            p.grad = None
        self.skip_pending = False
        return True


def check_finite_weights(named_parameters, what: str) -> None:
    """Raise :class:`TrainingDiverged` if any parameter holds NaN or inf (nothing is written)."""
    bad = [n for n, p in named_parameters if not bool(torch.isfinite(p.detach()).all())]
    if bad:
        raise TrainingDiverged(f"refusing to write {what}: {len(bad)} parameter tensor(s) are not finite "
                               f"({', '.join(bad[:5])}{', ...' if len(bad) > 5 else ''}); the previous checkpoint is kept. "
                               f"To go on: {FIX}")


__all__ = ["NonFiniteGuard", "check_finite_weights", "last_good_checkpoint"]

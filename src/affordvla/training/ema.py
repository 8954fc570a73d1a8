"""An exponential moving average of the policy's weights (``optim.ema``), the standard for flow-matching
and diffusion policies: the weights of one late step carry that step's noise, their average over
the last ~1/(1 - decay) steps does not.

:class:`WeightEMA` (a Lightning callback) keeps an fp32 copy of every policy parameter and after
every optimizer step moves it towards the weights: ``ema <- ema + (1 - d) * (w - ema)``, with
``d = min(decay, (1 + n) / (10 + n))`` after n updates when ``warmup`` (so an early average is not
stuck at the initial weights). Validation runs on the average (the weights are swapped in and
back); every checkpoint carries it under ``affordvla_ema`` (its ``state_dict`` in the
``policy.``-prefixed names of Lightning's), and :func:`affordvla.inference.checkpoint.policy_state`
hands it to evaluation, serving and export in place of the last weights. A resume restores it.
"""

from __future__ import annotations

from typing import Any

import lightning as L
import torch

from affordvla.config.schema import EmaConfig
from affordvla.models.build import EMA_KEY


class WeightEMA(L.Callback):
    def __init__(self, cfg: EmaConfig) -> None:
        if not 0.0 < cfg.decay < 1.0:
            raise ValueError(f"optim.ema.decay={cfg.decay} must be in (0, 1)")
        self.cfg = cfg
        self.names: list[str] = []
        self.shadow: list[torch.Tensor] = []
        self.updates = 0
        self._restored: dict[str, Any] | None = None
        self._backup: list[torch.Tensor] | None = None
        self._held = False
        self._last_step = -1

    # ---------------------------------------------------------------- state
    @staticmethod
    def _params(pl_module) -> list[tuple[str, torch.nn.Parameter]]:
        return [(f"policy.{n}", p) for n, p in pl_module.policy.named_parameters() if p.is_floating_point()]

    def _init(self, pl_module) -> None:
        named = self._params(pl_module)
        self.names = [n for n, _ in named]
        self.shadow = [p.detach().to(torch.float32, copy=True) for _, p in named]
        if self._restored is not None:
            state = self._restored["state_dict"]
            missing = [n for n in self.names if n not in state]
            if missing:
                raise KeyError(f"the checkpoint's {EMA_KEY} lacks {len(missing)} weight(s), e.g. {missing[:3]}")
            for n, s in zip(self.names, self.shadow):
                s.copy_(state[n].to(s.device, torch.float32))
            self.updates = int(self._restored.get("updates", 0))
            self._restored = None

    def decay_at(self, updates: int) -> float:
        d = self.cfg.decay
        return min(d, (1.0 + updates) / (10.0 + updates)) if self.cfg.warmup else d

    @torch.no_grad()
    def update(self, pl_module, step: int) -> None:
        params = [p for _, p in self._params(pl_module)]
        if step < self.cfg.start_step:  # before the average starts: it follows the weights
            torch._foreach_copy_(self.shadow, [p.detach().float() for p in params])
            return
        weight = 1.0 - self.decay_at(self.updates)
        torch._foreach_lerp_(self.shadow, [p.detach().float() for p in params], weight)
        self.updates += 1

    # ---------------------------------------------------------------- hooks
    def on_fit_start(self, trainer, pl_module) -> None:
        if not self.shadow:
            self._init(pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        # global_step has advanced once the optimizer stepped (gradient accumulation: not every batch)
        if trainer.global_step > self._last_step and trainer.global_step > 0:
            self._last_step = trainer.global_step
            self.update(pl_module, trainer.global_step)

    @torch.no_grad()
    def swap_in(self, pl_module) -> None:
        """The average into the module (the weights kept aside until :meth:`swap_out`)."""
        if not self.shadow or self._backup is not None:
            return
        params = [p for _, p in self._params(pl_module)]
        self._backup = [p.detach().clone() for p in params]
        for p, s in zip(params, self.shadow):
            p.copy_(s.to(p.dtype))

    def hold(self, pl_module) -> None:
        """The average into the module for good (after training: the final validation and report)."""
        self.swap_in(pl_module)
        self._held = True

    @torch.no_grad()
    def swap_out(self, pl_module) -> None:
        if self._backup is None or self._held:
            return
        for p, b in zip((p for _, p in self._params(pl_module)), self._backup):
            p.copy_(b)
        self._backup = None

    def on_validation_start(self, trainer, pl_module) -> None:
        if not self.shadow:
            self._init(pl_module)
        self.swap_in(pl_module)

    def on_validation_end(self, trainer, pl_module) -> None:
        self.swap_out(pl_module)

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        if self.shadow:
            checkpoint[EMA_KEY] = {"decay": self.cfg.decay, "warmup": self.cfg.warmup, "start_step": self.cfg.start_step,
                                   "updates": self.updates,
                                   "state_dict": {n: s.detach().clone() for n, s in zip(self.names, self.shadow)}}

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        got = checkpoint.get(EMA_KEY)
        if got is not None:
            self._restored = got
            self.shadow = []  # rebuilt from the checkpoint at fit start

"""One normalisation transform shared by training, serving and sim evaluation.

Stats travel with the model: they are buffers of :class:`Normalizer` (saved in every checkpoint's
state dict) and are also written as plain JSON-able numbers into the checkpoint metadata. The
policy normalises state/actions on the way in and inverts the action transform on the way out,
so a robot never receives normalised actions.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from affordvla.config.schema import NORMALIZATION_MODES as MODES
from affordvla.utils.dtypes import Fp32Buffers

_EPS = 1e-6


class KeyNormalizer(Fp32Buffers):
    """Normalises one key of width D. ``min_max`` maps [min, max] to [-1, 1]; ``mean_std``
    standardises; dims in ``identity_dims`` (and every dim under ``identity``) stay raw. The stats
    stay fp32 when the model is cast to bf16, and both directions compute and return fp32."""

    def __init__(self, key: str, mode: str, stats: Mapping[str, Sequence[float]], identity_dims: Sequence[int] = ()) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"normalization mode for {key!r} is {mode!r}; valid: {', '.join(MODES)}")
        self.key, self.mode = key, mode
        need = {"min_max": ("min", "max"), "mean_std": ("mean", "std"), "identity": ()}[mode]
        missing = [s for s in need if s not in stats]
        if missing:
            raise KeyError(f"normalization stats for {key!r} lack {missing} needed by mode {mode!r}")
        width = len(next(iter(stats.values()))) if stats else 0
        for name in ("min", "max", "mean", "std"):
            vals = stats.get(name, [0.0] * width)
            if len(vals) != width:
                raise ValueError(f"normalization stats for {key!r}: {name} has {len(vals)} dims, expected {width}")
            self.register_buffer(name, torch.as_tensor(np.asarray(vals, dtype=np.float32)), persistent=True)
        raw = torch.zeros(width, dtype=torch.bool)
        for d in identity_dims:
            if not -width <= d < width:
                raise ValueError(f"identity dim {d} out of range for {key!r} with {width} dims")
            raw[d] = True
        if mode == "identity":
            raw[:] = True
        self.register_buffer("raw", raw, persistent=True)

    @property
    def dim(self) -> int:
        return int(self.raw.numel())

    def _scale_shift(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.mode == "min_max":
            span = self.max - self.min
            const = span < _EPS  # a constant dim maps to 0, not to an exploding scale
            span = torch.where(const, torch.ones_like(span), span)
            scale = torch.where(const, torch.ones_like(span), 2.0 / span)
            shift = torch.where(const, -self.min, -1.0 - 2.0 * self.min / span)
        elif self.mode == "mean_std":
            scale, shift = 1.0 / (self.std + _EPS), -self.mean / (self.std + _EPS)
        else:
            scale, shift = torch.ones_like(self.min), torch.zeros_like(self.min)
        scale = torch.where(self.raw, torch.ones_like(scale), scale)
        shift = torch.where(self.raw, torch.zeros_like(shift), shift)
        return scale, shift

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"{self.key} has {x.shape[-1]} dims but the normalization stats have {self.dim}")

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        scale, shift = self._scale_shift()
        return x.float() * scale + shift

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x)
        scale, shift = self._scale_shift()
        return (x.float() - shift) / scale

    def describe(self) -> dict:
        """JSON-able stats and mode (written into checkpoints and run folders)."""
        return {
            "mode": self.mode,
            "identity_dims": [int(i) for i in torch.nonzero(self.raw).flatten()],
            **{name: getattr(self, name).tolist() for name in ("min", "max", "mean", "std")},
        }


class Normalizer(nn.Module):
    """``state`` and ``action`` key normalisers; ``describe()`` gives the stats for checkpoints."""

    def __init__(self, state: KeyNormalizer, action: KeyNormalizer) -> None:
        super().__init__()
        self.state = state
        self.action = action

    @classmethod
    def from_stats(cls, stats: Mapping[str, Mapping[str, Sequence[float]]], cfg) -> "Normalizer":
        """``stats``: {"state": {min, max, mean, std}, "action": {...}}; ``cfg``: NormalizationConfig."""
        for key in ("state", "action"):
            if key not in stats:
                raise KeyError(f"normalization stats lack {key!r} (have {sorted(stats)})")
        return cls(
            KeyNormalizer("state", cfg.state, stats["state"], cfg.state_identity_dims),
            KeyNormalizer("action", cfg.action, stats["action"], cfg.action_identity_dims),
        )

    def describe(self) -> dict:
        return {"state": self.state.describe(), "action": self.action.describe()}


def stats_from_arrays(values: np.ndarray) -> dict[str, list[float]]:
    """min/max/mean/std and 1%/99% quantiles over all leading axes of ``values`` [..., D]."""
    flat = np.asarray(values, dtype=np.float64).reshape(-1, values.shape[-1])
    return {
        "min": flat.min(0).tolist(),
        "max": flat.max(0).tolist(),
        "mean": flat.mean(0).tolist(),
        "std": flat.std(0).tolist(),
        "q01": np.quantile(flat, 0.01, axis=0).tolist(),
        "q99": np.quantile(flat, 0.99, axis=0).tolist(),
    }

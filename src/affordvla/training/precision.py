"""Precision plugins that leave the batch in fp32.

Lightning's ``bf16-true`` and DeepSpeed precision plugins cast every floating tensor of a batch to
bf16 before the step (``convert_input``). For this model that loses precision where it matters:
raw states and actions (joint angles, positions in metres) would be rounded to 3 significant
digits *before* normalisation, so the flow-matching targets carry the error. The policy already
casts what it feeds to its weights (images are uint8; the action head and the affordance head
cast their inputs to their weights' dtype), so the batch can stay as the loader made it.
Mixed precision (``bf16-mixed`` without DeepSpeed) uses autocast and never casts the batch.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.plugins.precision import DeepSpeedPrecision, HalfPrecision


class Fp32BatchHalfPrecision(HalfPrecision):
    """``bf16-true`` / ``16-true`` weights, batch left in fp32."""

    def convert_input(self, data: Any) -> Any:
        return data


class Fp32BatchDeepSpeedPrecision(DeepSpeedPrecision):
    """DeepSpeed's precision (bf16 weights under ``bf16-mixed`` / ``bf16-true``), batch left in fp32."""

    def convert_input(self, data: Any) -> Any:
        return data


def precision_plugin(precision: str, deepspeed: bool):
    """The plugin for ``trainer.precision`` (None: Lightning's default for that flag is right)."""
    if deepspeed:
        return Fp32BatchDeepSpeedPrecision(precision)
    if precision in ("bf16-true", "16-true"):
        return Fp32BatchHalfPrecision(precision)
    return None


__all__ = ["Fp32BatchDeepSpeedPrecision", "Fp32BatchHalfPrecision", "precision_plugin"]

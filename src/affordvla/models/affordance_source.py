"""Affordance sources: where the masks that condition the action head come from.

Each source is one small class registered by name (``affordance.source`` in config). It declares
what it needs (``<AFF>`` tokens and the affordance head, masks in the data) and turns the
backbone's outputs into the affordance embeddings r_t^1..r_t^V appended to H_t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch

from affordvla.config.schema import AffordanceConfig
from affordvla.models.pooling import AffordanceEmbedder, PoolingOutput
from affordvla.registry import Registry
from affordvla.segmenters import SEGMENTERS

AFFORDANCE_SOURCES: Registry["AffordanceSource"] = Registry("affordance source")


@dataclass
class Conditioning:
    """``tokens`` [B, V, C_llm] (r_t per view) or None; ``weights`` [B, V, N] pooling weights or None."""

    tokens: torch.Tensor | None
    weights: torch.Tensor | None
    empty: torch.Tensor | None


class AffordanceSource:
    #: builds <AFF> tokens and the affordance head, and trains them with L_aff
    has_head: bool = False
    #: appends r_t to the action head's condition
    conditions_action: bool = False
    #: batch key of the masks pooled to condition the action head (None: uses predicted logits)
    pooled_mask_key: str | None = None

    def __init__(self, mask_key: str = "external_masks", segmenter=None) -> None:
        self.mask_key = mask_key
        self.segmenter = segmenter

    def provide_masks(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Masks the source makes itself (a frozen external segmenter); ``{}`` by default."""
        return {}

    def required_mask_keys(self, pools_with_gt: bool) -> set[str]:
        """Batch mask keys this source needs; ``pools_with_gt``: some stage pools GT masks."""
        keys: set[str] = set()
        if self.has_head:
            keys.add("masks")  # L_aff supervision
        if self.pooled_mask_key is not None:
            keys.add(self.pooled_mask_key)
        elif self.conditions_action and pools_with_gt:
            keys.add("masks")
        return keys

    def condition(
        self,
        embedder: AffordanceEmbedder | None,
        patches: torch.Tensor,
        logits: torch.Tensor | None,
        masks: dict[str, torch.Tensor],
        pool_with: str,
    ) -> Conditioning:
        """``patches`` [B, V, N, C_vis], ``logits`` [B, V, N] or None, ``masks`` key -> [B, V, N] patch coverage."""
        if not self.conditions_action:
            return Conditioning(None, None, None)
        assert embedder is not None
        b, v, n, c = patches.shape
        flat = patches.reshape(b * v, n, c)
        if self.pooled_mask_key is not None:
            r, out = embedder.from_mask(flat, _need(masks, self.pooled_mask_key).reshape(b * v, n))
        elif pool_with == "gt":
            r, out = embedder.from_mask(flat, _need(masks, "masks").reshape(b * v, n))
        else:
            if logits is None:
                raise ValueError("predicted pooling needs affordance logits, but none were computed")
            r, out = embedder.from_logits(flat, logits.reshape(b * v, n))
        return _reshape(r, out, b, v)


def _need(masks: dict[str, torch.Tensor], key: str | None) -> torch.Tensor:
    if key is None or key not in masks:
        raise KeyError(f"the batch has no mask key {key!r} (available: {sorted(masks)}); the affordance source needs it")
    return masks[key]


def _reshape(r: torch.Tensor, out: PoolingOutput, b: int, v: int) -> Conditioning:
    return Conditioning(r.reshape(b, v, -1), out.weights.reshape(b, v, -1), out.empty.reshape(b, v))


@AFFORDANCE_SOURCES.register("none")
class NoAffordance(AffordanceSource):
    """Baseline (a): no <AFF> tokens, no head; Z_t = H_t."""


@AFFORDANCE_SOURCES.register("implicit")
class ImplicitAffordance(AffordanceSource):
    """(b): the head is trained by L_aff, but r_t does not reach the action head."""

    has_head = True


@AFFORDANCE_SOURCES.register("internal")
class InternalAffordance(AffordanceSource):
    """The paper: predicted logits G_t (or GT masks in GT-pooling stages) -> pooling -> r_t."""

    has_head = True
    conditions_action = True


@AFFORDANCE_SOURCES.register("external")
class ExternalAffordance(AffordanceSource):
    """(c): masks from an external, frozen segmenter (batch key ``mask_key``) are pooled into r_t."""

    conditions_action = True

    def __init__(self, mask_key: str = "external_masks", segmenter=None) -> None:
        super().__init__(mask_key, segmenter)
        self.pooled_mask_key = mask_key

    def required_mask_keys(self, pools_with_gt: bool) -> set[str]:
        return set() if self.segmenter is not None else super().required_mask_keys(pools_with_gt)

    def provide_masks(self, batch: Mapping[str, Any]) -> dict[str, torch.Tensor]:
        """Run the frozen segmenter on every view when the batch has no ``mask_key`` masks."""
        if self.segmenter is None or self.mask_key in batch:
            return {}
        images = batch["images"]  # [B, V, 3, H, W]
        masks = torch.stack([
            torch.stack([torch.as_tensor(self.segmenter(img, text)) for img in views])
            for views, text in zip(images.cpu(), batch["instruction"])
        ])
        return {self.mask_key: masks.float().to(images.device)}


@AFFORDANCE_SOURCES.register("gt")
class OracleAffordance(AffordanceSource):
    """Oracle: ground-truth masks are pooled into r_t, at training and at inference."""

    conditions_action = True
    pooled_mask_key = "masks"


def build_affordance_source(cfg: AffordanceConfig) -> AffordanceSource:
    """The ``affordance`` section (:class:`~affordvla.config.schema.AffordanceConfig`: ``source``,
    ``mask_key``, ``segmenter``) -> its source, with its frozen segmenter where it names one."""
    name, segmenter = cfg.source, cfg.segmenter
    seg = None
    if segmenter is not None:
        if name != "external":
            raise ValueError(f"affordance.segmenter={segmenter!r} applies to affordance.source=external only, not {name!r}")
        seg = SEGMENTERS.get(segmenter)()
    return AFFORDANCE_SOURCES.get(name)(mask_key=cfg.mask_key, segmenter=seg)

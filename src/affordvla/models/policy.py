"""AffordVLAPolicy: backbone -> (<AFF> states, patches) -> affordance head -> pooling -> action head.

The policy receives built parts (see :mod:`affordvla.models.build`); which affordance pathway runs
is decided by its :class:`~affordvla.models.affordance_source.AffordanceSource`. Batches are plain
dicts (see :mod:`affordvla.data.batch`): ``images`` [B, V, 3, H, W] uint8, ``instruction`` list of
B str, ``state`` [B, S], ``actions`` [B, H, D], ``action_mask`` [B, H], ``masks`` /
``external_masks`` [B, V, H_img, W_img], ``mask_valid`` [B, V]. States and actions arrive in the
environment's units; the policy normalises them with its own stats and inverts on the way out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from affordvla.data.normalize import Normalizer
from affordvla.models.action_head import FlowMatchingActionHead
from affordvla.models.affordance_head import TwoWayAffordanceDecoder
from affordvla.models.affordance_source import AffordanceSource, Conditioning
from affordvla.models.backbone import BackboneOutput, Qwen3VLBackbone
from affordvla.models.invariance import per_sample
from affordvla.models.pooling import AffordanceEmbedder

from affordvla.config.schema import POOL_WITH


@dataclass
class PolicyOutput:
    """Losses (scalars; ``loss_aff`` None without a head) and diagnostics for logging."""

    loss_act: torch.Tensor | None
    loss_aff: torch.Tensor | None
    logits: torch.Tensor | None  # [B, V, gh, gw] G_t
    target_masks: torch.Tensor | None  # [B, V, gh, gw] Y_t
    conditioning: Conditioning


def masks_to_patch_grid(masks: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Binary masks [B, V, H, W] -> area coverage [B, V, gh, gw] in [0, 1] (Y_t)."""
    if masks.ndim != 4:
        raise ValueError(f"masks must be [B, V, H, W], got {tuple(masks.shape)}")
    b, v, h, w = masks.shape
    m = (masks.float() > 0.5).float().reshape(b * v, 1, h, w)
    return F.adaptive_avg_pool2d(m, grid).reshape(b, v, *grid)


class AffordVLAPolicy(nn.Module):
    def __init__(
        self,
        *,
        backbone: Qwen3VLBackbone,
        action_head: FlowMatchingActionHead,
        source: AffordanceSource,
        affordance_head: TwoWayAffordanceDecoder | None,
        embedder: AffordanceEmbedder | None,
        normalizer: Normalizer,
        view_names: list[str],
    ) -> None:
        super().__init__()
        if source.has_head != (affordance_head is not None):
            raise ValueError(f"affordance source {type(source).__name__} has_head={source.has_head} but head given: {affordance_head is not None}")
        if source.conditions_action != (embedder is not None):
            raise ValueError(f"affordance source {type(source).__name__} needs an embedder: {source.conditions_action}")
        self.backbone = backbone
        self.action_head = action_head
        self.source = source
        self.affordance_head = affordance_head
        self.embedder = embedder
        self.normalizer = normalizer
        self.view_names = list(view_names)

    # ----------------------------------------------------------------- parts (for LR groups / freezing)
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Disjoint named groups of trainable parameters: ``vlm``, ``action_head``, ``w_aff``,
        ``affordance_head``, ``aff_queries``."""
        groups: dict[str, list[nn.Parameter]] = {"vlm": [], "action_head": [], "w_aff": [], "affordance_head": [], "aff_queries": []}
        # parameters never trained (LoRA base weights, a frozen vision encoder) belong to no group
        seen: set[int] = set(self.backbone.always_frozen_ids)

        def add(name: str, params) -> None:
            for p in params:
                if id(p) not in seen:
                    seen.add(id(p))
                    groups[name].append(p)

        if self.backbone.num_aff_queries > 0:
            add("aff_queries", [self.backbone.aff_queries, self.backbone.view_embed])
        add("vlm", self.backbone.model.parameters())
        add("action_head", self.action_head.parameters())
        if self.embedder is not None:
            add("w_aff", self.embedder.parameters())
        if self.affordance_head is not None:
            add("affordance_head", self.affordance_head.parameters())
        rest = [p for p in self.parameters() if id(p) not in seen and p.requires_grad]
        if rest:
            raise RuntimeError(f"{len(rest)} parameters belong to no group; extend parameter_groups()")
        return groups

    def mask_keys(self) -> list[str]:
        """Batch keys holding image-resolution masks [B, V, H, W] that this policy reads."""
        keys = []
        if self.source.has_head or (self.source.conditions_action and self.source.pooled_mask_key is None):
            keys.append("masks")  # L_aff targets / GT-pooling stages
        if self.source.pooled_mask_key and self.source.pooled_mask_key not in keys:
            keys.append(self.source.pooled_mask_key)
        return keys

    # ----------------------------------------------------------------- forward pieces
    def _affordance(self, enc: BackboneOutput, batch: Mapping[str, Any], pool_with: str):
        # the heads keep fp32 weights even when the backbone runs in bf16: meet them in their dtype
        dtype = next(self.action_head.parameters()).dtype
        enc.hidden, enc.patch_features = enc.hidden.to(dtype), enc.patch_features.to(dtype)
        if enc.aff_states is not None:
            enc.aff_states = enc.aff_states.to(dtype)
        b, v = enc.patch_features.shape[:2]
        logits = None
        if self.affordance_head is not None:
            assert enc.aff_states is not None
            # per request inside batch_invariant (its query path is a few rows per request)
            logits = per_sample(lambda a, p: self.affordance_head(a, p, enc.grid),
                                enc.aff_states.flatten(0, 1), enc.patch_features.flatten(0, 1)).reshape(b, v, *enc.grid)
        full = {**{k: batch[k] for k in self.mask_keys() if k in batch}, **self.source.provide_masks(batch)}
        masks = {key: masks_to_patch_grid(m, enc.grid) for key, m in full.items()}
        cond = self.source.condition(
            self.embedder,
            enc.patch_features,
            None if logits is None else logits.flatten(2),
            {k: m.flatten(2) for k, m in masks.items()},
            pool_with,
        )
        return logits, masks.get("masks"), cond

    @staticmethod
    def _action_condition(enc: BackboneOutput, cond: Conditioning) -> tuple[torch.Tensor, torch.Tensor]:
        """Z_t = [H_t; r_t^1..r_t^V] and its padding mask (AFF and pad positions excluded)."""
        if cond.tokens is None:
            return enc.hidden, enc.hidden_mask
        z = torch.cat([enc.hidden, cond.tokens.to(enc.hidden.dtype)], dim=1)
        ones = torch.ones(cond.tokens.shape[:2], dtype=torch.bool, device=z.device)
        return z, torch.cat([enc.hidden_mask, ones], dim=1)

    def forward(self, batch: Mapping[str, Any], pool_with: str = "predicted", action_grad: bool = True) -> PolicyOutput:
        """Training forward: L_act (flow matching) and L_aff (BCE on patch logits).

        ``action_grad=False`` computes L_act without a graph (logged only, e.g. stage-1 warmup)."""
        if pool_with not in POOL_WITH:
            raise ValueError(f"pool_with={pool_with!r}; valid: {POOL_WITH}")
        enc = self.backbone(batch["images"], batch["instruction"])
        logits, targets, cond = self._affordance(enc, batch, pool_with)
        loss_aff = None
        if logits is not None:
            if targets is None:
                raise KeyError("affordance source trains a head but the batch has no 'masks'")
            per = F.binary_cross_entropy_with_logits(logits.float(), targets.float(), reduction="none").mean((-1, -2))
            valid = batch.get("mask_valid")
            valid = torch.ones_like(per, dtype=torch.bool) if valid is None else valid.bool()
            loss_aff = (per * valid).sum() / valid.sum().clamp_min(1)
        z, z_mask = self._action_condition(enc, cond)
        state = self.normalizer.state.normalize(batch["state"].float())
        actions = self.normalizer.action.normalize(batch["actions"].float())
        with torch.set_grad_enabled(action_grad and torch.is_grad_enabled()):
            loss_act = self.action_head(z, z_mask, state, actions, action_mask=batch.get("action_mask"))
        return PolicyOutput(loss_act, loss_aff, logits, targets, cond)

    # ----------------------------------------------------------------- inference
    def _heads(self, enc: BackboneOutput, batch: Mapping[str, Any], norm_state: torch.Tensor, num_steps: int | None,
               generator: torch.Generator | None, noise: torch.Tensor | None,
               noise_scale: float | None = None) -> dict[str, torch.Tensor]:
        """Affordance pathway and action sampling on a backbone output: normalised actions (fp32),
        the logits and the selection where the model has them."""
        logits, _, cond = self._affordance(enc, batch, "predicted")
        z, z_mask = self._action_condition(enc, cond)
        out = {"actions": self.action_head.sample(z, z_mask, norm_state, num_steps=num_steps, generator=generator,
                                                  noise=noise, noise_scale=noise_scale).float()}
        if logits is not None:
            out["affordance_logits"] = logits.float()
        if cond.weights is not None:
            out["selection"] = cond.weights.float()
        return out

    @torch.no_grad()
    def predict_action(self, observation: Mapping[str, Any], num_steps: int | None = None,
                       generator: torch.Generator | None = None, noise: torch.Tensor | None = None,
                       noise_scale: float | None = None) -> dict[str, torch.Tensor]:
        """The one inference entry point (serving, sim evaluation).

        ``observation``: ``images`` [V, 3, H, W] or [B, V, 3, H, W] uint8, ``instruction`` str or
        list, ``state`` [S] or [B, S] in env units (+ ``masks`` for ``gt``/``external`` sources).
        ``noise`` [B, H, D]: the flow's standard-normal draw (default: from ``generator``), scaled by
        ``noise_scale`` (default ``action_head.noise_scale``) into its starting point x_0; a
        batching server passes each request's own draw (and runs this inside
        :func:`affordvla.models.invariance.batch_invariant`, so that a request's outputs are bit
        for bit a batch of one's).
        Returns ``actions`` [B, H, D] in env units, and ``affordance_logits`` [B, V, gh, gw] /
        ``selection`` [B, V, N] where the model has them.
        """
        was_training = self.training
        self.eval()
        try:
            obs = dict(observation)
            images = torch.as_tensor(obs["images"])
            single = images.ndim == 4
            device = next(self.parameters()).device
            state = torch.as_tensor(obs["state"], dtype=torch.float32)
            instr = obs["instruction"]
            if single:
                images, state, instr = images[None], state[None], [instr]
            elif isinstance(instr, str):
                instr = [instr] * images.shape[0]
            if images.shape[1] != len(self.view_names):
                raise ValueError(f"observation has {images.shape[1]} views; the policy was trained on {self.view_names}")
            batch: dict[str, Any] = {"images": images.to(device), "instruction": list(instr)}
            for key in self.mask_keys():
                if key in obs:
                    m = torch.as_tensor(obs[key], dtype=torch.float32)
                    batch[key] = (m[None] if single else m).to(device)
            enc = self.backbone(batch["images"], batch["instruction"])
            norm_state = self.normalizer.state.normalize(state.to(device))
            out = self._heads(enc, batch, norm_state, num_steps, generator, noise, noise_scale)
            out["actions"] = self.normalizer.action.unnormalize(out["actions"])
            return out
        finally:
            self.train(was_training)

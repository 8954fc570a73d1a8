"""Loading a trained policy from a checkpoint file: weights, resolved config and stats together."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from affordvla.config.schema import FitConfig
from affordvla.training.module import CHECKPOINT_KEY


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint file loaded with ``weights_only`` (no arbitrary unpickling). A DeepSpeed
    checkpoint folder is consolidated first, once, into ``<name>.consolidated.ckpt`` beside it."""
    path = Path(path)
    if path.is_dir():
        path = consolidated_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    ckpt = torch.load(str(path), map_location="cpu", weights_only=True)
    if CHECKPOINT_KEY not in ckpt:
        raise KeyError(f"{path}: no '{CHECKPOINT_KEY}' metadata; not an affordvla checkpoint")
    return ckpt


def consolidated_path(folder: Path) -> Path:
    """The single-file form of a DeepSpeed checkpoint folder, made (atomically) if missing or stale."""
    from affordvla.training.strategies import consolidate, is_deepspeed_checkpoint

    if not is_deepspeed_checkpoint(folder):
        raise FileNotFoundError(f"checkpoint {str(folder)!r} is a folder but not a DeepSpeed checkpoint "
                                "(no checkpoint/mp_rank_*_model_states.pt inside)")
    out = folder.with_name(folder.name[: -len(".ckpt")] if folder.name.endswith(".ckpt") else folder.name)
    out = out.with_name(out.name + ".consolidated.ckpt")
    newest = max(p.stat().st_mtime for p in folder.rglob("*") if p.is_file())
    if not out.is_file() or out.stat().st_mtime < newest:
        consolidate(folder, out)
    return out


def checkpoint_config(ckpt: dict[str, Any]) -> DictConfig:
    """The resolved training config stored in the checkpoint, re-typed against the schema."""
    schema = OmegaConf.structured(FitConfig)
    return OmegaConf.merge(schema, ckpt[CHECKPOINT_KEY]["config"])


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """(policy in eval mode, config) from a Lightning checkpoint written by ``affordvla.fit``."""
    from affordvla.build import build_policy
    from affordvla.models.tokenizer import tokenizer_fingerprint

    ckpt = read_checkpoint(path)
    meta = ckpt[CHECKPOINT_KEY]
    cfg = checkpoint_config(ckpt)
    stats = {k: {s: v[s] for s in ("min", "max", "mean", "std")} for k, v in meta["norm_stats"].items()}
    policy = build_policy(cfg, stats)
    if tokenizer_fingerprint(policy.backbone.tokenizer) != meta["tokenizer_fingerprint"]:
        raise ValueError(f"{path}: the tokenizer rebuilt here differs from the one the checkpoint was trained with")
    state = {k[len("policy."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise KeyError(f"{path}: state dict mismatch; missing {missing[:5]}, unexpected {unexpected[:5]}")
    return policy.to(device).eval(), cfg

"""Loading a trained policy from a checkpoint file: weights, resolved config and stats together."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from affordvla.config.schema import FitConfig
from affordvla.errors import CheckpointError
from affordvla.models.build import CHECKPOINT_KEY, EMA_KEY, build_policy
from affordvla.models.tokenizer import tokenizer_fingerprint
from affordvla.utils.io import atomic_folder, atomic_path

log = logging.getLogger("affordvla")


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint file loaded with ``weights_only`` (no arbitrary unpickling). A DeepSpeed
    checkpoint folder is consolidated first, once, into ``<name>.consolidated.ckpt`` beside it."""
    path = Path(path)
    if path.is_dir():
        path = consolidated_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    try:
        # memory-mapped: reading the config and step of an 18 GB checkpoint touches only its
        # metadata, and loading weights copies each tensor from the page cache once
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # noqa: BLE001 - zip, pickle and EOF errors of a damaged or foreign file
        size = path.stat().st_size
        raise CheckpointError(f"cannot read checkpoint {path} ({size} bytes; {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:200] if str(exc) else 'no data'}): it is truncated "
                              "(a copy or a save that did not finish) or not a checkpoint; use another one, e.g. "
                              "checkpoints/last.ckpt or an earlier step") from None
    if not isinstance(ckpt, dict) or CHECKPOINT_KEY not in ckpt:
        raise CheckpointError(f"{path}: no '{CHECKPOINT_KEY}' metadata (config, normalisation stats): not a "
                              "checkpoint written by affordvla.fit")
    if "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: no 'state_dict' (weights) in the checkpoint")
    return ckpt


def policy_state(ckpt: dict[str, Any], weights: str = "ema") -> dict[str, torch.Tensor]:
    """The policy's weights (names without the ``policy.`` prefix) of a loaded checkpoint: its moving
    average where it has one (``optim.ema``) and ``weights="ema"``, else the last step's weights.
    Buffers (normalisation stats, position tables) always come from ``state_dict``."""
    if weights not in ("ema", "raw"):
        raise ValueError(f"weights={weights!r}; valid: ema, raw")
    state = {k[len("policy."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    ema = ckpt.get(EMA_KEY)
    if weights == "ema" and isinstance(ema, dict) and isinstance(ema.get("state_dict"), dict):
        avg = {k[len("policy."):]: v for k, v in ema["state_dict"].items() if k.startswith("policy.")}
        unknown = [k for k in avg if k not in state]
        if unknown:
            raise CheckpointError(f"the checkpoint's {EMA_KEY} holds {len(unknown)} weight(s) its state_dict lacks, "
                                  f"e.g. {unknown[:3]}: the file was edited")
        # tied weights (e.g. a tied LM head) are one parameter under two names: the average holds
        # the first, and the alias must not bring the last step's copy back in when loaded after it
        storage = {}
        for k, v in state.items():
            storage.setdefault((v.untyped_storage().data_ptr(), v.storage_offset(), tuple(v.shape)), []).append(k)
        for k, v in avg.items():
            t = state[k]
            for alias in storage[(t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape))]:
                state[alias] = v.to(t.dtype)
    return state


def consolidated_path(folder: Path) -> Path:
    """The single-file form of a DeepSpeed checkpoint folder, made (atomically) if missing or stale."""

    if not is_deepspeed_checkpoint(folder):
        raise FileNotFoundError(f"checkpoint {str(folder)!r} is a folder but not a DeepSpeed checkpoint "
                                "(no checkpoint/mp_rank_*_model_states.pt inside)")
    out = folder.with_name(folder.name[: -len(".ckpt")] if folder.name.endswith(".ckpt") else folder.name)
    out = out.with_name(out.name + ".consolidated.ckpt")
    newest = max(p.stat().st_mtime for p in folder.rglob("*") if p.is_file())
    if not out.is_file() or out.stat().st_mtime < newest:
        consolidate(folder, out)
    return out


def stored_config(config: dict[str, Any]) -> DictConfig:
    """A checkpoint's stored resolved config, re-typed against today's schema. Keys that changed
    what a default builds are filled with what the checkpoint was trained with: a config written
    before ``action_head.block`` existed trained the AdaLN-Zero block."""
    config = dict(config)
    ah = config.get("action_head")
    if isinstance(ah, dict) and "block" not in ah:
        config["action_head"] = {**ah, "block": "adaln_zero"}
    if isinstance(config.get("resume"), str):  # written before resume became a group (resume.mode)
        config["resume"] = {"mode": config["resume"]}
    schema = OmegaConf.structured(FitConfig)
    dropped: list[str] = []
    config = _known_keys(schema, config, "", dropped)
    if dropped:  # keys a later release removed (e.g. report.mask_samples): they build nothing
        log.warning("checkpoint config: ignoring %d key(s) the schema no longer has: %s", len(dropped),
                    ", ".join(dropped[:8]))
    return OmegaConf.merge(schema, config)


def _known_keys(schema, data, prefix: str, dropped: list[str]):
    """``data`` without the keys a structured (dataclass) ``schema`` node lacks, recursively; maps
    typed as Dict[str, ...] keep every key."""
    if not isinstance(data, dict) or not OmegaConf.is_dict(schema) or OmegaConf.get_type(schema) in (dict, None):
        return data
    out = {}
    for key, value in data.items():
        if key not in schema:
            dropped.append(f"{prefix}{key}")
            continue
        node = schema._get_node(key)
        out[key] = _known_keys(node, value, f"{prefix}{key}.", dropped) if OmegaConf.is_dict(node) else value
    return out


def checkpoint_config(ckpt: dict[str, Any]) -> DictConfig:
    """The resolved training config stored in the checkpoint, re-typed against the schema."""
    return stored_config(ckpt[CHECKPOINT_KEY]["config"])


SAFETENSORS_FILE = "model.safetensors"
META_FILE = "affordvla.json"


#: inference dtypes of ``load_policy(dtype=...)`` / ``serve dtype=``: auto is bf16 on CUDA, else fp32
INFERENCE_DTYPES = {"auto": None, "float32": torch.float32, "bfloat16": torch.bfloat16}


def inference_dtype(name: str, device) -> torch.dtype:
    """The parameter dtype a policy is served in; ``auto``: bf16 on CUDA (the heads' fp32 islands and
    the fp32 normalisation stay fp32), fp32 elsewhere (bf16 matmuls are slower than fp32 on most CPUs)."""
    if name not in INFERENCE_DTYPES:
        raise ValueError(f"dtype={name!r}; valid: {', '.join(INFERENCE_DTYPES)}")
    if name == "auto":
        return torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    return INFERENCE_DTYPES[name]


def _policy_from(meta: dict[str, Any], state: dict[str, torch.Tensor], where: str, device, dtype: str = "float32"):
    lacking = [k for k in ("config", "norm_stats", "tokenizer_fingerprint") if k not in meta]
    if lacking:
        raise CheckpointError(f"{where}: the checkpoint's metadata lacks {lacking}; it cannot be served without "
                              "them (retrain, or re-save with affordvla.fit)")
    cfg = stored_config(meta["config"])
    try:
        stats = {k: {s: v[s] for s in ("min", "max", "mean", "std")} for k, v in meta["norm_stats"].items()}
    except (KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"{where}: malformed norm_stats in the checkpoint ({exc!r})") from None
    policy = build_policy(cfg, stats)
    if tokenizer_fingerprint(policy.backbone.tokenizer) != meta["tokenizer_fingerprint"]:
        raise CheckpointError(f"{where}: the tokenizer rebuilt here differs from the one the checkpoint was trained with")
    own = policy.state_dict()
    wrong = [f"{k} {list(v.shape)} (model: {list(own[k].shape)})" for k, v in state.items()
             if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if wrong:
        raise CheckpointError(f"{where}: {len(wrong)} weight(s) do not fit the model its config builds, e.g. "
                              f"{'; '.join(wrong[:3])}; the file was edited or its config does not match its weights")
    missing, unexpected = policy.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{where}: state dict mismatch; missing {missing[:5]}, unexpected {unexpected[:5]}")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{where}: {len(bad)} weight tensor(s) hold NaN/inf (e.g. {bad[:3]}): the run diverged "
                              "before this checkpoint; use an earlier one")
    if torch.device(device).type == "cuda":  # fp32 matmuls that remain (the fp32 islands) on tensor cores
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return policy.to(device=device, dtype=inference_dtype(dtype, device)).eval(), cfg


def load_policy(path: str | Path, device: str | torch.device = "cpu", dtype: str = "float32"):
    """(policy in eval mode, config) from a checkpoint written by ``affordvla.fit`` (a Lightning
    file, a DeepSpeed folder) or a folder exported by :func:`export_policy` (safetensors).
    ``dtype``: the parameters' dtype (``float32``, ``bfloat16``, or ``auto``: bf16 on CUDA)."""
    policy, cfg, _ = load_policy_and_step(path, device, dtype)
    return policy, cfg


def load_policy_and_step(path: str | Path, device: str | torch.device = "cpu", dtype: str = "float32"):
    """(policy, config, global step) from one read of the checkpoint (a server needs all three)."""
    path = Path(path)
    if path.is_dir() and (path / SAFETENSORS_FILE).is_file():
        from safetensors.torch import load_file

        meta_path = path / META_FILE
        if not meta_path.is_file():
            raise FileNotFoundError(f"{path}: has {SAFETENSORS_FILE} but no {META_FILE} (config and normalisation stats)")
        meta = json.loads(meta_path.read_text())
        state = load_file(str(path / SAFETENSORS_FILE))
        for alias, original in (meta.get("tied") or {}).items():  # tensors stored once, shared in the model
            state[alias] = state[original]
        return (*_policy_from(meta, state, str(path), device, dtype), int(meta.get("global_step", 0)))
    ckpt = read_checkpoint(path)
    state = policy_state(ckpt)
    return (*_policy_from(ckpt[CHECKPOINT_KEY], state, str(path), device, dtype), int(ckpt.get("global_step", 0)))


def checkpoint_summary(path: str | Path) -> tuple[DictConfig, int]:
    """(resolved training config, global step) of any checkpoint form ``load_policy`` takes,
    without building the policy."""
    path = Path(path)
    if path.is_dir() and (path / SAFETENSORS_FILE).is_file():
        meta = json.loads((path / META_FILE).read_text())
        return stored_config(meta["config"]), int(meta.get("global_step", 0))
    ckpt = read_checkpoint(path)
    return checkpoint_config(ckpt), int(ckpt.get("global_step", 0))


def is_checkpoint(path: str | Path) -> bool:
    """A checkpoint file, a DeepSpeed checkpoint folder or an exported policy folder."""

    path = Path(path)
    return path.is_file() or is_deepspeed_checkpoint(path) or (path / SAFETENSORS_FILE).is_file()


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """A policy folder for serving and sharing: ``model.safetensors`` (the policy's weights, no
    pickle; tied tensors stored once) + ``affordvla.json`` (resolved config, normalisation stats,
    tokenizer fingerprint, views, step). Written to a temporary folder, then renamed."""
    from safetensors.torch import save_file

    ckpt = read_checkpoint(checkpoint)
    state = policy_state(ckpt)
    if not state:
        raise KeyError(f"{checkpoint}: no policy weights in the checkpoint")
    unique: dict[str, torch.Tensor] = {}
    tied: dict[str, str] = {}
    seen: dict[tuple, str] = {}
    for key, t in state.items():
        ident = (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)
        if ident in seen:
            tied[key] = seen[ident]
        else:
            seen[ident] = key
            unique[key] = t.contiguous()
    meta = {**ckpt[CHECKPOINT_KEY], "global_step": int(ckpt.get("global_step", 0)), "tied": tied,
            "exported_from": str(checkpoint)}
    out = Path(out)
    with atomic_folder(out, replace=True) as tmp:  # an earlier export at ``out`` is replaced
        save_file(unique, str(tmp / SAFETENSORS_FILE), metadata={"format": "affordvla-policy", "version": "1"})
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1, default=_json_default))
    return out


def _json_default(obj):
    if isinstance(obj, torch.Tensor):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} in {META_FILE}")


def is_deepspeed_checkpoint(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and any(path.glob("checkpoint/mp_rank_*_model_states.pt"))


def consolidate(checkpoint_dir: str | Path, out: str | Path) -> Path:
    """One checkpoint file (fp32 ``state_dict`` + all of Lightning's and affordvla's metadata)
    from a DeepSpeed checkpoint folder, written atomically."""
    # lazy: the inference side never imports Lightning (tests/test_layout.py); only a DeepSpeed folder needs it
    from lightning.pytorch.utilities.deepspeed import convert_zero_checkpoint_to_fp32_state_dict

    checkpoint_dir, out = Path(checkpoint_dir), Path(out)
    if not is_deepspeed_checkpoint(checkpoint_dir):
        raise FileNotFoundError(f"{checkpoint_dir} is not a DeepSpeed checkpoint folder (no checkpoint/mp_rank_*_model_states.pt)")
    # a temporary name of its own (random, created exclusively): several processes (evaluation
    # array tasks, servers) may consolidate one folder at once; each writes its own file and the
    # last rename wins. No fsync: the file can be rebuilt from the folder.
    with atomic_path(out, fsync=False) as tmp:
        convert_zero_checkpoint_to_fp32_state_dict(str(checkpoint_dir), str(tmp))
        # the converter keeps DeepSpeed's own bookkeeping (a pickled engine config); drop it so the
        # file loads with weights_only, and drop the sharded optimizer references
        ckpt = torch.load(str(tmp), map_location="cpu", weights_only=False)
        keep = {k: v for k, v in ckpt.items() if k not in ("ds_config", "ds_version", "optimizer_states", "lr_schedulers",
                                                           "buffer_names", "param_shapes", "frozen_param_shapes",
                                                           "shared_params", "frozen_param_fragments")}
        keep["consolidated_from"] = str(checkpoint_dir)
        torch.save(keep, str(tmp))
    log.info("consolidated %s -> %s", checkpoint_dir, out)
    return out

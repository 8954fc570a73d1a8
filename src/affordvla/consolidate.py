"""``python -m affordvla.consolidate checkpoint=DIR [out=FILE]``: one checkpoint file from a
DeepSpeed (ZeRO) checkpoint folder, for ``affordvla.evaluate`` / ``affordvla.serve`` / sharing.

The file holds the fp32 ``state_dict`` and all metadata (resolved config, normalisation stats,
step) and loads with ``weights_only``. Default ``out``: ``<DIR without .ckpt>.consolidated.ckpt``
beside the folder (what :func:`affordvla.inference.checkpoint.read_checkpoint` makes on the fly).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from affordvla import cli
from affordvla.errors import ConfigError


@dataclass
class ConsolidateConfig:
    checkpoint: str = cli.option(help="a DeepSpeed checkpoint folder written by affordvla.fit (strategy=deepspeed_*)")
    out: Optional[str] = cli.option(None, "the file to write (null: <DIR without .ckpt>.consolidated.ckpt beside DIR)")


def consolidate_checkpoint(cfg: ConsolidateConfig) -> int:
    # lazy: inference.checkpoint imports torch and transformers (+3.5 s); `consolidate --help` takes 0.13 s
    from affordvla.inference.checkpoint import consolidate, consolidated_path, is_deepspeed_checkpoint, read_checkpoint

    folder = Path(cfg.checkpoint)
    if not is_deepspeed_checkpoint(folder):
        raise ConfigError(f"checkpoint={cfg.checkpoint!r} is not a DeepSpeed checkpoint folder "
                          "(expected checkpoint/mp_rank_*_model_states.pt inside)")
    out = consolidate(folder, Path(cfg.out)) if cfg.out else consolidated_path(folder)
    ckpt = read_checkpoint(out)
    print(f"{out}  (step {ckpt['global_step']}, {len(ckpt['state_dict'])} tensors)")
    return 0


COMMAND = cli.Command("consolidate", ConsolidateConfig, __doc__, body=consolidate_checkpoint)
main = COMMAND.main


if __name__ == "__main__":
    raise SystemExit(main())

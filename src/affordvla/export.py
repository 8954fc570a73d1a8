"""``python -m affordvla.export checkpoint=PATH out=DIR``: a policy folder for serving and sharing.

``DIR/model.safetensors`` holds the policy's weights (safetensors: no pickle, memory-mapped
loading), ``DIR/affordvla.json`` the resolved config, normalisation stats, tokenizer fingerprint
and step. ``affordvla.evaluate`` / ``affordvla.serve`` / :func:`affordvla.inference.checkpoint.load_policy`
take the folder wherever they take a checkpoint. PATH: a ``.ckpt`` file or a DeepSpeed folder.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from affordvla import cli
from affordvla.errors import ConfigError


@dataclass
class ExportConfig:
    checkpoint: str = cli.option(help="a .ckpt written by affordvla.fit, or a DeepSpeed checkpoint folder")
    out: str = cli.option(help="the policy folder to write (model.safetensors + affordvla.json)")


def export(cfg: ExportConfig) -> int:
    if not Path(cfg.checkpoint).exists():
        raise ConfigError(f"checkpoint={cfg.checkpoint!r} does not exist (a .ckpt written by affordvla.fit)")
    # lazy: inference.checkpoint imports torch and transformers (+3.5 s); `export --help` takes 0.14 s
    from affordvla.inference.checkpoint import export_policy, load_policy

    out = export_policy(cfg.checkpoint, cfg.out)
    policy, loaded = load_policy(out)  # the folder must load back
    n = sum(p.numel() for p in policy.parameters())
    print(f"{out}  ({loaded.name}, {n / 1e6:.2f}M parameters)")
    return 0


COMMAND = cli.Command("export", ExportConfig, __doc__, body=export)
main = COMMAND.main


if __name__ == "__main__":
    raise SystemExit(main())

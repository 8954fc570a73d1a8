"""``python -m affordvla.export checkpoint=PATH out=DIR``: a policy folder for serving and sharing.

``DIR/model.safetensors`` holds the policy's weights (safetensors: no pickle, memory-mapped
loading), ``DIR/affordvla.json`` the resolved config, normalisation stats, tokenizer fingerprint
and step. ``affordvla.evaluate`` / ``affordvla.serve`` / :func:`affordvla.checkpoint.load_policy`
take the folder wherever they take a checkpoint. PATH: a ``.ckpt`` file or a DeepSpeed folder.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    args: dict[str, str] = {}
    for a in sys.argv[1:] if argv is None else argv:
        key, eq, value = a.partition("=")
        if not eq or key not in ("checkpoint", "out"):
            print(f"affordvla.export: unknown argument {a!r}; usage: checkpoint=PATH out=DIR", file=sys.stderr)
            return 2
        args[key] = value
    missing = [k for k in ("checkpoint", "out") if k not in args]
    if missing:
        print(f"affordvla.export: {' and '.join(k + '=' for k in missing)} required; usage: checkpoint=PATH out=DIR", file=sys.stderr)
        return 2
    if not Path(args["checkpoint"]).exists():
        print(f"affordvla.export: checkpoint {args['checkpoint']!r} does not exist", file=sys.stderr)
        return 2
    from affordvla.checkpoint import export_policy, load_policy

    out = export_policy(args["checkpoint"], args["out"])
    policy, cfg = load_policy(out)  # the folder must load back
    n = sum(p.numel() for p in policy.parameters())
    print(f"{out}  ({cfg.name}, {n / 1e6:.2f}M parameters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m affordvla.consolidate checkpoint=DIR [out=FILE]``: one checkpoint file from a
DeepSpeed (ZeRO) checkpoint folder, for ``affordvla.evaluate`` / ``affordvla.serve`` / sharing.

The file holds the fp32 ``state_dict`` and all metadata (resolved config, normalisation stats,
step) and loads with ``weights_only``. Default ``out``: ``<DIR without .ckpt>.consolidated.ckpt``
beside the folder (what :func:`affordvla.checkpoint.read_checkpoint` makes on the fly).
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    args: dict[str, str] = {}
    for a in sys.argv[1:] if argv is None else argv:
        key, eq, value = a.partition("=")
        if not eq or key not in ("checkpoint", "out"):
            print(f"affordvla.consolidate: unknown argument {a!r}; usage: checkpoint=DIR [out=FILE]", file=sys.stderr)
            return 2
        args[key] = value
    if "checkpoint" not in args:
        print("affordvla.consolidate: checkpoint=DIR is required", file=sys.stderr)
        return 2
    from affordvla.checkpoint import consolidated_path, read_checkpoint
    from affordvla.training.strategies import consolidate, is_deepspeed_checkpoint

    folder = Path(args["checkpoint"])
    if not is_deepspeed_checkpoint(folder):
        print(f"affordvla.consolidate: {folder} is not a DeepSpeed checkpoint folder "
              "(expected checkpoint/mp_rank_*_model_states.pt inside)", file=sys.stderr)
        return 2
    out = consolidate(folder, Path(args["out"])) if "out" in args else consolidated_path(folder)
    ckpt = read_checkpoint(out)
    print(f"{out}  (step {ckpt['global_step']}, {len(ckpt['state_dict'])} tensors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``python -m affordvla.sweep`` (console script ``affordvla-sweep``): a wandb sweep file's grid, offline.

The command lives in :mod:`affordvla.ablation.sweep`; ``--help`` lists its keys."""

from affordvla.ablation.sweep import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

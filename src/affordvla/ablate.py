"""``python -m affordvla.ablate`` (console script ``affordvla-ablate``): train, evaluate and tabulate one ablation table.

The command lives in :mod:`affordvla.ablation.ablate`; ``--help`` lists its keys."""

from affordvla.ablation.ablate import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

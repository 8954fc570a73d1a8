"""``python -m affordvla.fit`` (console script ``affordvla-fit``): compose, validate, train.

The command lives in :mod:`affordvla.training.command`, the run in :mod:`affordvla.training.fit`; ``--help`` lists its keys."""

from affordvla.training.command import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

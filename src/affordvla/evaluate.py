"""``python -m affordvla.evaluate`` (console script ``affordvla-evaluate``): checkpoint evaluation in sim workers.

The command lives in :mod:`affordvla.evaluation.runner`; ``--help`` lists its keys."""

from affordvla.evaluation.runner import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

"""``python -m affordvla.annotate`` (console script ``affordvla-annotate``): affordance masks for a LeRobot dataset from a segmenter.

The command lives in :mod:`affordvla.data.annotate`; ``--help`` lists its keys."""

from affordvla.data.annotate import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

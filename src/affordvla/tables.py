"""``python -m affordvla.tables`` (console script ``affordvla-tables``): the paper's benchmark tables with our rows.

The command lives in :mod:`affordvla.reporting.tables`; ``--help`` lists its keys."""

from affordvla.reporting.tables import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

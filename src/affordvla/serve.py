"""``python -m affordvla.serve`` (console script ``affordvla-serve``): the policy server.

The command lives in :mod:`affordvla.inference.server`; ``--help`` lists its keys."""

from affordvla.inference.server import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

"""``python -m affordvla.convert`` (console script ``affordvla-convert``): folders of episodes -> a LeRobot v3.0 dataset.

The command lives in :mod:`affordvla.data.convert`; ``--help`` lists its keys."""

from affordvla.data.convert import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

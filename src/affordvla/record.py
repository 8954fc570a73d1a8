"""``python -m affordvla.record`` (console script ``affordvla-record``): sim expert demos -> a LeRobot dataset with ground-truth masks.

The command lives in :mod:`affordvla.data.record`; ``--help`` lists its keys."""

from affordvla.data.record import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

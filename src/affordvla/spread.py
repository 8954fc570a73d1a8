"""``python -m affordvla.spread`` (console script ``affordvla-spread``): one config's success rate as a
spread over training seeds and CPU kernel paths.

The command lives in :mod:`affordvla.ablation.spread`; ``--help`` lists its keys."""

from affordvla.ablation.spread import COMMAND, main

__all__ = ["COMMAND", "main"]

if __name__ == "__main__":
    raise SystemExit(main())

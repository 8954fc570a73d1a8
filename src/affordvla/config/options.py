"""Schema fields with their help line and valid choices (:func:`option`), for every command's typed
schema; :mod:`affordvla.cli` reads them back (``--help``, choice checks) and re-exports ``option``.
Here, not in ``affordvla.cli``, so that ``affordvla.config`` imports nothing outside itself."""

from __future__ import annotations

from dataclasses import field
from typing import Any, Callable, Sequence

from omegaconf import MISSING


def option(default: Any = MISSING, help: str = "", *, choices: Sequence[str] | Callable[[], Sequence[str]] | None = None,
           default_factory: Callable[[], Any] | None = None) -> Any:
    """A schema field with its help line and, optionally, its valid choices (a sequence or a
    callable returning one, for registries read late)."""
    md: dict[str, Any] = {"help": help}
    if choices is not None:
        md["choices"] = choices
    if default_factory is not None:
        return field(default_factory=default_factory, metadata=md)
    return field(default=default, metadata=md)

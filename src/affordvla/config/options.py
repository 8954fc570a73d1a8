"""Schema fields with their help line and valid choices (:func:`option`), for every command's typed
schema; :mod:`affordvla.cli` reads them back (``--help``, choice checks) and re-exports ``option``.
Here, not in ``affordvla.cli``, so that ``affordvla.config`` imports nothing outside itself."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import field, fields, is_dataclass, replace
from typing import Any, Callable, Iterable, Sequence

from omegaconf import MISSING, OmegaConf

from affordvla.errors import ConfigError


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


def typed_section(cls: type, section: Any, *, subset: bool = False) -> Any:
    """``section`` as an instance of the dataclass ``cls``: a component's own typed copy of its
    config section, given an instance of ``cls``, the composed config's node, another dataclass or
    a mapping. A component keeps it as ``self.config`` and reads every setting from there, so no
    setting is restated as an attribute of its own.

    ``subset=True``: ``section`` is wider (the whole ``pooling`` node for one strategy's keys) and
    must hold every key of ``cls``; its other keys are ignored. Otherwise a key that ``cls`` lacks
    is an error, and a missing one takes its default."""
    if not is_dataclass(cls):
        raise TypeError(f"typed_section: {cls!r} is not a dataclass")
    if type(section) is cls:
        return replace(section)
    if OmegaConf.is_config(section):
        section = OmegaConf.to_object(section)
        if type(section) is cls:
            return section
    if is_dataclass(section) and not isinstance(section, type):
        section = {f.name: getattr(section, f.name) for f in fields(section)}
    if not isinstance(section, Mapping):
        raise TypeError(f"{cls.__name__}: expected a {cls.__name__}, a config node or a mapping, got {type(section).__name__}")
    names = [f.name for f in fields(cls)]
    if subset:
        return cls(**{n: section[n] for n in names})
    unknown = sorted(set(section) - set(names))
    if unknown:
        raise TypeError(f"{cls.__name__}: unknown keys {unknown}; valid keys: {sorted(names)}")
    return cls(**section)


def choice(key: str, value: Any, valid: Iterable[Any]) -> None:
    """``key=value`` must be one of ``valid`` (the message lists them)."""
    valid = tuple(valid)
    if value not in valid:
        raise ConfigError(f"{key}={value!r} is not a valid choice; valid choices: {', '.join(map(str, valid))}")

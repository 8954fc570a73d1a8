"""The one command-line mechanism behind every ``python -m affordvla.<command>``.

A command is a typed dataclass schema plus a body; :func:`run` gives all of them the same
behaviour:

- arguments are ``key=value``: dotted keys for nested sections (``protocol.max_steps=40``) and for
  free-form mappings (``spec.KEY=VALUE``), values in OmegaConf's YAML syntax (``true``/``false``,
  ``null``, ``[0,1]``, ``{a: 1}``), the grammar of Hydra's overrides in ``fit`` and ``validate``;
- ``-h``, ``--help`` or ``help`` lists every key with its type, default and one-line help;
- an unknown key (with a did-you-mean), a value of the wrong type, a missing required key or a
  value outside the key's choices exits with code 2 before any work, naming the valid keys or
  choices; so does an :class:`~affordvla.errors.InputError` raised by the body (a check that
  needs more than the schema: a missing file, an inconsistent combination).

Declare keys with :func:`option` (help, choices) or with a ``#:`` comment on the line above the
field (``tests/test_cli.py`` fails on a command key that has neither).
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import json
import sys
import textwrap
import typing
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Sequence

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import (
    ConfigKeyError,
    MissingMandatoryValue,
    OmegaConfBaseException,
    ValidationError,
)

from affordvla.config.options import option  # noqa: F401 - re-exported: cli.option(...) in command schemas
from affordvla.errors import ConfigError, InputError

#: every ``python -m affordvla.<command>`` (each module has ``COMMAND`` or ``_command`` and ``main``;
#: ``affordvla-<command>`` console scripts in pyproject.toml call the same ``main``)
COMMANDS = ("fit", "validate", "evaluate", "ablate", "spread", "sweep", "tables", "record", "annotate", "convert",
            "serve", "export", "consolidate")
HELP_FLAGS = ("-h", "--help", "help")
USAGE_EXIT = 2


# ============================================================================ schema walking
@dataclass(frozen=True)
class Key:
    key: str  # dotted
    type: str
    default: str
    help: str
    choices: tuple[str, ...] | None
    required: bool


@lru_cache(maxsize=None)
def _comment_docs(cls: type) -> dict[str, str]:
    """Field name -> its ``#:`` comment (lines directly above) or trailing ``# ...`` comment."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    docs: dict[str, str] = {}
    for node in ast.parse(src).body[0].body:  # type: ignore[attr-defined]
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        i = node.lineno - 2
        above: list[str] = []
        while i >= 0 and lines[i].strip().startswith("#:"):
            above.insert(0, lines[i].strip()[2:].strip())
            i -= 1
        if above:
            docs[node.target.id] = " ".join(above)
            continue
        last = lines[node.end_lineno - 1]  # type: ignore[operator]
        if "  # " in last:
            docs[node.target.id] = last.split("  # ", 1)[1].strip()
    return docs


def _type_name(t: Any) -> str:
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin is typing.Union:
        parts = [_type_name(a) for a in args if a is not type(None)]
        return "|".join(parts) + ("|null" if type(None) in args else "")
    if origin in (list, typing.List):
        return f"list[{_type_name(args[0])}]" if args else "list"
    if origin in (dict, typing.Dict):
        return "dict"
    if t is Any:
        return "any"
    return getattr(t, "__name__", str(t))


def _show(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v if v else "''"
    if dataclasses.is_dataclass(v):
        return "{...}"
    return json.dumps(v, default=lambda x: dataclasses.asdict(x) if dataclasses.is_dataclass(x) else str(x))


def _is_section(t: Any) -> bool:
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _choices(f: dataclasses.Field) -> tuple[str, ...] | None:
    c = f.metadata.get("choices")
    if c is None:
        return None
    return tuple(c() if callable(c) else c)


def keys(schema: type, prefix: str = "") -> list[Key]:
    """Every key of a schema (nested sections flattened to dotted keys), documented."""
    hints = typing.get_type_hints(schema)
    docs = _comment_docs(schema)
    out: list[Key] = []
    for f in dataclasses.fields(schema):
        t = hints[f.name]
        name = prefix + f.name
        if _is_section(t):
            out += keys(t, name + ".")
            continue
        help_ = f.metadata.get("help") or docs.get(f.name, "")
        required = f.default is MISSING and f.default_factory is dataclasses.MISSING  # type: ignore[misc]
        if f.default is not dataclasses.MISSING and f.default is not MISSING:
            default = _show(f.default)
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = _show(f.default_factory())  # type: ignore[misc]
        else:
            default = "(required)"
        is_map = typing.get_origin(t) in (dict, typing.Dict)
        out.append(Key(name + (".KEY" if is_map else ""), _type_name(t), default, help_, _choices(f), required))
    return out


def _section_fields(schema: type, dotted: str) -> tuple[type | None, list[str]]:
    """The section class at ``dotted`` (a dotted path of section names) and its field names."""
    cls: Any = schema
    for part in [p for p in dotted.split(".") if p]:
        hints = typing.get_type_hints(cls)
        if part not in hints or not _is_section(hints[part]):
            return None, []
        cls = hints[part]
    return cls, [f.name for f in dataclasses.fields(cls)]


def valid_keys_text(schema: type, section: str = "") -> str:
    _, names = _section_fields(schema, section)
    pre = f"{section}." if section else ""
    return ", ".join(pre + n for n in names)


def unknown_key_message(schema: type, full_key: str) -> str:
    """``unknown key 'x.y'; did you mean 'x.z'? valid keys: ...`` for a dotted key."""
    section, _, leaf = full_key.rpartition(".")
    cls, names = _section_fields(schema, section)
    while cls is None and section:  # the typo is in the section name itself
        section, _, leaf = section.rpartition(".")
        cls, names = _section_fields(schema, section)
    pre = f"{section}." if section else ""
    close = difflib.get_close_matches(leaf, names, n=1, cutoff=0.6)
    hint = f"; did you mean {pre + close[0]!r}?" if close else ";"
    return f"unknown key {full_key!r}{hint} valid keys{' of ' + section if section else ''}: {', '.join(pre + n for n in names)}"


# ============================================================================ parsing
def _omegaconf_message(schema: type, exc: OmegaConfBaseException, values: dict[str, str]) -> str:
    key = str(getattr(exc, "full_key", "") or "")
    first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    if isinstance(exc, ConfigKeyError) and key:
        return unknown_key_message(schema, key)
    if isinstance(exc, MissingMandatoryValue) and key:
        return f"{key} is required ({_help_of(schema, key)})"
    if isinstance(exc, ValidationError) and key:
        raw = values.get(key)
        expected = next((k.type for k in keys(schema) if k.key == key), "?")
        shown = f"{key}={raw}" if raw is not None else key
        return f"{shown}: expected {expected} ({first})"
    return f"{key + ': ' if key else ''}{first}"


def _help_of(schema: type, key: str) -> str:
    return next((k.help for k in keys(schema) if k.key == key), "")


def _unparsable(dotlist: Sequence[str], exc: Exception) -> str:
    """The argument a parse failed on (each is parsed alone to find it), with YAML's reason."""
    for item in dotlist:
        try:
            OmegaConf.from_dotlist([item])
        except Exception as one:  # noqa: BLE001 - any parse error of this item
            key, _, raw = item.partition("=")
            return (f"cannot parse {item!r}: {str(one).splitlines()[0]}. Values are YAML; quote one that has ': ', "
                    f"'#' or brackets in it: {key}='\"{raw}\"'")
    return f"cannot parse the arguments {list(dotlist)}: {str(exc).splitlines()[0]}"


def parse_config(schema: type, argv: Sequence[str], *, bases: Sequence[Any] = (), positional: str | None = None,
                 passthrough: str | None = None, as_object: bool = True) -> Any:
    """``key=value`` arguments over ``bases`` (mappings or configs, e.g. a preset file) over the
    schema's defaults; returns the dataclass instance (or the typed DictConfig), raising
    :class:`ConfigError` naming the key and the valid keys or choices.

    ``passthrough``: a list field that receives every argument after a ``--`` verbatim (another
    command's overrides, e.g. the fit overrides of a sweep's runs: ``-- trainer.max_steps=3``)."""
    argv = list(argv)
    rest: list[str] | None = None
    if "--" in argv:
        if passthrough is None:
            raise ConfigError(f"'--' is not an argument of this command; valid keys: {valid_keys_text(schema)}")
        i = argv.index("--")
        argv, rest = argv[:i], argv[i + 1:]
    dotlist: list[str] = []
    given: dict[str, str] = {}
    for arg in argv:
        key, sep, raw = arg.partition("=")
        if not sep:
            if positional is not None and positional not in given:
                key, raw = positional, arg
            else:
                raise ConfigError(f"argument {arg!r} is not key=value; valid keys: {valid_keys_text(schema)}")
        key = key.strip()
        if key in given:
            raise ConfigError(f"{key} given twice ({key}={given[key]} and {key}={raw})")
        given[key] = raw
        dotlist.append(f"{key}={raw}")
    try:
        cli = OmegaConf.from_dotlist(dotlist)
    except Exception as exc:  # OmegaConf's own errors, and yaml errors in a value
        raise ConfigError(_unparsable(dotlist, exc)) from None
    try:
        merged = OmegaConf.merge(OmegaConf.structured(schema), *bases, cli)
        OmegaConf.to_container(merged, throw_on_missing=True)
    except OmegaConfBaseException as exc:
        raise ConfigError(_omegaconf_message(schema, exc, given)) from None
    _check_choices(schema, merged)
    if not as_object:
        if rest:
            raise ConfigError("'--' arguments need a dataclass result (as_object=True)")
        return merged
    obj = OmegaConf.to_object(merged)
    if rest:  # verbatim: a ${...} in them is the other command's interpolation, not ours
        setattr(obj, passthrough, [*getattr(obj, passthrough), *rest])
    return obj


def _check_choices(schema: type, cfg: DictConfig, prefix: str = "") -> None:
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        t = hints[f.name]
        if _is_section(t):
            _check_choices(t, cfg[f.name], prefix + f.name + ".")
            continue
        choices = _choices(f)
        value = cfg[f.name]
        if choices is None or value is None:
            continue
        if OmegaConf.is_list(value):  # a list key: every entry one of the choices
            bad = [v for v in value if v not in choices]
            if bad:
                raise ConfigError(f"{prefix}{f.name}: {', '.join(map(repr, bad))} not valid; valid choices: {', '.join(choices)}")
        elif value not in choices:
            raise ConfigError(f"{prefix}{f.name}={value!r} is not a valid choice; valid choices: {', '.join(choices)}")


def as_list(value: Any) -> list[Any]:
    """A key that takes one value or a list (``results=DIR`` or ``results=[A,B]``) as a list."""
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value)
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


# ============================================================================ commands
@dataclass
class Command:
    """One ``python -m affordvla.<name>`` command."""

    name: str
    schema: type
    #: the module docstring (its first paragraph is the usage line and what the command does)
    doc: str = ""
    #: a key that one bare argument fills (``sweep FILE.sweep.yaml``)
    positional: str | None = None
    #: a list key that takes every argument after ``--`` verbatim (:func:`parse_config`)
    passthrough: str | None = None
    #: argv -> config; default :func:`parse_config` over the schema
    parser: Callable[[list[str]], Any] | None = None
    #: extra help after the keys (config groups, presets, registries), computed when asked
    epilog: Callable[[], str] | None = None
    #: what the command does with its parsed config (returns the exit code)
    body: Callable[[Any], int | None] | None = None

    @property
    def prog(self) -> str:
        return f"affordvla.{self.name}"

    def parse(self, argv: Sequence[str]) -> Any:
        if self.parser is not None:
            return self.parser(list(argv))
        return parse_config(self.schema, argv, positional=self.positional, passthrough=self.passthrough)

    def main(self, argv: Sequence[str] | None = None) -> int:
        """The command's entry point (``python -m`` and the console script): :func:`run`."""
        if self.body is None:
            raise TypeError(f"{self.prog}: Command has no body")
        return run(self, self.body, argv)

    def help(self) -> str:
        paras = inspect.cleandoc(self.doc).split("\n\n") if self.doc else [f"python -m {self.prog} key=value ..."]
        head = paras[0] if "python -m" in paras[0] or len(paras) == 1 else "\n\n".join(paras[:2])
        rows = keys(self.schema)
        width = min(max(len(k.key) for k in rows), 34)
        twidth = min(max(len(k.type) for k in rows), 18)
        lines = [head, "", f"console script: affordvla-{self.name.replace('_', '-')} (same arguments)", "",
                 "keys (key=value; values in YAML syntax: true/false, null, [a,b]; unknown keys exit 2):"]
        for k in rows:
            default = k.default if len(k.default) <= 40 else k.default[:37] + "..."
            choices = f" [choices: {', '.join(k.choices)}]" if k.choices else ""
            lines.append(f"  {k.key:<{width}}  {k.type:<{twidth}}  = {default}  {k.help}{choices}")
        if self.passthrough:
            lines.append(f"  -- ARG ...  every argument after -- is appended to {self.passthrough} verbatim")
        if self.epilog is not None:
            extra = self.epilog()
            if extra:
                lines += ["", extra]
        return "\n".join(lines)


def run(command: Command, body: Callable[[Any], int | None], argv: Sequence[str] | None = None) -> int:
    """Parse, then run ``body(cfg)``; help -> 0, bad input -> 2 with the message on stderr."""
    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in HELP_FLAGS for a in args):
        try:
            print(command.help())
        except BrokenPipeError:  # `--help | head`
            pass
        return 0
    try:
        cfg = command.parse(args)
        rc = body(cfg)
    except InputError as exc:
        print(f"{command.prog}: {exc}", file=sys.stderr)
        print(f"(python -m {command.prog} --help lists every key)", file=sys.stderr)
        return USAGE_EXIT
    return int(rc or 0)


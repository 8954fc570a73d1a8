"""The one command-line convention (affordvla.cli): every command's --help lists typed, documented
keys; a mistyped key, a wrong type, a value outside its choices or a missing required key exits 2
before any work, naming the valid keys; console scripts and ``python -m`` reach the same main."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import pytest

from affordvla import cli
from affordvla.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _command(name: str) -> cli.Command:
    return importlib.import_module(f"affordvla.{name}").COMMAND


@pytest.mark.parametrize("name", cli.COMMANDS)
def test_help_lists_every_key_with_type_default_and_help(name, capsys):
    cmd = _command(name)
    rows = cli.keys(cmd.schema)
    assert rows, name
    undocumented = [k.key for k in rows if not k.help.strip()]
    assert not undocumented, f"{name}: keys without help: {undocumented}"
    mod = importlib.import_module(f"affordvla.{name}")
    assert mod.main(["--help"]) == 0
    out = capsys.readouterr().out
    for k in rows:
        line = next((ln for ln in out.splitlines() if ln.strip().startswith(k.key + " ")), None)
        assert line is not None, f"{name} --help does not list {k.key}"
        assert k.type in line and k.help[:30] in line, line


def _typo(key: str) -> str:
    return key[:-1] + ("x" if key[-1] != "x" else "y")


def _run(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_every_command_rejects_a_typo_with_exit_2_and_the_valid_keys():
    """Through ``python -m`` (the modules' ``__main__`` wiring), in parallel: a typo of the command's
    first key fails before any work, suggesting the key and listing the valid ones."""
    cases = []
    for name in cli.COMMANDS:
        first = cli.keys(_command(name).schema)[0].key
        cases.append((name, first, [f"affordvla.{name}", f"{_typo(first)}=1"]))
    with ThreadPoolExecutor(3) as pool:
        results = list(pool.map(lambda c: _run(c[2]), cases))
    for (name, first, _), r in zip(cases, results):
        assert r.returncode == 2, (name, r.returncode, r.stderr[-2000:])
        assert f"unknown key '{_typo(first)}'" in r.stderr and f"did you mean '{first}'" in r.stderr, (name, r.stderr)
        assert "valid keys" in r.stderr and "Traceback" not in r.stderr, (name, r.stderr)


@pytest.mark.parametrize(
    "name, args, needles",
    [
        ("serve", ["checkpoint=x.ckpt", "port=abc"], ["port=abc", "expected int"]),
        ("tables", ["results=x", "format=html"], ["format='html' is not a valid choice", "markdown, latex"]),
        ("export", ["out=x"], ["checkpoint is required"]),
        ("record", ["progress=maybe"], ["progress=maybe", "expected bool"]),
        ("evaluate", ["checkpoint=x", "protocol.max_stepz=3"], ["unknown key 'protocol.max_stepz'", "protocol.max_steps"]),
        ("evaluate", ["checkpoint=x", "sim=nope"], ["sim='nope'", "pick_cube"]),
        ("ablate", ["table=pooling", "seeds=3"], ["seeds"]),
        ("annotate", ["dataset=x", "segmenter=sam9"], ["segmenter='sam9' is not a valid choice", "color_prompt"]),
        ("sweep", ["a.sweep.yaml", "b.sweep.yaml"], ["not key=value"]),
        ("convert", ["src=a", "out=b", "src=c"], ["src given twice"]),
        ("fit", ["trainer.max_stepz=3"], ["unknown key 'trainer.max_stepz'", "did you mean 'trainer.max_steps'"]),
        ("fit", ["trainer.max_steps=abc"], ["trainer.max_steps=abc", "Integer"]),
        ("validate", ["pooling=nope"], ["pooling/nope", "topk_st"]),
    ],
)
def test_bad_values_exit_2_naming_key_and_fix(name, args, needles, capsys):
    mod = importlib.import_module(f"affordvla.{name}")
    assert mod.main(args) == 2
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, (n, err)


@dataclass
class _Section:
    depth: int = cli.option(2, "a nested key")


@dataclass
class _Schema:
    path: str = cli.option(help="required string")
    flag: bool = cli.option(False, "a boolean")
    n: Optional[int] = cli.option(None, "optional int")
    seeds: List[int] = cli.option(help="a list", default_factory=lambda: [0])
    mode: str = cli.option("a", "a choice", choices=("a", "b"))
    rest: List[str] = cli.option(help="passthrough", default_factory=list)
    #: documented by a comment
    sub: _Section = cli.option(help="section", default_factory=_Section)


def test_one_grammar_for_every_type():
    c = cli.parse_config(_Schema, ["path=p", "flag=true", "n=null", "seeds=[1,2]", "mode=b", "sub.depth=5"])
    assert (c.path, c.flag, c.n, c.seeds, c.mode, c.sub.depth) == ("p", True, None, [1, 2], "b", 5)
    for raw, want in (("yes", True), ("on", True), ("1", True), ("false", False), ("no", False), ("off", False)):
        assert cli.parse_config(_Schema, ["path=p", f"flag={raw}"]).flag is want
    c = cli.parse_config(_Schema, ["bare", "--", "run_dir=r/${name}", "x=1"], positional="path", passthrough="rest")
    assert c.path == "bare" and c.rest == ["run_dir=r/${name}", "x=1"]
    with pytest.raises(ConfigError, match=r"unknown key 'sub.dept'; did you mean 'sub.depth'\?"):
        cli.parse_config(_Schema, ["path=p", "sub.dept=1"])
    with pytest.raises(ConfigError, match="path is required"):
        cli.parse_config(_Schema, [])
    with pytest.raises(ConfigError, match="mode='c' is not a valid choice; valid choices: a, b"):
        cli.parse_config(_Schema, ["path=p", "mode=c"])
    with pytest.raises(ConfigError, match="'--' is not an argument"):
        cli.parse_config(_Schema, ["path=p", "--", "x=1"])


def test_console_scripts_cover_every_command():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {f"affordvla-{c}": f"affordvla.{c}:main" for c in cli.COMMANDS}
    for c in cli.COMMANDS:
        assert callable(importlib.import_module(f"affordvla.{c}").main)


def test_console_script_runs_when_installed():
    exe = Path(sys.executable).parent / "affordvla-export"
    if not exe.exists():
        pytest.skip("console scripts not installed in this environment (pip install -e . writes them)")
    r = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "checkpoint" in r.stdout


def test_an_unparsable_value_is_named_with_the_way_to_quote_it():
    """A YAML error in one value names that argument alone (not the whole command line) and how to quote it."""
    @dataclass
    class Small:
        note: str = ""
        n: int = 1

    with pytest.raises(ConfigError) as err:
        cli.parse_config(Small, ["n=2", "note=a: b: c"])
    msg = str(err.value)
    assert msg.startswith("cannot parse 'note=a: b: c': mapping values are not allowed here") and "n=2" not in msg
    assert """note='"a: b: c"'""" in msg
    assert cli.parse_config(Small, ['note="a: b: c"']).note == "a: b: c"

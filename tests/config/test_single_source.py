"""Each setting is declared once (issue 23): a group option states only what it changes from the
schema's defaults, and a list of valid values is written in one place and imported elsewhere."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterator

from omegaconf import DictConfig, OmegaConf

from affordvla.config.schema import FitConfig
from affordvla.config.store import config_dir

SRC = Path(__file__).resolve().parents[2] / "src" / "affordvla"

#: groups whose files are not composed over the schema's defaults: scale files are global
#: (``# @package _global_``) and come after the group options, so a value there that equals the
#: schema default still overrides whatever the selected option set
NOT_OVER_DEFAULTS = {"scale"}


# ============================================================================ YAML values restating a default
def _leaves(raw: dict, base: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of each leaf of a group file; a mapping is descended into where the
    schema has a section there (a free-form dict and a list are one value: they replace the default)."""
    for key, value in raw.items():
        sub = base.get(key) if isinstance(base, DictConfig) else None
        if isinstance(value, dict) and isinstance(sub, DictConfig) and OmegaConf.get_type(sub) not in (dict, None):
            yield from _leaves(value, sub, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=False) if OmegaConf.is_config(node) else node


def restated_defaults(root: Path, schema: type = FitConfig) -> list[str]:
    """``group/file.yaml: key = value`` for each value of a group option under ``root`` that equals
    what the option is composed over (the schema's default of the key, or the option it extends
    with its own defaults list): removing it would not change any composition. A value equal to the
    file's own name is kept: it says which option the file is (``pooling/hard.yaml: name: hard``)."""
    defaults = OmegaConf.structured(schema)
    found = []
    for gdir in sorted(p for p in root.iterdir() if p.is_dir()):
        if gdir.name not in defaults or gdir.name in NOT_OVER_DEFAULTS:
            continue  # not a section of the fit config (ablate and sim presets) or not over its defaults
        for path in sorted(gdir.glob("*.yaml")):
            text = path.read_text()
            if "# @package" in "\n".join(text.splitlines()[:3]):
                continue
            raw = OmegaConf.to_container(OmegaConf.create(text or "{}"), resolve=False) or {}
            base = defaults[gdir.name]
            for parent in raw.pop("defaults", []):  # an option extending a sibling option
                extra = OmegaConf.to_container(OmegaConf.load(gdir / f"{parent}.yaml"), resolve=False)
                base = OmegaConf.merge(base, {k: v for k, v in extra.items() if k != "defaults"})
            merged = OmegaConf.merge(base, raw)
            for key, value in _leaves(raw, base):
                if isinstance(value, str) and ("${" in value or value == path.stem):
                    continue
                got = _plain(OmegaConf.select(merged, key, throw_on_resolution_failure=False))
                want = _plain(OmegaConf.select(base, key, throw_on_resolution_failure=False))
                if got == want and type(got) is type(want):
                    found.append(f"{gdir.name}/{path.name}: {key} = {got!r}")
    return found


def test_group_options_restate_no_schema_default():
    found = restated_defaults(config_dir())
    assert not found, "remove these values (they equal what the option is composed over):\n" + "\n".join(found)


def test_the_restated_default_finder_finds_one(tmp_path):
    (tmp_path / "optim").mkdir()
    (tmp_path / "optim" / "plain.yaml").write_text("lr_vlm: 3.0e-4\nbetas: [0.9, 0.95]\nema:\n  decay: 0.999\n")
    (tmp_path / "optim" / "child.yaml").write_text("defaults:\n  - plain\nlr_vlm: 1.0e-5\n")  # overrides plain's
    (tmp_path / "pooling").mkdir()
    (tmp_path / "pooling" / "topk_st.yaml").write_text("name: topk_st\nk: 4\n")  # its name: kept
    (tmp_path / "scale").mkdir()
    (tmp_path / "scale" / "x.yaml").write_text("optim:\n  betas: [0.9, 0.95]\n")  # not over the defaults
    assert restated_defaults(tmp_path) == ["optim/plain.yaml: betas = [0.9, 0.95]", "optim/plain.yaml: ema.decay = 0.999"]


# ============================================================================ choice lists written twice
#: lists written in more than one place in code this change did not touch: the set, the files that
#: may hold it, and where the one declaration should live. Remove an entry when its files import it.
ALLOWED_REPEATS: dict[frozenset[str], tuple[set[str], str]] = {
    frozenset({"av1", "h264"}): ({"config/schema.py", "data/convert.py", "data/lerobot/video.py", "data/record.py"},
                                 "data/*: import VIDEO_CODECS from affordvla.config.schema"),
    frozenset({"compute", "meta"}): ({"config/schema.py", "data/lerobot/samples.py"},
                                     "data/lerobot/samples.py: import NORMALIZATION_STATS from affordvla.config.schema"),
    frozenset(("vlm", "action_head", "w_aff", "affordance_head", "aff_queries")): (
        {"config/schema.py", "training/optim.py"}, "training/optim.py GROUP_LR: keyed by affordvla.config.schema.FREEZABLE"),
    frozenset(("action_head", "language_model", "vision", "affordance_head")): (
        {"config/schema.py", "training/compile.py"}, "training/compile.py PARTS: keyed by COMPILE_PARTS"),
    frozenset({"all", "missing", "never"}): ({"ablation/ablate.py", "ablation/spread.py"}, "ablation: one LAUNCH"),
    frozenset({"experiment", "run_dir", "seed"}): ({"ablation/ablate.py", "ablation/spread.py"}, "ablation: one constant"),
    frozenset({"--help", "-h", "help"}): ({"cli.py", "ablation/kernel_probe.py"}, "ablation/kernel_probe.py: cli.HELP_FLAGS"),
    frozenset({"auto", "bfloat16", "float32"}): ({"evaluation/runner.py", "inference/checkpoint.py", "inference/server.py"},
                                                 "evaluation/inference: tuple(inference.checkpoint.INFERENCE_DTYPES)"),
    frozenset({"masks", "external_masks"}): ({"data/datamodule.py"}, "data/datamodule.py: one constant"),
    frozenset({"epoch", "step"}): ({"reporting/figures.py", "training/loggers.py"}, "one constant of the non-metric CSV columns"),
}


def _string_set(node: ast.AST) -> frozenset[str] | None:
    """The strings of a tuple/list/set literal (or a dict literal's keys) of two or more strings."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("frozenset", "set", "tuple") \
            and len(node.args) == 1:
        node = node.args[0]
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        elts = node.elts
    elif isinstance(node, ast.Dict):
        elts = node.keys
    else:
        return None
    if len(elts) < 2 or not all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in elts):
        return None
    values = frozenset(e.value for e in elts)  # type: ignore[union-attr]
    return values if len(values) > 1 else None


def choice_lists(tree: ast.AST) -> Iterator[tuple[frozenset[str], int]]:
    """Literal lists of valid values in a module: module- and class-level constants (tuples, lists,
    sets, dict keys), ``choices=`` / ``valid=`` arguments, arguments of a ``*choice*(...)`` call, and
    the right side of ``x in (...)`` / ``x not in (...)``."""
    sites: list[ast.AST] = []
    for scope in [tree, *(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef))]:
        for st in scope.body:  # type: ignore[attr-defined]
            if isinstance(st, (ast.Assign, ast.AnnAssign)) and st.value is not None:
                targets = st.targets if isinstance(st, ast.Assign) else [st.target]
                if not any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
                    sites.append(st.value)
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            sites += [k.value for k in node.keywords if k.arg in ("choices", "valid")]
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if "choice" in name.lower():
                sites += node.args
        elif isinstance(node, ast.Compare):
            sites += [c for op, c in zip(node.ops, node.comparators) if isinstance(op, (ast.In, ast.NotIn))]
    for site in sites:
        values = _string_set(site)
        if values:
            yield values, site.lineno


def repeated_choice_lists(root: Path) -> dict[frozenset[str], list[str]]:
    """Lists of valid values written (as the same set) in two or more places under ``root``."""
    where: dict[frozenset[str], list[str]] = defaultdict(list)
    for path in sorted(root.rglob("*.py")):
        for values, line in choice_lists(ast.parse(path.read_text())):
            where[values].append(f"{path.relative_to(root).as_posix()}:{line}")
    return {values: places for values, places in where.items() if len(places) > 1}


def test_no_choice_list_is_written_twice():
    repeats = repeated_choice_lists(SRC)
    bad = {tuple(sorted(v)): places for v, places in repeats.items()
           if v not in ALLOWED_REPEATS or not {p.split(":")[0] for p in places} <= ALLOWED_REPEATS[v][0]}
    assert not bad, ("lists of valid values written more than once: declare each once (affordvla.config.schema "
                     f"for config keys) and import it: {bad}")
    stale = [sorted(v) for v in ALLOWED_REPEATS if v not in repeats]
    assert not stale, f"no longer repeated: remove from ALLOWED_REPEATS: {stale}"


def test_the_choice_list_finder_finds_a_repeat(tmp_path):
    (tmp_path / "a.py").write_text('MODES = ("x", "y")\n\ndef f(m):\n    return m in ("p", "q")\n')
    (tmp_path / "b.py").write_text('TABLE = {"y": 1, "x": 2}\nOTHER = ("p",)\n\ndef g(m):\n    _choice("k", m, ["q", "p"])\n'
                                   '    return [("x", "y")]  # in a function body: not a declaration\n')
    assert repeated_choice_lists(tmp_path) == {frozenset({"x", "y"}): ["a.py:1", "b.py:1"],
                                               frozenset({"p", "q"}): ["a.py:4", "b.py:5"]}

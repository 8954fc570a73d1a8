"""Every name the package's documentation gives resolves: each ``affordvla.<dotted.name>`` /
``affordvla_sim.<dotted.name>`` / ``affordvla_client.<dotted.name>`` in a module, class or
function docstring (or a ``#:`` attribute doc comment) under src/affordvla, plain or in a Sphinx
role (``:mod:``, ``:func:``, ``:class:``, ``:meth:``, ...), and each role's relative target
(``:meth:`stats```, ``:mod:`.workers```, looked up from the class / module / package it sits in).

A name resolves when its longest importable module prefix imports and ``getattr`` finds the rest
(a class's annotated fields and ``self.<name>`` attributes count). affordvla_sim is never imported
(its modules may import what only the sim venvs have): its names, and those of any module whose
import needs a missing optional dependency, are looked up in the source (ast) instead.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import io
import re
import tokenize
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGES = ("affordvla", "affordvla_sim", "affordvla_client")
NEVER_IMPORTED = ("affordvla_sim",)
#: a dotted name in prose; not part of a path (src/affordvla/...) or a longer word
NAME = re.compile(r"(?<![\w./\\-])((?:affordvla|affordvla_sim|affordvla_client)(?:\.[A-Za-z_]\w*)+)")
#: a Sphinx cross-reference role: ``:func:`~pkg.mod.f```, ``:py:class:`title <Target>```
ROLE = re.compile(r":(?:py:)?(?:mod|func|class|meth|attr|data|exc|obj|const):`([^`]+)`")
#: ``affordvla.json`` and the like are file names, not Python names
FILE_SUFFIXES = {"json", "yaml", "yml", "md", "txt", "toml", "py", "csv", "log", "safetensors", "ckpt"}


# ------------------------------------------------------------------------------------ resolving
def source_file(module: str) -> Path | None:
    base = SRC.joinpath(*module.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


_TREES: dict[Path, ast.Module] = {}


def _tree(path: Path) -> ast.Module:
    if path not in _TREES:
        _TREES[path] = ast.parse(path.read_text())
    return _TREES[path]


def _statements(body):
    """A scope's statements, into if/try/with/for blocks (not into nested functions or classes)."""
    for node in body:
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                yield from _statements(getattr(node, field, None) or [])


def _names(target) -> list[str]:
    if isinstance(target, ast.Name):
        return [target.id]
    if isinstance(target, (ast.Tuple, ast.List)):
        return [n for t in target.elts for n in _names(t)]
    return []


def _bindings(scope, module: str, is_package: bool) -> dict[str, object]:
    """Name -> its ast node, or the absolute dotted name it was imported from."""
    out: dict[str, object] = {}
    for node in _statements(scope.body):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out[node.name] = node
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for t in getattr(node, "targets", None) or [node.target]:
                out.update(dict.fromkeys(_names(t), node))
        elif isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, *([base] if base else [])])
            for a in node.names:
                out[a.asname or a.name] = f"{base}.{a.name}"
    if isinstance(scope, ast.ClassDef):  # instance attributes: self.<name> = ... in its methods
        for fn in scope.body:
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(fn):
                    for t in getattr(node, "targets", None) or [getattr(node, "target", None)]:
                        if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self":
                            out.setdefault(t.attr, node)
    return out


def resolve_in_source(module: str, rest: list[str]) -> bool:
    """Look ``rest`` up in ``module``'s source, never importing it."""
    path = source_file(module)
    if path is None:
        return False
    scope = _tree(path)
    for i, part in enumerate(rest):
        if not isinstance(scope, (ast.Module, ast.ClassDef)):
            return False  # an attribute of a function or a variable: not checkable, not a documented name
        if isinstance(scope, ast.Module) and source_file(f"{module}.{part}"):
            return resolve(".".join([module, *rest[i:]]))  # a submodule
        found = _bindings(scope, module, path.name == "__init__.py").get(part)
        if found is None:
            return False
        if isinstance(found, str):  # imported: resolve where it comes from
            if found.split(".")[0] in PACKAGES:
                return resolve(".".join([found, *rest[i + 1:]]))
            return True  # a third-party object: out of scope
        scope = found
    return True


def _getattrs(obj, rest: list[str]) -> bool:
    for i, part in enumerate(rest):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            if isinstance(obj, type) and obj.__module__.split(".")[0] in PACKAGES:
                # an annotated field without a default, an instance attribute: read the class's source
                return resolve_in_source(obj.__module__, [*obj.__qualname__.split("."), *rest[i:]])
            return False
    return True


def _resolve_external(parts: list[str]) -> bool:
    """A third-party name (a role's ``~lightning.pytorch.strategies.DeepSpeedStrategy``): imported."""
    if len(parts) < 2 or importlib.util.find_spec(parts[0]) is None:
        return False
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        return _getattrs(obj, parts[i:])
    return False


def resolve(dotted: str) -> bool:
    """Whether ``dotted`` exists (a name in one of PACKAGES, or an importable third-party name)."""
    parts = dotted.split(".")
    if parts[0] not in PACKAGES:
        return _resolve_external(parts)
    for i in range(len(parts), 0, -1):
        module = ".".join(parts[:i])
        if source_file(module) is None:
            continue
        if parts[0] in NEVER_IMPORTED:
            return resolve_in_source(module, parts[i:])
        try:
            obj = importlib.import_module(module)
        except ImportError as exc:
            if (exc.name or "").split(".")[0] in PACKAGES:
                raise  # our own import is broken: a bug, not a missing optional dependency
            return resolve_in_source(module, parts[i:])
        return _getattrs(obj, parts[i:])
    return False


# ------------------------------------------------------------------------------------ collecting
def _class_scopes(tree: ast.Module) -> list[tuple[int, int, str]]:
    """(first line, last line, qualified name) of every class not nested in a function."""
    out = []

    def visit(body, prefix: str) -> None:
        for node in _statements(body):
            if isinstance(node, ast.ClassDef):
                out.append((node.lineno, node.end_lineno, prefix + node.name))
                visit(node.body, f"{prefix}{node.name}.")

    visit(tree.body, "")
    return out


def documentation(text: str, tree: ast.Module):
    """(first line, text) of every docstring and ``#:`` comment in one module's source."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                yield node.body[0].lineno, doc
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT and tok.string.startswith("#:"):
            yield tok.start[0], tok.string


def _role_target(raw: str) -> str:
    m = re.search(r"<([^>]+)>\s*$", raw)
    target = (m.group(1) if m else raw).strip().lstrip("~!")
    return target[:-2] if target.endswith("()") else target


def references_in(text: str, module: str, is_package: bool = False):
    """(line, name as written, candidate absolute names) of each name one module's documentation
    gives. A role's relative target is looked up in the enclosing classes, the module, then taken
    as absolute; ``.name`` is beside the module in its package."""
    tree = ast.parse(text)
    package = module if is_package else module.rpartition(".")[0]
    classes = _class_scopes(tree)
    for start, doc in documentation(text, tree):
        for m in NAME.finditer(doc):
            name = m.group(1)
            if name.rsplit(".", 1)[-1] not in FILE_SUFFIXES:
                yield start + doc.count("\n", 0, m.start()), name, [name]
        for m in ROLE.finditer(doc):
            raw, line = m.group(1), start + doc.count("\n", 0, m.start())
            target = _role_target(raw)
            if target.split(".")[0] in PACKAGES:
                continue  # a plain name, found above
            if target.startswith("."):
                yield line, raw, [package + target]
                continue
            enclosing = sorted((c for c in classes if c[0] <= line <= c[1]), key=lambda c: -c[0])
            yield line, raw, [f"{module}.{c[2]}.{target}" for c in enclosing] + [f"{module}.{target}", target]


def references(path: Path):
    return references_in(path.read_text(), _module_of(path), path.name == "__init__.py")


def _sources() -> list[Path]:
    return sorted((SRC / "affordvla").rglob("*.py"))


# ------------------------------------------------------------------------------------ tests
def test_every_documented_name_resolves():
    broken = []
    for path in _sources():
        for line, written, candidates in references(path):
            if not any(resolve(c) for c in candidates):
                broken.append(f"{path.relative_to(SRC)}:{line}: {written}")
    assert not broken, "documentation names what does not exist:\n" + "\n".join(sorted(set(broken)))


@pytest.mark.parametrize("name, ok", [
    ("affordvla.models.build.build_policy", True),  # a function
    ("affordvla.config.schema.DataConfig", True),  # a class
    ("affordvla.models.backbone.Qwen3VLBackbone.always_frozen_ids", True),  # an instance attribute
    ("affordvla.errors", True),
    ("affordvla.data.lerobot.LeRobotReader", True),  # re-exported by a package
    ("affordvla_sim.worker.GRIPPER_MAPS", True),  # read from the source, not imported
    ("affordvla_client.client.PolicyClient", True),
    ("affordvla.build", False),  # a module that does not exist
    ("affordvla.models.build.no_such_function", False),
    ("affordvla_sim.worker.NO_SUCH_NAME", False),
    ("affordvla_sim.no_such_module", False),
])
def test_resolve(name, ok):
    assert resolve(name) is ok


def test_the_collector_reads_docstrings_roles_and_doc_comments():
    code = '''"""Module: affordvla.data.batch, :mod:`.sampler`, :func:`~affordvla.models.build.build_policy`,
:class:`Thing` and ``affordvla.json`` (a file name); src/affordvla/errors.py is a path."""

#: a doc comment naming affordvla.training.ema
LIMIT = 1  # an ordinary comment naming affordvla.nowhere


class Thing:
    """:meth:`go`, :class:`title <lightning.pytorch.Trainer>`"""

    def go(self):
        """:meth:`Thing.go`"""
'''
    refs = [(line, w, c) for line, w, c in references_in(code, "affordvla.data.example")]
    assert refs == [
        (1, "affordvla.data.batch", ["affordvla.data.batch"]),
        (1, "affordvla.models.build.build_policy", ["affordvla.models.build.build_policy"]),
        (1, ".sampler", ["affordvla.data.sampler"]),
        (2, "Thing", ["affordvla.data.example.Thing", "Thing"]),
        (9, "go", ["affordvla.data.example.Thing.go", "affordvla.data.example.go", "go"]),
        (9, "title <lightning.pytorch.Trainer>", ["affordvla.data.example.Thing.lightning.pytorch.Trainer",
                                                  "affordvla.data.example.lightning.pytorch.Trainer",
                                                  "lightning.pytorch.Trainer"]),
        (12, "Thing.go", ["affordvla.data.example.Thing.Thing.go", "affordvla.data.example.Thing.go", "Thing.go"]),
        (4, "affordvla.training.ema", ["affordvla.training.ema"]),
    ], refs
    assert [w for _, w, c in references_in(code, "affordvla.data", is_package=True) if w == ".sampler"]
    assert all(any(resolve(x) for x in c) for _, w, c in refs if w not in ("Thing", "go", "Thing.go"))


def test_the_package_documentation_is_read():
    found = {w for p in _sources() for _, w, _ in references(p)}
    assert len(found) > 50, sorted(found)  # the test above is not vacuous

"""The package's layout holds: no import cycle (module-level and function-level imports alike), the
inference side runs without Lightning, the top level holds only the commands and the CLI, and an
import inside a function says why it is not at the top of its module."""

from __future__ import annotations

import ast
import io
import subprocess
import sys
import tokenize
from pathlib import Path

from affordvla import cli

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "affordvla"


def _modules() -> dict[str, Path]:
    mods = {}
    for p in PACKAGE.rglob("*.py"):
        parts = list(p.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = p
    return mods


def import_graph() -> dict[str, set[str]]:
    """Module -> the affordvla modules it imports anywhere in its body (lazy imports count: a cycle
    hidden in a function is still a cycle)."""
    mods = _modules()

    def owner(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                o = owner(t)
                if o and o != m:
                    graph[m].add(o)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, f"import cycles: {found}"


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_rooms_import_downward():
    """utils imports no other part of the package; the simulator side (sim venvs, worker pool) needs
    only config and utils, and recording (data) reaches it directly, never through evaluation."""
    graph = import_graph()

    def rooms_imported_by(room: str) -> set[str]:
        return {t.split(".")[1] if t.count(".") else t for m, ts in graph.items() if m.startswith(f"affordvla.{room}.")
                or m == f"affordvla.{room}" for t in ts} - {room}

    assert rooms_imported_by("utils") == set()
    assert rooms_imported_by("simulation") <= {"config", "utils"}
    assert "evaluation" not in rooms_imported_by("data")


def test_config_is_a_leaf():
    """affordvla.config (the schema, its options, the config's own checks, the store) imports nothing
    of affordvla outside itself but affordvla.errors: every room reads configs, and reading one needs
    no model, data or training code."""
    graph = import_graph()

    def in_config(name: str) -> bool:
        return name == "affordvla.config" or name.startswith("affordvla.config.")

    outside = {m: sorted(t for t in ts if not in_config(t) and t != "affordvla.errors")
               for m, ts in graph.items() if in_config(m)}
    assert not {m: ts for m, ts in outside.items() if ts}, outside


def test_top_level_holds_only_commands_and_the_cli():
    top = {p.stem for p in PACKAGE.glob("*.py")}
    assert top == {"__init__", "cli", "errors", "registry", *cli.COMMANDS}, sorted(top)
    rooms = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert rooms == {"ablation", "config", "data", "evaluation", "inference", "models", "reporting", "segmenters",
                     "simulation", "training", "utils"}, sorted(rooms)


#: third-party packages that are slow to import or optional: imported inside a function only with a reason
HEAVY_PACKAGES = frozenset({"torch", "torchvision", "lightning", "pytorch_lightning", "transformers", "peft",
                            "deepspeed", "wandb", "matplotlib", "av", "mujoco", "robosuite"})


def unexplained_function_imports(source: str) -> list[tuple[int, str]]:
    """(line, statement) of each import inside a function, of the project's own packages
    (``affordvla*``, relative imports included) or of :data:`HEAVY_PACKAGES`, that has no comment:
    none at the end of one of its lines, none on the line directly above, and it is not in a run of
    imports (no blank line between) directly below such a comment."""
    lines = source.splitlines()
    comment_lines, code_lines = set(), set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comment_lines.add(tok.start[0])
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            code_lines.update(range(tok.start[0], tok.end[0] + 1))
    only_comment = comment_lines - code_lines

    in_function: list[ast.Import | ast.ImportFrom] = []

    def walk(node: ast.AST, inside: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if inside and isinstance(child, (ast.Import, ast.ImportFrom)):
                in_function.append(child)
            walk(child, inside or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    walk(ast.parse(source), False)

    def checked(node: ast.Import | ast.ImportFrom) -> bool:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                return True
            names = [node.module or ""]
        else:
            names = [a.name for a in node.names]
        return any(n.startswith("affordvla") or n.split(".")[0] in HEAVY_PACKAGES for n in names)

    by_end = {node.end_lineno: node for node in in_function}
    under: dict[int, bool] = {}

    def under_comment(node: ast.Import | ast.ImportFrom) -> bool:  # a comment line above it or above its run
        if node.lineno not in under:
            above = node.lineno - 1
            under[node.lineno] = above in only_comment or (above in by_end and under_comment(by_end[above]))
        return under[node.lineno]

    def has_reason(node: ast.Import | ast.ImportFrom) -> bool:
        return under_comment(node) or any(n in comment_lines for n in range(node.lineno, node.end_lineno + 1))

    return [(node.lineno, lines[node.lineno - 1].strip()) for node in sorted(in_function, key=lambda n: n.lineno)
            if checked(node) and not has_reason(node)]


def test_the_unexplained_import_finder():
    src = """
import torch


def f():
    import torch
    # lazy: a reason
    from affordvla.models import build
    from affordvla.models import policy

    from affordvla.data import record
    import json
    from affordvla import cli  # lazy: a reason
    from . import sibling
    import lightning as L
"""
    assert unexplained_function_imports(src) == [(6, "import torch"), (11, "from affordvla.data import record"),
                                                 (14, "from . import sibling"), (15, "import lightning as L")]


def test_function_level_imports_say_why():
    """Imports sit at the top of their module (issue 23): one inside a function, of the package's own
    modules or of a slow or optional third-party package (:data:`HEAVY_PACKAGES`), carries its reason
    in a comment (``# lazy: <reason>``): a command's ``--help`` that answers without torch, Lightning,
    transformers or Hydra (measured), an optional dependency, the inference side kept free of Lightning."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        bad = unexplained_function_imports(path.read_text())
        if bad:
            found[str(path.relative_to(SRC))] = bad
    assert not found, f"imports inside functions without a comment saying why (move them to the top): {found}"


def test_inference_never_imports_lightning(tiny_checkpoint, tmp_path):
    """Export, load and serve a policy (one request through the real server) in a fresh process:
    Lightning, DeepSpeed and the training code never get imported."""
    code = f"""
import sys
import numpy as np
from affordvla.inference.checkpoint import export_policy, load_policy
from affordvla.inference.server import PolicyServer
from affordvla_client.client import PolicyClient
out = export_policy({str(tiny_checkpoint)!r}, {str(tmp_path / 'policy')!r})
policy, cfg = load_policy(out)
server = PolicyServer(policy, cfg, port=0)
server.start()
try:
    client = PolicyClient(server.url)
    m = client.metadata
    obs = {{"images": {{v: np.zeros((64, 64, 3), np.uint8) for v in m["views"]}},
           "state": np.zeros(m["state_dim"], np.float32), "instruction": "pick up the red cube"}}
    actions = client.infer(obs)["actions"]
    assert np.asarray(actions).shape[-1] == m["action_dim"], actions
finally:
    server.stop()
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("lightning", "pytorch_lightning", "deepspeed")
             or m.startswith("affordvla.training"))
print("IMPORTED:", bad)
sys.exit(1 if bad else 0)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]

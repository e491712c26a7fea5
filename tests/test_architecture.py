"""The source tree keeps the shape docs/architecture.md describes: layers that import one
way, no import circle, no module over 650 lines, and every module named on that page."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "adafuse"
DOC = ROOT / "docs" / "architecture.md"
MAX_LINES = 650
# Each layer may import from its own and the lower ranks; data and models (one rank) never
# import each other. "adafuse" is the package itself (its version), importable from anywhere.
RANKS = {"adafuse": 0, "core": 0, "ops": 1, "data": 2, "models": 2, "fusion": 3,
         "detector": 4, "engine": 5, "deploy": 6, "cli": 7, "__main__": 8}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The adafuse modules ``name`` imports anywhere in its file (functions included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            candidates = [target, *(f"{target}.{a.name}" for a in node.names)]
        elif isinstance(node, ast.Import):
            candidates = [a.name for a in node.names]
        else:
            continue
        found |= {c for c in candidates if c in known and c != name}
    return found


MODULES = _modules()
GRAPH = {name: _imports(name, path, MODULES) for name, path in MODULES.items()}


def _layer(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else "adafuse"


def test_the_import_graph_parses_and_is_not_trivial():
    # Guards the checks below against a graph that is empty because the parser found nothing.
    assert len(MODULES) > 80
    assert "adafuse.core.errors" in GRAPH["adafuse.data.annotations"]
    assert "adafuse.engine.stages" in GRAPH["adafuse.engine.train_fusion"]


def test_no_import_circle():
    # Tarjan's strongly connected components: any component of two or more is a circle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert circles == []


def test_layers_import_one_way():
    # The package's root module re-exports the public API (adafuse.Detector), lazily.
    wrong = sorted(f"{a} -> {b}" for a, targets in GRAPH.items() for b in targets
                   if a != "adafuse" and RANKS[_layer(b)] > RANKS[_layer(a)]
                   or (RANKS[_layer(b)] == RANKS[_layer(a)] and _layer(a) != _layer(b)
                       and "adafuse" not in (_layer(a), _layer(b))))
    assert wrong == []


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_over_650_lines(name):
    lines = len(MODULES[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{MODULES[name]}: {lines} lines"


def test_architecture_page_names_every_module_and_only_modules_that_exist():
    text = DOC.read_text()
    layers = {p.name for p in PACKAGE.iterdir() if p.is_dir()}
    # Layer modules are named with their folder; the package root's own (`__main__.py`) bare.
    named = {n for n in re.findall(r"`((?:[a-z_]+/)*[a-z_0-9]+\.py)`", text)
             if n.split("/")[0] in layers or n.startswith("__")}
    tree = {str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
            if p.name != "__init__.py" or p.parent == PACKAGE / "cli"}
    assert sorted(named - tree) == [], "named in docs/architecture.md but not in the tree"
    assert sorted(tree - named) == [], "in the tree but not named in docs/architecture.md"

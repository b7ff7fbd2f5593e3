"""The layering of docs/architecture.md, checked on the source: core < robots < io < calibrators < the edges.

Every ``diffeocal`` import is collected with ``ast``, at module level and inside functions alike (a
function-level import is still a dependency; it only hides a cycle from the interpreter), and the
module-level ones must form no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

# Leaves that every layer may import: no diffeocal imports of their own.
# diffeocal.methods is plain data (it names its estimator classes as strings, loaded on use).
LEAVES = {"diffeocal._x64", "diffeocal._version", "diffeocal._files", "diffeocal.methods"}
# What each layer must not import (its own name and anything below it is fine).
FORBIDDEN = {
    "core": ("robots", "io", "calibrators", "cli", "compare", "demo", "datasets", "plots", "resources", "stats"),
    "robots": ("io", "calibrators", "cli", "compare", "demo", "datasets", "plots", "resources", "stats"),
    "io": ("calibrators", "cli", "compare", "demo"),
    # (resources, the memory a fit will need, sits beside the calibrators: they check it before allocating)
    "calibrators": ("cli", "compare", "demo", "datasets", "plots", "stats", "fleet", "cluster", "planning"),
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(imported module, at module level)`` for each ``diffeocal`` import of the file. ``from a import b``
    counts as ``a.b`` where ``a.b`` is a module, else as ``a``; relative imports are resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    top = {id(n) for n in tree.body}
    here = _module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" if _is_module(f"{base}.{a.name}") else base for a in node.names]
        else:
            continue
        out += [(n, id(node) in top) for n in names if n == "diffeocal" or n.startswith("diffeocal.")]
    return out


def _is_module(name: str) -> bool:
    p = SRC.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


MODULES = {_module_name(p): p for p in sorted((SRC / "diffeocal").rglob("*.py"))}
IMPORTS = {name: _imports(p) for name, p in MODULES.items()}


def _layer(name: str) -> str:
    return name.split(".")[1] if "." in name else ""


def test_the_source_is_found():
    assert {"diffeocal", "diffeocal.core.so3", "diffeocal.robots.spec", "diffeocal.io.modelfile",
            "diffeocal.calibrators.parametric"} <= set(MODULES)


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layers_import_only_downward(layer):
    bad = []
    for name, imports in IMPORTS.items():
        if _layer(name) != layer:
            continue
        for target, _ in imports:
            if target in LEAVES:
                continue
            if target == "diffeocal" or _layer(target) in FORBIDDEN[layer]:
                bad.append(f"{name} imports {target}")
    assert not bad, "\n".join(bad)


def test_leaves_import_nothing_of_diffeocal():
    bad = [f"{leaf} imports {t}" for leaf in LEAVES if leaf in IMPORTS for t, _ in IMPORTS[leaf]]
    assert not bad, "\n".join(bad)


def _owner(target: str) -> str:
    """The module that an import of ``target`` runs: the longest known module name it starts with."""
    while target not in MODULES:
        target = target.rpartition(".")[0]
    return target


@pytest.mark.parametrize("level", ["module", "any"])
def test_no_import_cycles(level):
    """None at module level (the interpreter would fail on some orders), and none through function-level
    imports either: those only hide a cycle. The command line's lazy imports (jax, scipy, the estimators)
    point downward and make none."""
    graph = {name: {_owner(t) for t, top in imports if top or level == "any"} - {name}
             for name, imports in IMPORTS.items()}
    # A package's __init__ that imports its own submodules is the usual façade, not a cycle: a submodule
    # that imports its parent package would be (the parent's __init__ runs first), and is kept as an edge.
    for name in graph:
        graph[name] = {t for t in graph[name] if not t.startswith(name + ".")}
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    assert not cycles, "\n".join(cycles)


def test_only_the_command_line_imports_the_command_line():
    """The library (diffeocal.fleet, compare, demo, ...) works without the command line's process settings and
    console; what a command and a library function share lives in the library."""
    bad = [f"{name} imports {t}" for name, imports in IMPORTS.items() if _layer(name) != "cli"
           for t, _ in imports if _layer(t) == "cli"]
    assert not bad, "\n".join(bad)

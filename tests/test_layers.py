"""The import graph reads top-down: no module imports from a higher layer, no cycles.

Every import counts, also the ones inside functions (a lazy import is still a
dependency). Layers, lowest first; the command-line modules sit on top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("occplan", "worldmodel", "controllers")

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("occplan", "occplan.constants", "occplan.errors", "occplan.atomic",
              "occplan.config", "occplan.geometry", "occplan.machine", "occplan.data")),
    ("metrics", ("occplan.metrics",)),
    ("worldmodel", ("worldmodel",)),
    ("costmap", ("occplan.costmap", "occplan.static_world", "occplan.dynamic_carry")),
    ("controllers", ("controllers",)),
    ("planner", ("occplan.planner", "occplan.planners", "occplan.proposals",
                 "occplan.rule_planners")),
    ("eval", ("occplan.eval",)),
    ("sim", ("occplan.sim",)),
    ("viz", ("occplan.viz",)),
    ("cli", ("occplan.cli", "occplan.demo")),
)  # fmt: skip
"""A module belongs to the layer of its longest matching prefix; modules named ``cli``
(``occplan.eval.cli``, ``worldmodel.train.cli``, ...) are the command-line layer."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    if module.split(".")[-1] == "cli":
        return len(LAYERS) - 1
    best, rank = -1, None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, rank = len(p), i
    if rank is None:
        raise AssertionError(f"{module}: not in any layer of tests/test_layers.py")
    return rank


def imports_of(path: Path, module: str) -> set[str]:
    """Internal modules imported by a file (``from pkg import name`` counts ``pkg.name``
    where that is a module, else ``pkg``)."""
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import
                pkg = module.split(".")[: -node.level] if path.name != "__init__.py" else (
                    module.split(".")[: len(module.split(".")) - node.level + 1])
                base = ".".join(pkg + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base
                     for a in node.names]  # fmt: skip
        else:
            continue
        out |= {n for n in names if n.split(".")[0] in PACKAGES}
    return out


FILES = {module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
MODULES = set(FILES)


def graph() -> dict[str, set[str]]:
    return {m: {i for i in imports_of(p, m) if i != m} for m, p in FILES.items()}


def test_every_module_has_a_layer():
    for module in MODULES:
        layer_of(module)


def test_no_module_imports_a_higher_layer():
    bad = [f"{m} ({LAYERS[layer_of(m)][0]}) imports {i} ({LAYERS[layer_of(i)][0]})"
           for m, deps in graph().items() for i in deps if layer_of(i) > layer_of(m)]
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(g[m] & g.keys()):
            if state.get(d) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m, [m])


def test_the_checker_sees_a_violation(tmp_path):
    """The checker itself: a metric importing the planner is caught."""
    f = tmp_path / "x.py"
    f.write_text("def f():\n    from occplan.planner import Planner\n")
    deps = imports_of(f, "occplan.metrics.x")
    assert "occplan.planner" in deps and layer_of("occplan.planner") > layer_of("occplan.metrics.x")

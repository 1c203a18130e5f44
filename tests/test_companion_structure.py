"""The companion's modules form a pipeline, not a hub: the collaborators of
``companion/vehicle.py`` never import it (nor anything that does), and no import in
``companion/`` or ``sim_bridge/`` runs in a circle."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _imports(pkg: str) -> dict[str, set[str]]:
    """module -> the modules of ``pkg`` it imports (relative and absolute, any depth)."""
    out: dict[str, set[str]] = {}
    for path in (ROOT / pkg).glob("*.py"):
        mod = path.stem
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1:
                    if node.module:
                        deps.add(node.module.split(".")[0])
                    else:
                        deps.update(a.name for a in node.names)
                elif node.module and node.module.split(".")[0] == pkg and "." in node.module:
                    deps.add(node.module.split(".")[1])
            elif isinstance(node, ast.Import):
                deps.update(a.name.split(".")[1] for a in node.names if a.name.startswith(pkg + "."))
        out[mod] = {d for d in deps if (ROOT / pkg / f"{d}.py").exists()}
    return out


def _closure(graph, start):
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for d in graph.get(m, ()):
            if d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


def test_no_collaborator_of_the_companion_imports_it():
    g = _imports("companion")
    # the graph holds vehicle.py's collaborators (an empty one would pass vacuously)
    assert {"ground", "messages", "neighbours", "params", "ratecontrol"} <= _closure(g, "vehicle"), g
    for dep in _closure(g, "vehicle"):
        assert "vehicle" not in _closure(g, dep), f"companion/{dep}.py imports companion/vehicle.py back"


def test_no_import_cycle():
    assert "a" in _closure({"a": {"b"}, "b": {"c"}, "c": {"a"}}, "a")  # a cycle is found
    for pkg in ("companion", "sim_bridge"):
        g = _imports(pkg)
        assert len(g) >= 10 and sum(map(len, g.values())) >= 20, (pkg, g)  # the imports were read
        for mod in g:
            assert mod not in _closure(g, mod), f"{pkg}/{mod}.py imports itself through a cycle"

"""The certifier's modules import in one direction (issue 19): no cycle among certifier/, counting the
imports inside functions too (a cycle there is one a call can still trip over, and it hides where a
concept lives). The problem the checks run on sits below the checks, the engine and the backends."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "certifier"


def imports_of(path: Path) -> set[str]:
    """The certifier modules that ``path`` imports anywhere in its code (module names without the package)."""
    names = {p.stem for p in PACKAGE.glob("*.py")}
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "certifier":
                found.update(a.name for a in node.names if a.name in names)
            elif node.module.startswith("certifier."):
                found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names if a.name.startswith("certifier."))
    return found - {path.stem}


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a path that ends where it starts, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        path.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return path[path.index(m) :] + [m]
            if m not in state and (found := visit(m)) is not None:
                return found
        path.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)) is not None:
            return found
    return None


def test_the_certifier_has_no_import_cycle():
    graph = {p.stem: imports_of(p) for p in PACKAGE.glob("*.py")}
    assert graph["engine"] and "problem" in graph["checks"]  # the graph is read (not empty by a bug)
    found = cycle(graph)
    assert found is None, "import cycle: " + " -> ".join(found)


def test_a_cycle_is_found():
    """The finder itself: the circle engine -> backends -> checks -> refine -> engine that issue 19 names."""
    graph = {"engine": {"backends"}, "backends": {"checks"}, "checks": {"refine"}, "refine": {"engine", "rows"}}
    found = cycle(graph)
    assert found is not None and found[0] == found[-1] and set(found) == {"engine", "backends", "checks", "refine"}
    graph["refine"] = {"rows"}
    assert cycle(graph) is None

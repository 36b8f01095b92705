"""The certifier's modules import in one direction (issue 19): no cycle among certifier/, counting the
imports inside functions too (a cycle there is one a call can still trip over, and it hides where a
concept lives), and its subpackages are layers: ``bounds`` (networks and dynamics over a cell) below
``cover`` (the cells) below the checks, below ``run`` (how the checks are run)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "certifier"


def module_name(path: Path) -> str:
    """``certifier/cover/refine.py`` -> ``cover.refine``; a package's ``__init__`` is the package."""
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    found = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    found.pop("", None)
    return found


def imports_of(path: Path, names: set[str]) -> set[str]:
    """The certifier modules that ``path`` imports anywhere in its code (names as ``module_name`` gives)."""
    found: set[str] = set()

    def add(dotted: str) -> None:
        # the longest known module that ``dotted`` names or lies in
        parts = dotted.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in names:
                found.add(".".join(parts[:k]))
                return

    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "certifier" or node.module.startswith("certifier."):
                base = node.module[len("certifier.") :] if node.module != "certifier" else ""
                for a in node.names:
                    full = f"{base}.{a.name}" if base else a.name
                    if full in names:
                        found.add(full)
                    elif base:
                        add(base)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("certifier."):
                    add(a.name[len("certifier.") :])
    return found - ({module_name(path)} if path.is_relative_to(PACKAGE) else set())


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imports_of(path, set(mods)) for name, path in mods.items()}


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
    g = graph()
    assert g["run.engine"] and "problem" in g["checks"] and "bounds.affine" in g["cover.coordinates"]  # read, not empty
    found = cycle(g)
    assert found is None, "import cycle: " + " -> ".join(found)


# What each layer may import besides itself: the spec's terms (margins) and the results' types sit beside the layers.
LAYERS = {
    "bounds": {"margins"},
    "cover": {"bounds", "margins", "results"},
    "run": {"bounds", "cover", "machine", "margins", "results", "problem", "checks", "load"},
}


def test_the_subpackages_are_layers():
    g = graph()
    assert {n.split(".")[0] for n in g if "." in n} == set(LAYERS)  # every subpackage has its rule
    for name, imported in g.items():
        layer = name.split(".")[0]
        if layer not in LAYERS or name == layer:
            continue
        wrong = {m for m in imported if m.split(".")[0] not in LAYERS[layer] | {layer}}
        assert not wrong, f"certifier.{name} imports {sorted(wrong)}, above its layer"


def test_imports_are_resolved_to_modules(tmp_path):
    """The reader itself: the forms of import the code uses name the module they load."""
    src = tmp_path / "x.py"
    src.write_text(
        "from certifier.cover import refine as R\nfrom certifier import margins\nimport certifier.bounds.rows\n"
        "def f():\n    from certifier.run.engine import run\n    from certifier.bounds.affine import Form\n"
    )
    names = set(modules())
    assert imports_of(src, names) == {"cover.refine", "margins", "bounds.rows", "run.engine", "bounds.affine"}


def test_a_cycle_is_found():
    """The finder itself: the circle engine -> backends -> checks -> refine -> engine that issue 19 names."""
    graph = {"engine": {"backends"}, "backends": {"checks"}, "checks": {"refine"}, "refine": {"engine", "rows"}}
    found = cycle(graph)
    assert found is not None and found[0] == found[-1] and set(found) == {"engine", "backends", "checks", "refine"}
    graph["refine"] = {"rows"}
    assert cycle(graph) is None

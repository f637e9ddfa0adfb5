"""The house's layers, read from the source: no import cycle between the
top-level packages or between files, and no import against the layering.

    shipbase        imports nothing of ours (types, config schema, rules, clock, errors)
    drivers         shipbase only (wire formats, links, buses)
    autopilot       drivers, shipbase (never the plant emulator, never the app layer)
    plant_emulator  drivers, shipbase (never the autopilot, never the app layer)
    shiphil         the application layer: any of the above

Every import counts, including those inside functions (a lazy import is
still a dependency).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("shipbase", "drivers", "autopilot", "plant_emulator", "shiphil")
ALLOWED = {
    "shipbase": set(),
    "drivers": {"shipbase"},
    "autopilot": {"drivers", "shipbase"},
    "plant_emulator": {"drivers", "shipbase"},
    "shiphil": {"shipbase", "drivers", "autopilot", "plant_emulator"},
}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


@cache
def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (``from a import b`` counts as
    ``a.b`` when that is a module, else ``a``)."""
    mods = _modules()
    edges: dict[str, set[str]] = defaultdict(set)
    for name, f in mods.items():
        pkg_parts = name.split(".") if f.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(pkg_parts[: len(pkg_parts) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    edges[name].add(t)
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (its nodes, the first repeated at the end), or None."""
    WHITE, GREY, BLACK = 0, 1, 2
    colour: dict[str, int] = defaultdict(int)
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        colour[n] = GREY
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if colour[m] == GREY:
                return stack[stack.index(m):] + [m]
            if colour[m] == WHITE and (c := visit(m)) is not None:
                return c
        stack.pop()
        colour[n] = BLACK
        return None

    for n in sorted(edges):
        if colour[n] == WHITE and (c := visit(n)) is not None:
            return c
    return None


def package_edges(edges) -> dict[str, set[str]]:
    out: dict[str, set[str]] = defaultdict(set)
    for a, bs in edges.items():
        for b in bs:
            pa, pb = a.split(".")[0], b.split(".")[0]
            if pa != pb:
                out[pa].add(pb)
    return out


def test_the_graph_sees_the_imports_it_must():
    edges = import_graph()
    assert len(_modules()) > 50
    assert "autopilot.controllers" in edges["autopilot.core"]
    assert "shipbase.config" in edges["shiphil.autopilot_app"]
    assert "autopilot.laws" in edges["autopilot.guidance"]  # a module-level import
    assert "shipbase.navtuning" in edges["shipbase.config"]  # a lazy import inside a function


def test_no_cycle_between_files():
    assert find_cycle(import_graph()) is None


def test_no_cycle_between_packages():
    assert find_cycle(package_edges(import_graph())) is None


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_import_against_the_layers(pkg):
    edges = import_graph()
    bad = sorted(f"{a} -> {b}" for a, bs in edges.items() if a.split(".")[0] == pkg for b in bs
                 if b.split(".")[0] != pkg and b.split(".")[0] not in ALLOWED[pkg])
    assert bad == [], f"{pkg} may import only {sorted(ALLOWED[pkg])}"


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"x": {"x2"}, "x2": {"x"}}) == ["x", "x2", "x"]

"""The layers of the project only point down, and the core has no import circle.

The contract (docs/architecture.md)::

    formation  <  protocol, transport  <  agents, coordinator, recording, experiments, deploy, ros2  <  bench

A module may import its own package and any package of a lower layer; never one of its own layer
(two shells talk over Zenoh or through entry points, not by importing each other) and never one
above. Every import statement counts: at module level, inside a function and under
``TYPE_CHECKING`` (a type-only import is still a dependency a reader has to follow). Inside
``formation/`` the module graph has no circle, so the core reads bottom-up in one pass.

The check reads the source (:mod:`ast`), so it sees what a run might not execute; the tests at
the bottom check that it fails when an arrow climbs or a circle appears.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import ROOT

LAYERS: tuple[tuple[str, ...], ...] = (
    ("formation",),
    ("protocol", "transport"),
    ("agents", "coordinator", "recording", "experiments", "deploy", "ros2"),
    ("bench",),
)
RANK = {package: rank for rank, packages in enumerate(LAYERS) for package in packages}


def module_name(root: Path, path: Path) -> str:
    """``formation.model`` for ``root/formation/model.py`` (a package is its ``__init__``)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(root: Path, path: Path) -> Iterator[str]:
    """Every module ``path`` imports (``from a.b import c`` yields ``a.b`` and ``a.b.c``)."""
    name = module_name(root, path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def climbing(root: Path) -> list[str]:
    """``"a.x -> b.y"`` for every import from a package into one of the same or a higher layer."""
    bad = []
    for package in RANK:
        for path in sorted((root / package).rglob("*.py")):
            src = module_name(root, path)
            for target in imports(root, path):
                dst = target.split(".")[0]
                if dst in RANK and dst != package and RANK[dst] >= RANK[package]:
                    bad.append(f"{src} -> {target}")
    return sorted(set(bad))


def core_graph(root: Path) -> dict[str, set[str]]:
    """The module graph of ``formation/``: module -> the core modules it imports."""
    paths = {module_name(root, p): p for p in (root / "formation").rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        graph[name] = {t for t in imports(root, path) if t in paths and t != name
                       and not name.startswith(t + ".")}  # (a module's own package __init__ is not an edge)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_climbs_or_crosses_a_layer() -> None:
    assert climbing(ROOT) == []


def test_the_core_has_no_import_circle() -> None:
    assert circles(core_graph(ROOT)) == []


def test_every_project_package_has_a_layer() -> None:
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")} | {"bench"}
    assert packages - {"tests"} <= set(RANK), sorted(packages - set(RANK) - {"tests"})


# --------------------------------------------------------------------------- the check can fail


def tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for package in RANK:
        (tmp_path / package).mkdir(exist_ok=True)
    return tmp_path


@pytest.mark.parametrize(("files", "expected"), [
    ({"formation/model.py": "def f():\n    from agents.process import main\n"},
     ["formation.model -> agents.process", "formation.model -> agents.process.main"]),
    ({"protocol/agent.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import transport.keys\n"},
     ["protocol.agent -> transport.keys"]),
    ({"coordinator/launcher.py": "from recording import viewer\n"},
     ["coordinator.launcher -> recording", "coordinator.launcher -> recording.viewer"]),
    ({"agents/process.py": "from formation.model import compile_model\nfrom protocol import codec\n"}, []),
], ids=["climbs-from-a-function", "crosses-under-type-checking", "crosses-the-shells", "points-down"])
def test_the_layer_check_sees_what_climbs(tmp_path: Path, files: dict[str, str], expected: list[str]) -> None:
    assert climbing(tree(tmp_path, files)) == expected


def test_the_circle_check_sees_a_circle_through_a_relative_import(tmp_path: Path) -> None:
    root = tree(tmp_path, {"formation/__init__.py": "", "formation/spec.py": "from .law import Law\n",
                           "formation/law.py": "def f():\n    from formation.model import M\n",
                           "formation/model.py": "from formation import spec\n"})
    assert circles(core_graph(root)) == [["formation.law", "formation.model", "formation.spec"]]
    (root / "formation/spec.py").write_text("")
    assert circles(core_graph(root)) == []


def bench_violations(root: Path) -> list[str]:
    """What keeps a benchmark from running against the installed project like any user's script:
    an import of the test suite, or a change of ``sys.path``."""
    bad = []
    for path in sorted((root / "bench").glob("*.py")):
        name = path.name
        for target in imports(root, path):
            if target.split(".")[0] == "tests":
                bad.append(f"{name} imports {target}")
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", "") == "sys":
                bad.append(f"{name} uses sys.path (line {node.lineno})")
    return sorted(set(bad))


def test_benchmarks_import_the_installed_project_only() -> None:
    assert bench_violations(ROOT) == []


def test_the_bench_check_sees_a_path_insert_and_a_test_import(tmp_path: Path) -> None:
    root = tree(tmp_path, {"bench/b.py": "import sys\nsys.path.insert(0, '.')\nfrom tests.conftest import ROOT\n"})
    assert bench_violations(root) == ["b.py imports tests.conftest", "b.py imports tests.conftest.ROOT",
                                      "b.py uses sys.path (line 2)"]

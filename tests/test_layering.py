"""The floor plan of docs/architecture.md holds: every import (module level or inside a function)
points down, and no two modules import each other through any chain."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("station", "drivers", "procedures", "sim_backend")


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The project module an imported dotted name lives in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names = [base] + [f"{base}.{alias.name}" for alias in node.names]
        for name in names:
            target = _owner(name) if name.split(".")[0] in PACKAGES else None
            if target and target != module and not target.startswith(module + "."):
                found.add(target)
    return found


GRAPH = {module: _imports(module) for module in MODULES}
LEAVES = {module for module, targets in GRAPH.items() if not targets}
SCRIPT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]["station"]
APP = SCRIPT.split(":")[0].rpartition(".")[0]


def _under(module: str, *prefixes: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_console_script_lives_in_the_application_package():
    assert APP == "station.app"


def test_no_import_loops():
    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            current = todo.pop()
            for target in GRAPH[current]:
                if target == goal:
                    return True
                if target not in seen:
                    seen.add(target)
                    todo.append(target)
        return False

    loops = [(a, b) for a in GRAPH for b in GRAPH[a] if reaches(b, a)]
    assert loops == []


@pytest.mark.parametrize(
    "importer, forbidden",
    [
        ("station.analysis", ("station.app", "station.report", "procedures", "drivers")),
        ("drivers", ("station.app", "sim_backend", "procedures", "station.analysis")),
        ("sim_backend", ("station.app", "procedures", "station.analysis", "drivers")),
        ("procedures", ("station.app", "drivers", "sim_backend")),
        ("station.report", ("station.app", "procedures", "drivers", "sim_backend")),
    ],
)
def test_imports_point_down(importer, forbidden):
    wrong = [
        f"{module} -> {target}"
        for module, targets in GRAPH.items()
        if _under(module, importer)
        for target in targets
        if target not in LEAVES and _under(target, *forbidden)
    ]
    assert wrong == []


def test_the_core_imports_no_upper_floor():
    wrong = [
        f"{module} -> {target}"
        for module, targets in GRAPH.items()
        if _under(module, "station") and not _under(module, APP, "station.__main__")
        for target in targets
        if target not in LEAVES and _under(target, APP, "procedures", "drivers", "sim_backend")
    ]
    assert wrong == []


def test_analysis_imports_only_analysis_and_leaves():
    wrong = [
        f"{module} -> {target}"
        for module, targets in GRAPH.items()
        if _under(module, "station.analysis")
        for target in targets
        if target not in LEAVES and not _under(target, "station.analysis")
    ]
    assert wrong == []

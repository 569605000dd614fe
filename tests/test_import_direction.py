"""Imports run one way: ``tools`` -> ``models`` -> ``livemap``, and the daemons use only ``livemap``.

Every ``import`` and ``from ... import`` of every module is read with ``ast``, those inside functions too (a
lazy import is still a dependency), so a wrong import fails here before anyone runs the code path.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# package -> the project packages it may import
ALLOWED = {
    "livemap": set(),  # the core: both daemons and everything else build on it
    "models": {"livemap"},  # torch models and training; never imported by the vehicle or the edge
    "vehicle_agent": {"livemap"},
    "edge_server": {"livemap"},
    "tools": {"livemap", "models", "vehicle_agent", "edge_server"},  # the command line and orchestration
}


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project's packages."""
    found = {}
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def imported_names(source: str, top_level_only: bool = False) -> list[tuple[int, str]]:
    """(line, dotted name) of each absolute import in ``source``; ``from a import b`` gives ``a`` and ``a.b``.
    Relative imports are left out: they cannot leave their own package."""
    tree = ast.parse(source)
    nodes = tree.body if top_level_only else ast.walk(tree)
    names = []
    for node in nodes:
        if isinstance(node, ast.Import):
            names += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.append((node.lineno, node.module))
            names += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return names


def wrong_imports(module: str, source: str) -> list[str]:
    """The imports of ``module`` that break ``ALLOWED``."""
    package = module.split(".")[0]
    bad = []
    for line, name in imported_names(source):
        target = name.split(".")[0]
        if target in ALLOWED and target != package and target not in ALLOWED[package]:
            bad.append(f"{module}:{line} imports {name} ({package} may import {sorted(ALLOWED[package]) or 'none'})")
    return bad


def test_the_check_finds_a_wrong_import():
    assert wrong_imports("livemap.sources", "import numpy\nfrom livemap.trace import Frame\n") == []
    assert wrong_imports("livemap.x", "def f():\n    from tools.export import CROPS_CSV\n") == [
        "livemap.x:2 imports tools.export (livemap may import none)",
        "livemap.x:2 imports tools.export.CROPS_CSV (livemap may import none)"]
    assert wrong_imports("models.reid", "import tools.export as e\n") == [
        "models.reid:1 imports tools.export (models may import ['livemap'])"]
    assert wrong_imports("vehicle_agent.daemon", "from models import vae\n")
    assert wrong_imports("tools.cli", "from models.info import model_info\nimport edge_server\n") == []


def test_every_module_imports_one_way():
    bad = [line for module, path in module_files().items()
           for line in wrong_imports(module, path.read_text(encoding="utf-8"))]
    assert not bad, "\n".join(bad)


def test_no_module_level_import_cycles():
    """Modules that import each other at load time work only in some import orders."""
    files = module_files()

    def project_module(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph = {module: {m for _, name in imported_names(path.read_text(encoding="utf-8"), True)
                      if (m := project_module(name)) not in (None, module)}
             for module, path in files.items()}
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(module: str) -> None:
        state[module] = "open"
        stack.append(module)
        for target in sorted(graph[module]):
            if state.get(target) == "open":
                pytest.fail("import cycle: " + " -> ".join([*stack[stack.index(target):], target]))
            if target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module)
    assert len(state) == len(files) and {"livemap.sources", "models.reid", "tools.cli"} <= set(state)

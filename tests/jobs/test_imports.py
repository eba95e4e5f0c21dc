"""The jobs package's modules import one another without a cycle.

Read from the sources (every ``import``, also those inside functions), so a cycle
hidden behind a deferred import counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import svdag_service.jobs

PACKAGE = "svdag_service.jobs"
SOURCES = Path(svdag_service.jobs.__file__).parent


def _imports(path: Path) -> set[str]:
    """The jobs modules (short names) that the module at ``path`` imports."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module if node.level == 0 else f"{PACKAGE}.{node.module}"
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        for name in names:
            if name.startswith(PACKAGE + "."):
                found.add(name.removeprefix(PACKAGE + ".").split(".")[0])
    return found


def _graph() -> dict[str, set[str]]:
    modules = {p.stem: p for p in SOURCES.glob("*.py") if p.stem != "__init__"}
    return {name: _imports(path) & set(modules) for name, path in modules.items()}


def test_no_import_cycle() -> None:
    graph = _graph()
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, f"import cycle: {' -> '.join((*path, name))}"
        if name in done:
            return
        for dep in sorted(graph[name]):
            visit(dep, (*path, name))
        done.add(name)

    for name in sorted(graph):
        visit(name, ())


def test_layers() -> None:
    graph = _graph()
    assert graph["models"] == set()
    assert graph["state"] == {"models"}
    for backend in ("sqlite_state", "redis_state"):
        assert graph[backend] <= {"models", "state"}, backend
    assert graph["huey_queue"] <= {"models", "state"}
    assert graph["factory"] == {"state", "sqlite_state", "redis_state"}

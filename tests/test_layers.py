"""The import-layer contract: which package may import which, no cycles, and why each lazy import.

Read from the source with ``ast`` (nothing is imported), so a violation is reported as the
module, the line and the import, not as an ImportError somewhere else. The layers, lowest first
(a module may import its own layer and the layers below; CONTRIBUTING.md has the picture):

0. ``worker`` (the package), ``worker.issues`` (the code catalogue), ``worker.files``,
   ``worker.resources`` (the shipped data)
1. ``worker.core`` -- pure numpy
2. ``worker.config``, ``worker.logs``, ``worker.contracts``
3. ``worker.profiles``, ``worker.exchange``, ``worker.usd``
4. ``worker.pipeline``
5. ``worker.jobs``
6. ``worker.queue``
7. ``worker.api``
8. ``worker.cli``, ``worker.__main__``
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "worker"

LAYERS: dict[str, int] = {
    "worker": 0, "worker.issues": 0, "worker.files": 0, "worker.resources": 0,
    "worker.core": 1,
    "worker.config": 2, "worker.logs": 2, "worker.contracts": 2,
    "worker.profiles": 3, "worker.exchange": 3, "worker.usd": 3,
    "worker.pipeline": 4,
    "worker.jobs": 5,
    "worker.queue": 6,
    "worker.api": 7,
    "worker.cli": 8, "worker.__main__": 8,
}

# Third-party packages a layer must never import (at module level or in a function).
FORBIDDEN_THIRD_PARTY: dict[str, tuple[str, ...]] = {
    "worker.core": ("pxr", "pydantic", "celery", "kombu", "fastapi", "starlette", "redis", "PIL",
                    "ufbx", "typer", "rich"),
    "worker.contracts": ("pxr", "celery", "fastapi", "redis"),
    "worker.exchange": ("celery", "fastapi", "redis"),
    "worker.usd": ("celery", "fastapi", "redis"),
    "worker.pipeline": ("celery", "fastapi", "redis"),
    "worker.jobs": ("celery", "kombu", "fastapi", "starlette"),
}


@dataclass(frozen=True)
class Import:
    importer: str
    target: str
    line: int
    in_function: bool
    commented: bool


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _layer_key(module: str) -> str:
    """The longest ``LAYERS`` key that is ``module`` or a package holding it."""
    best = ""
    for key in LAYERS:
        # The package itself is layer 0 only by its own name: a new subpackage must be listed.
        inside = module.startswith(key + ".") and key != "worker"
        if (module == key or inside) and len(key) > len(best):
            best = key
    return best


def _imports(module: str, path: Path) -> Iterator[Import]:
    source = path.read_text(encoding="utf-8")
    lines = source.splitlines()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]

    def commented(node: ast.stmt) -> bool:
        """A comment on the import's line, or above the run of import lines it belongs to."""
        if "#" in lines[node.lineno - 1]:
            return True
        row = node.lineno - 2
        while row >= 0 and (not lines[row].strip()
                            or lines[row].strip().startswith(("from ", "import "))):
            row -= 1
        return row >= 0 and lines[row].strip().startswith("#")

    def walk(node: ast.AST, in_function: bool) -> Iterator[Import]:
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                for alias in child.names:
                    yield Import(module, alias.name, child.lineno, inside, commented(child))
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*anchor, *([child.module] if child.module else [])])
                yield Import(module, base, child.lineno, inside, commented(child))
                for alias in child.names:
                    if f"{base}.{alias.name}" in MODULES:
                        yield Import(module, f"{base}.{alias.name}", child.lineno, inside,
                                     commented(child))
            else:
                yield from walk(child, inside)

    yield from walk(ast.parse(source), False)


ALL_IMPORTS = [imp for name, path in MODULES.items() for imp in _imports(name, path)]
INTERNAL = [imp for imp in ALL_IMPORTS if imp.target in MODULES and imp.target != imp.importer]


def _where(imp: Import) -> str:
    return f"{MODULES[imp.importer].relative_to(ROOT.parent)}:{imp.line} imports {imp.target}"


def test_every_module_has_a_layer() -> None:
    missing = [name for name in MODULES if not _layer_key(name)]
    assert not missing, f"modules outside every layer (add them to LAYERS): {missing}"


def test_no_module_imports_a_higher_layer() -> None:
    upward = [_where(imp) for imp in INTERNAL
              if LAYERS[_layer_key(imp.target)] > LAYERS[_layer_key(imp.importer)]]
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


@pytest.mark.parametrize("layer", sorted(FORBIDDEN_THIRD_PARTY))
def test_layers_keep_out_of_the_frameworks_they_must_not_know(layer: str) -> None:
    banned = FORBIDDEN_THIRD_PARTY[layer]
    found = [_where(imp) for imp in ALL_IMPORTS
             if _layer_key(imp.importer) == layer and imp.target.split(".")[0] in banned]
    assert not found, f"{layer} must not import {', '.join(banned)}:\n" + "\n".join(found)


def test_no_import_cycles_counting_function_level_imports() -> None:
    graph: dict[str, set[str]] = {name: set() for name in MODULES}
    for imp in INTERNAL:
        # A package importing its own submodule (``from worker.core import rig`` in
        # worker/core/__init__.py) is how a package exposes it, not a dependency of the
        # submodule on its package; the reverse edge is what a cycle would need.
        graph[imp.importer].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = 0

    def visit(node: str) -> None:  # Tarjan's strongly connected components
        nonlocal counter
        index[node] = low[node] = counter
        counter += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in graph[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for name in graph:
        if name not in index:
            visit(name)
    detail = [f"{cycle}: " + "; ".join(_where(imp) for imp in INTERNAL
                                       if imp.importer in cycle and imp.target in cycle)
              for cycle in cycles]
    assert not cycles, "import cycles:\n" + "\n".join(detail)


def test_function_level_imports_of_capfit_modules_say_why() -> None:
    silent = [_where(imp) for imp in INTERNAL if imp.in_function and not imp.commented]
    assert not silent, ("a function-level import of a capfit module needs a comment saying why "
                        "it is deferred (import cost, an optional dependency):\n"
                        + "\n".join(silent))

"""The package's layering (docs/architecture.md): imports go down the layers, never up, never in a
circle, and no module uses another's private names."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS = (  # lowest first; a module may import its own layer's modules and those below
    ("tpp", "tpp.types", "tpp.config", "tpp.geometry", "tpp.io", "tpp.maps"),
    ("tpp.dynamics", "tpp.data"),
    ("tpp.prediction", "tpp.sampler"),
    ("tpp.planner", "tpp.sim", "tpp.metrics"),
    ("tpp.integrations", "tpp.viz"),
    ("tpp.learning",),
    ("tpp.registry",),
    ("tpp.eval", "tpp.bench"),
    ("tpp.cli", "tpp.commands_learning"),
)


def module_name(path: Path) -> str:
    name = ".".join(path.relative_to(SRC).with_suffix("").parts)
    return name.removesuffix(".__init__")


MODULES = {module_name(path): path for path in sorted((SRC / "tpp").rglob("*.py"))}


def layer_of(module: str) -> int:
    """The index in `LAYERS` of the longest prefix naming `module`'s package or module."""
    best, rank = "", -1
    for index, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, rank = name, index
    return rank


LAZY_PACKAGES = ("tpp.learning", "tpp.integrations")
"""Imported inside functions from outside them: they need optional extras (torch, commonroad,
highway-env). Every other import of a `tpp` module is at the top of its file."""


def function_imports_of(module: str) -> list[str]:
    """The `tpp` modules `module` imports inside a function."""
    tree = ast.parse(MODULES[module].read_text())
    found = []
    for function in ast.walk(tree):
        if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(function):
                if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tpp"):
                    found.append(node.module)
                elif isinstance(node, ast.Import):
                    found += [alias.name for alias in node.names if alias.name.startswith("tpp")]
    return found


def imports_of(module: str) -> list[tuple[str, str]]:
    """`(imported module, imported name or "")` for every import of a `tpp` module in `module`."""
    found = []
    for node in ast.walk(ast.parse(MODULES[module].read_text())):
        if isinstance(node, ast.Import):
            found += [(alias.name, "") for alias in node.names if alias.name.startswith("tpp")]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("tpp"):
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                found.append((child, "") if child in MODULES else (node.module, alias.name))
    return found


def import_graph() -> dict[str, set[str]]:
    return {
        module: {target for target, _ in imports_of(module) if target != module}
        for module in MODULES
    }


def test_every_module_has_a_layer() -> None:
    assert [module for module in MODULES if layer_of(module) < 0] == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module: str) -> None:
    upward = [
        target
        for target, _ in imports_of(module)
        if target in MODULES and layer_of(target) > layer_of(module)
    ]
    assert upward == [], f"{module} (layer {layer_of(module)}) imports from a higher layer"


def find_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles a depth-first walk of `graph` meets, each as a path back to its start."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    circles: list[list[str]] = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph.get(module, ())):
            if state.get(target) == 1:
                circles.append([*path[path.index(target) :], target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    return circles


def test_no_import_circle() -> None:
    assert find_circles(import_graph()) == []


def test_find_circles_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c", "d"}, "c": {"a"}, "d": set()}
    assert find_circles(graph) == [["a", "b", "c", "a"]]
    assert find_circles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_are_at_the_top_but_for_optional_extras(module: str) -> None:
    lazy = [
        target
        for target in function_imports_of(module)
        if not any(
            target.startswith(package) and not module.startswith(package)
            for package in LAZY_PACKAGES
        )
    ]
    assert lazy == [], f"{module} imports these inside a function"


def test_no_private_name_crosses_a_module() -> None:
    crossing = [
        (module, target, name)
        for module in MODULES
        for target, name in imports_of(module)
        if name.startswith("_") and name != "__version__"
    ]
    assert crossing == []

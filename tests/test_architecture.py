"""The layout's rules, checked on the source: layers import downwards only, and no import cycles.

ARCHITECTURE.md explains the layers; this test is what keeps it true. Imports inside functions and under
TYPE_CHECKING count too: a lazy import is still a dependency. A module's length is not checked: it is a
guideline in ARCHITECTURE.md, and a concept stays in one module rather than being split to fit a number.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"karnet_data": "karnet_data", "karnet_models": "karnet_models", "karnet_cli": "cli"}

# Lower layers first. A module may import its own layer or a lower one, never a higher one.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("karnet_data", "karnet_data.errors", "karnet_data.records", "karnet_data.config"),
    ("karnet_data.format",),
    ("karnet_data.stages",),
    ("karnet_data.sources",),
    ("karnet_data.lineage",),
    ("karnet_data.export",),
    ("karnet_data.build",),
    ("karnet_models",),
    ("karnet_models.training",),
    ("karnet_models.evaluate",),
    # The experiment layer, above everything in both libraries: recipes, the closed loop, the tables.
    ("karnet_models.experiment",),
    ("karnet_cli",),
)
# The model library reads datasets; it never runs ingest. Its experiment layer chains the two (builds a
# recipe's dataset, drives highway-env) and is the one part of it that may.
FORBIDDEN = {"karnet_models": ("karnet_data.sources", "karnet_data.build", "karnet_data.export")}
EXEMPT = {"karnet_models": "karnet_models.experiment"}


def _modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for name, folder in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([name, *parts])] = path
    return found


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an import name refers to (a module, or the package that holds the name)."""
    name = name.replace("cli.", "karnet_cli.", 1) if name.startswith("cli.") else name
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str, path: Path) -> Iterator[str]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text("utf-8"))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            # `from pkg import mod` depends on the module when it is one, else on pkg.
            targets = [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            resolved = _resolve(target)
            if resolved is not None and resolved != module:
                yield resolved


GRAPH = {module: sorted(set(_imports(module, path))) for module, path in MODULES.items()}


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _layer(module: str) -> int:
    best, index = -1, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if _within(module, prefix) and len(prefix) > best:
                best, index = len(prefix), i
    return index


def test_every_module_has_a_layer() -> None:
    assert [m for m in MODULES if _layer(m) < 0] == []


def test_no_module_imports_a_higher_layer() -> None:
    upward = [
        f"{module} (layer {_layer(module)}) imports {target} (layer {_layer(target)})"
        for module, targets in GRAPH.items()
        for target in targets
        if _layer(target) > _layer(module)
    ]
    assert upward == []


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_the_model_library_never_imports_ingest(package: str) -> None:
    bad = [
        f"{module} imports {target}"
        for module, targets in GRAPH.items()
        if _within(module, package) and not _within(module, EXEMPT[package])
        for target in targets
        if any(_within(target, forbidden) for forbidden in FORBIDDEN[package])
    ]
    assert bad == []


def _cycle_from(start: str) -> list[str] | None:
    stack: list[tuple[str, list[str]]] = [(start, [start])]
    seen: set[str] = set()
    while stack:
        node, path = stack.pop()
        for target in GRAPH[node]:
            if target == start:
                return [*path, start]
            if target not in seen:
                seen.add(target)
                stack.append((target, [*path, target]))
    return None


def test_no_two_modules_import_each_other_directly_or_in_a_loop() -> None:
    cycles = {" -> ".join(c) for m in GRAPH if (c := _cycle_from(m)) is not None}
    assert sorted(cycles) == []


def test_the_checker_sees_imports_inside_functions_and_relative_ones() -> None:
    # A guard for the guard: cli/app.py imports its command modules relatively, cli/reproduce.py the
    # experiment layer inside its command function.
    assert any(t.startswith("karnet_cli.") for t in GRAPH["karnet_cli.app"])
    assert "karnet_models.experiment.recipes" in GRAPH["karnet_cli.reproduce"]


def test_the_experiment_layer_is_where_the_model_library_meets_ingest() -> None:
    # A guard for the exemption: the experiment layer does import ingest, so the rule above has teeth.
    assert "karnet_data.build.pipeline" in GRAPH["karnet_models.experiment.recipes"]
    assert "karnet_data.sources.highway.rollout" in GRAPH["karnet_models.experiment.closed_loop.environment"]

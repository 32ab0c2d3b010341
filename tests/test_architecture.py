"""The layering of docs/architecture.md, checked: no import cycles among the package's modules,
and public modules that stay light (each imported in a fresh interpreter)."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Where each top-level package of the distribution lives (pyproject's package-dir).
PACKAGE_DIRS = {"dynamicverse": "dynamicverse", "dynamicverse.builders": "builders", "dynamicverse.loaders": "loaders", "dynamicverse.schemas": "schemas"}


def package_modules() -> dict[str, Path]:
    """Module name -> file, for every module of the distribution."""
    modules = {}
    for package, folder in PACKAGE_DIRS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join([package, *parts])] = path
    return modules


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.Module):
    """Every import statement of a module, those inside functions (lazy imports) included, but
    not those under ``if TYPE_CHECKING:``: a lazy import saves start-up time, it does not make
    an upward dependency acceptable."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
        else:
            stack.extend(ast.iter_child_nodes(node))


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports (edges of the import graph)."""
    modules = package_modules()
    graph = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        edges = set()
        for node in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_package else name.split(".")[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
            edges.update(t for t in targets if t in modules and t != name)
        graph[name] = edges
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm)."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_the_import_graph_has_no_cycles():
    cycles = import_cycles(import_graph())
    assert not cycles, "import cycles among the package's modules:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


#: The pipeline's modules above the stage contract (pipeline/artefacts.py): a stage loads none of them.
PIPELINE = [f"dynamicverse.pipeline.{m}" for m in ("assemble", "building", "cache", "config", "executors", "graph", "parts", "stages")]
#: Public module -> what importing it must not load (a module name, or a prefix ending in ".").
LIGHT_IMPORTS = {
    "dynamicverse": ["torch", "pyarrow", "cv2", "webdataset", "dynamicverse.io", "dynamicverse.pipeline"],
    "dynamicverse.errors": ["numpy"],
    "dynamicverse.schemas": ["torch", "cv2", "dynamicverse.io", "dynamicverse.pipeline"],
    "dynamicverse.geometry.numpy_api": ["torch"],
    "dynamicverse.cli": ["torch", "cv2", "pyarrow"],
    "dynamicverse.pipeline": ["torch", "cv2", "dynamicverse.pipeline."],
    "dynamicverse.pipeline.artefacts": ["torch", "cv2", "dynamicverse.io", "dynamicverse.builders", *PIPELINE],
    "dynamicverse.boxes": ["cv2", "dynamicverse.io", "dynamicverse.captions", "dynamicverse.objects", "dynamicverse.filtering", *PIPELINE],
    "dynamicverse.captions": ["cv2", "dynamicverse.io", "dynamicverse.boxes", "dynamicverse.objects", "dynamicverse.filtering", *PIPELINE],
    "dynamicverse.objects": ["dynamicverse.io", "dynamicverse.boxes", "dynamicverse.captions", "dynamicverse.filtering", *PIPELINE],
    "dynamicverse.filtering": ["dynamicverse.io.writer", "dynamicverse.boxes", "dynamicverse.captions", "dynamicverse.objects", *PIPELINE],
    "dynamicverse.io.review": ["torch", "cv2", "dynamicverse.review", "dynamicverse.viz"],
    "dynamicverse.io.reader": ["torch", "dynamicverse.review", "dynamicverse.viz", "dynamicverse.pipeline"],
    "dynamicverse.io.writer": ["torch", "dynamicverse.review", "dynamicverse.viz", "dynamicverse.pipeline"],
    "dynamicverse.loaders": ["dynamicverse.pipeline", "dynamicverse.review", "dynamicverse.viz"],
    "dynamicverse.builders": ["torch", "dynamicverse.pipeline", "dynamicverse.io.writer"],
}


def modules_loaded_by(module: str) -> set[str]:
    """``sys.modules`` of a fresh interpreter after ``import module``."""
    code = f"import json, sys; import {module}; print(json.dumps(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(json.loads(out.stdout.splitlines()[-1]))


@pytest.mark.parametrize("module", sorted(LIGHT_IMPORTS))
def test_a_public_module_imports_only_its_layers(module):
    loaded = modules_loaded_by(module)
    forbidden = LIGHT_IMPORTS[module]
    pulled = {m for m in loaded if any(m == f or (f.endswith(".") and m.startswith(f)) or m.startswith(f + ".") for f in forbidden)}
    pulled = sorted(m for m in pulled if m.rpartition(".")[0] not in pulled)  # cv2, not cv2.data too
    assert not pulled, f"import {module} loads {pulled}, which it must not (see docs/architecture.md)"


def test_the_import_probe_sees_what_a_module_loads():
    loaded = modules_loaded_by("dynamicverse.pipeline.graph")  # the graph is above every stage
    assert {"dynamicverse.boxes.stage", "dynamicverse.captions.stage", "dynamicverse.pipeline.artefacts"} <= loaded

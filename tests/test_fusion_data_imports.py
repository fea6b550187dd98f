"""The import graph of fusion_data, read from the source with ast: no cycles, and the leaves stay leaves.

Imports inside functions count as much as those at the top of a module: a
deferred import hides a cycle from the interpreter until the function runs,
it does not remove it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "fusion_data"

#: Modules every other module may import: they import nothing of the project but these.
LEAVES = {"fusion_data.errors", "fusion_data.subsets", "fusion_data.files", "fusion_data.camera_models"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py")) if "__pycache__" not in p.parts}


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The fusion_data modules ``name`` imports anywhere in its source (``from pkg import mod`` included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known)
    return {m for m in out if m in known and m != name}


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: imported(name, path, set(mods)) for name, path in mods.items()}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as a list of modules (first == last), or None."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(edges[node]):
            if state.get(nxt) == "open":
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        state[node] = "done"
        stack.pop()
        return None

    for start in sorted(edges):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_the_graph_sees_every_kind_of_import() -> None:
    edges = graph()
    assert len(edges) > 40 and "fusion_data.ingest.recording" in edges
    assert "fusion_data.camera_models" in edges["fusion_data.rig"]  # from fusion_data.camera_models import ...
    assert "fusion_data.synth.kernels" in edges["fusion_data.synth.scene"]  # from fusion_data.synth import kernels
    assert "fusion_data.preprocess.camera" in edges["fusion_data.ingest.decode"]  # inside a function


def test_find_cycle_finds_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_fusion_data_has_no_import_cycle() -> None:
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize("leaf", sorted(LEAVES))
def test_leaves_import_only_leaves(leaf: str) -> None:
    edges = graph()
    assert leaf in edges
    assert edges[leaf] <= LEAVES, f"{leaf} imports {sorted(edges[leaf] - LEAVES)}"


def test_the_rig_does_not_import_the_preprocessing() -> None:
    """A rig config loads without the projection code (numba, OpenCV) behind it."""
    assert not {m for m in graph()["fusion_data.rig"] if m.startswith("fusion_data.preprocess")}

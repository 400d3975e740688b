"""The layers of the house: nothing imports upward, and no module graph has a cycle.

From the bottom: slapjax's core (geometry, regions, clip, model, optim, files,
config loading, ...) -> slapjax's services (training, the input pipeline, the
run, evaluators, export, obstacles, navigation, the simulated world) ->
data_pipeline -> experiments and their orchestration. Every import counts,
function-local ones too, since those are where cycles hide. Experiments and
the commands that orchestrate them are found by name through importlib.
"""

from __future__ import annotations

import ast
import dataclasses
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("slapjax", "data_pipeline", "experiments")

CORE = 0
SERVICES = 1
DATA_PIPELINE = 2
EXPERIMENTS = 3
LAYER_NAMES = {
    CORE: "slapjax core",
    SERVICES: "slapjax services",
    DATA_PIPELINE: "data_pipeline",
    EXPERIMENTS: "experiments",
}
# slapjax modules (first component after `slapjax.`) that form the core.
CORE_MODULES = {
    "__init__",
    "baseline",
    "cli",
    "clip",
    "config",
    "files",
    "fusion",
    "geometry",
    "model",
    "optim",
    "regions",
    "selection",
    "text_cache",
}


def layer(module: str) -> int:
    parts = module.split(".")
    if parts[0] == "slapjax":
        return CORE if len(parts) == 1 or parts[1] in CORE_MODULES else SERVICES
    return {"data_pipeline": DATA_PIPELINE, "experiments": EXPERIMENTS}[parts[0]]


@dataclasses.dataclass(frozen=True)
class Edge:
    source: str  # importing module
    target: str  # imported project module
    path: str  # file, relative to the root
    line: int


def modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every Python file of the packages."""
    out = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(name: str, known: dict) -> str | None:
    """The longest known module that `name` is or lies in."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def edges(root: pathlib.Path) -> list[Edge]:
    known = modules(root)
    out = []
    for source, path in known.items():
        is_package = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = source.split(".")
                    base = base[: len(base) - node.level + (1 if is_package else 0)]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                # `from a import b` imports a.b when b is a module, else a name of a.
                targets = [f"{prefix}.{alias.name}" for alias in node.names] or [prefix]
            for name in targets:
                target = _resolve(name, known)
                if target and target != source:
                    out.append(Edge(source, target, str(path.relative_to(root)), node.lineno))
    return out


def upward(all_edges: list[Edge]) -> list[str]:
    return [
        f"{e.path}:{e.line}: {e.source} ({LAYER_NAMES[layer(e.source)]}) imports {e.target} "
        f"({LAYER_NAMES[layer(e.target)]}), a higher layer"
        for e in all_edges
        if layer(e.target) > layer(e.source)
    ]


def cycles(all_edges: list[Edge]) -> list[str]:
    """One line per import cycle found (depth-first search), naming each import's file:line."""
    graph: dict[str, list[Edge]] = {}
    for e in all_edges:
        graph.setdefault(e.source, []).append(e)
    state, stack, found, seen = {}, [], [], set()

    def visit(node):
        state[node] = "open"
        for e in graph.get(node, []):
            if state.get(e.target) == "open":
                start = next(i for i, s in enumerate(stack) if s.source == e.target)
                loop = [*stack[start:], e]
                key = frozenset((x.source, x.target) for x in loop)
                if key not in seen:
                    seen.add(key)
                    found.append(" -> ".join(f"{x.source} ({x.path}:{x.line})" for x in loop))
            elif e.target not in state:
                stack.append(e)
                visit(e.target)
                stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return [f"import cycle: {c} -> back to the start" for c in found]


def test_no_upward_imports():
    problems = upward(edges(ROOT))
    assert not problems, "\n".join(problems)


def test_no_import_cycles():
    problems = cycles(edges(ROOT))
    assert not problems, "\n".join(problems)


def test_every_module_has_a_layer():
    for name in modules(ROOT):
        assert layer(name) in LAYER_NAMES


@pytest.fixture()
def tree_copy(tmp_path):
    for package in PACKAGES:
        shutil.copytree(
            ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    return tmp_path


def test_an_injected_upward_import_is_found_with_its_file_and_line(tree_copy):
    target = tree_copy / "slapjax" / "geometry.py"
    lines = target.read_text().splitlines()
    lines.insert(len(lines), "def _bad():\n    from data_pipeline import egoexo  # noqa\n")
    target.write_text("\n".join(lines) + "\n")
    line = len(lines) + 1
    problems = sorted(set(upward(edges(tree_copy))) - set(upward(edges(ROOT))))
    assert len(problems) == 1, problems
    assert problems[0].startswith(f"slapjax/geometry.py:{line}: slapjax.geometry (slapjax core)")
    assert "data_pipeline.egoexo (data_pipeline)" in problems[0]


def test_an_injected_cycle_is_found(tree_copy):
    # files is imported by train; make files import train back.
    target = tree_copy / "slapjax" / "files.py"
    target.write_text(target.read_text() + "\n\ndef _bad():\n    from slapjax import train\n")
    problems = cycles(edges(tree_copy))
    assert any("slapjax.files (slapjax/files.py:" in p and "slapjax.train" in p for p in problems)


def test_imports_are_resolved_to_modules_not_packages():
    targets = {e.target for e in edges(ROOT) if e.source == "data_pipeline.egoexo"}
    assert "slapjax.geometry" in targets and "slapjax" not in targets

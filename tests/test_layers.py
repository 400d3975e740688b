"""The layers of the house: nothing imports upward, no module graph has a cycle, and the
light entry points stay light.

From the bottom: slapjax's core (geometry, regions, clip, model, optim, files,
config loading, the dataset's schema, ...) -> slapjax's services (training, the input
pipeline, the run, evaluators, export, obstacles, navigation, the simulated world) ->
data_pipeline -> experiments and their orchestration. Every import counts,
function-local ones too, since those are where cycles hide, and so do the names a lazy
package loads on first use (its `_LAZY` table) and imports by a literal module name.

Experiments are found by name or path through one function, `slapjax.config.experiment_module`
(`load_experiment` calls it); a literal name given to it is an edge like an import. Below
the experiments layer no other module may name `experiments.*` in a string (an importlib
call the graph cannot follow), except the command table of `python -m slapjax`, which
dispatches the orchestration commands by name.

The import closure: a few modules are imported where JAX (or TFDS, grain, torch) would be
a waste or wrong: `prepare --jobs` workers, the stream producer, the torch service. Each is
imported in a fresh interpreter (`-X importtime`, so a failure names the chain of imports
that pulled the heavy package in) and must not load the packages `CLOSURE` forbids.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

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
    "dataset_schema",
    "files",
    "fusion",
    "geometry",
    "images",
    "lazy",
    "model",
    "optim",
    "regions",
    "regions_np",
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
            targets += _named_targets(node)
            for name in targets:
                target = _resolve(name, known)
                if target and target != source:
                    out.append(Edge(source, target, str(path.relative_to(root)), node.lineno))
    return out


# Functions that take a module or an experiment by name: a literal first argument is an edge.
FINDERS = {"import_module": "{}", "experiment_module": "experiments.{}"}
FINDERS["load_experiment"] = FINDERS["experiment_module"]


def _named_targets(node) -> list[str]:
    """Modules a node reaches by name: a lazy package's `_LAZY` table, a literal finder call."""
    if isinstance(node, ast.Assign) and isinstance(node.value, ast.Dict):
        if any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets):
            return [v.value for v in node.value.values if isinstance(v, ast.Constant)]
    if isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        value = node.args[0].value
        if name in FINDERS and isinstance(value, str) and not value.endswith(".py"):
            return [FINDERS[name].format(value)]
    return []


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


@functools.cache
def root_edges() -> tuple[Edge, ...]:
    return tuple(edges(ROOT))


def test_no_upward_imports():
    problems = upward(root_edges())
    assert not problems, "\n".join(problems)


def test_no_import_cycles():
    problems = cycles(list(root_edges()))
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
    problems = sorted(set(upward(edges(tree_copy))) - set(upward(root_edges())))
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
    targets = {e.target for e in root_edges() if e.source == "data_pipeline.egoexo"}
    assert "slapjax.geometry" in targets and "slapjax" not in targets


# --- experiments are found through one function -------------------------------------------

# Modules below the experiments layer that may name `experiments.*` in a string, and why.
EXPERIMENT_STRINGS_ALLOWED = {
    "slapjax.config": "experiment_module, the one finder",
    "slapjax.__main__": "the command table: demo, sweep and adapt are dispatched by name",
}
_EXPERIMENTS_NAME = re.compile(r"^experiments(\.|$)")


def experiment_strings(root: pathlib.Path) -> list[str]:
    """file:line of every string (or f-string's head) naming `experiments.*` where not allowed."""
    out = []
    for module, path in modules(root).items():
        if layer(module) >= EXPERIMENTS or module in EXPERIMENT_STRINGS_ALLOWED:
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        # A bare string statement is prose, not a reference; an f-string's pieces are read
        # with the f-string.
        skip = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr)}
        skip |= {id(v) for n in ast.walk(tree) if isinstance(n, ast.JoinedStr) for v in n.values}
        for node in ast.walk(tree):
            if isinstance(node, ast.JoinedStr) and node.values:
                head = node.values[0]
                text = head.value if isinstance(head, ast.Constant) else ""
            elif isinstance(node, ast.Constant) and id(node) not in skip:
                text = node.value
            else:
                continue
            if isinstance(text, str) and _EXPERIMENTS_NAME.match(text):
                out.append(
                    f"{path.relative_to(root)}:{node.lineno}: {module} names {text!r}; find "
                    "experiments with slapjax.config.experiment_module (or load_experiment)"
                )
    return out


def test_experiments_are_found_only_through_the_finder():
    problems = experiment_strings(ROOT)
    assert not problems, "\n".join(problems)


def test_an_injected_importlib_string_is_found(tree_copy):
    target = tree_copy / "slapjax" / "evaluate.py"
    text = target.read_text()
    target.write_text(text + '\n\ndef _bad(name):\n    return f"experiments.{name}"\n')
    line = len(text.splitlines()) + 4
    problems = experiment_strings(tree_copy)
    assert problems == [
        f"slapjax/evaluate.py:{line}: slapjax.evaluate names 'experiments.'; find experiments "
        "with slapjax.config.experiment_module (or load_experiment)"
    ]


def test_lazy_tables_and_literal_finder_calls_are_edges(tree_copy):
    pairs = {(e.source, e.target) for e in root_edges()}
    assert ("slapjax.online", "slapjax.online.adapter") in pairs  # its _LAZY table
    assert ("slapjax.clip", "slapjax.clip.model") in pairs
    # A core module that loads an experiment by a literal name imports upward.
    target = tree_copy / "slapjax" / "baseline.py"
    target.write_text(
        target.read_text() + "\n\ndef _bad():\n    from slapjax import config\n\n"
        '    return config.load_experiment("smoke")\n'
    )
    problems = sorted(set(upward(edges(tree_copy))) - set(upward(root_edges())))
    assert len(problems) == 1 and "imports experiments.smoke (experiments)" in problems[0]


# --- the import closure of the light entry points -----------------------------------------

_DATA_SIDE = ("jax", "flax", "grain", "tensorflow_datasets")
# module -> top-level packages importing it must not load: `prepare --jobs` workers and the
# Ego-Exo4D reader (numpy, PyAV), the stream a live adapter is fed from, the builder (TFDS
# but no grain), the torch predictor and the service (torch, no JAX), the ONNX predictor (no
# torch either) and the folder checks both predictors share (numpy and PIL).
CLOSURE = {
    "data_pipeline.prepare": _DATA_SIDE,
    "data_pipeline.egoexo": _DATA_SIDE,
    "data_pipeline.scene": _DATA_SIDE,
    "data_pipeline.stream": _DATA_SIDE,
    "data_pipeline.builder": ("jax", "flax", "grain"),
    "slapjax.export.torch_predictor": ("jax",),
    # The robot's predictor: onnxruntime and numpy, nothing of torch, transformers or JAX.
    "slapjax.export.onnx_predictor": ("jax", "torch", "transformers"),
    "slapjax.export.export_folder": ("jax", "torch", "transformers", "onnxruntime"),
    "slapjax.export.serving": ("jax",),  # the service's modules (a package: all of them)
    # The trainer's TensorBoard writer: tensorboardX without the torch it would import.
    "slapjax.summaries": ("torch",),
}

# Imports the module (a package: with every module in it) and prints what that loaded.
# `__import__`, not importlib.import_module, so that -X importtime (on stderr) nests each
# import under its importer.
_PROBE = """
import json, pkgutil, sys
__import__(sys.argv[1])
module = sys.modules[sys.argv[1]]
for info in pkgutil.walk_packages(getattr(module, "__path__", []), module.__name__ + "."):
    __import__(info.name)
print(json.dumps(sorted(sys.modules)))
"""
_IMPORT_LINE = re.compile(r"^import time:\s*\d+ \|\s*\d+ \|( *)(\S+)\s*$")


def _chain(importtime: str, package: str) -> str:
    """`a > b > package`: the first import of `package` and the imports that led to it.

    -X importtime prints each module after the modules it imported, indented one level
    deeper, so a module's importer is the next line printed one level up.
    """
    rows = []
    for line in importtime.splitlines():
        m = _IMPORT_LINE.match(line)
        if m:
            rows.append(((len(m.group(1)) - 1) // 2, m.group(2)))

    def inside(name):
        return name == package or name.startswith(package + ".")

    for i, (depth, name) in enumerate(rows):
        if inside(name):
            chain = [name]
            for d, n in rows[i + 1 :]:
                if d < depth:
                    chain.append(n)
                    depth = d
            chain.reverse()
            first = next(k for k, n in enumerate(chain) if inside(n))
            return " > ".join(chain[: first + 1])
    return f"(no import of {package} in the -X importtime tree)"


def closure_problems(root: pathlib.Path, closure: dict[str, tuple[str, ...]]) -> list[str]:
    """One line per forbidden package a module loads, imported in fresh interpreters."""
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    )
    procs = {  # all at once: the imports are independent, and most of the time is waiting
        module: subprocess.Popen(
            [sys.executable, "-X", "importtime", "-c", _PROBE, module],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for module in closure
    }
    out = []
    for module, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        if proc.returncode:
            errors = [line for line in stderr.splitlines() if not line.startswith("import time:")]
            out.append(f"import {module} failed: {' '.join(errors[-1:])}")
            continue
        loaded = json.loads(stdout)
        for package in closure[module]:
            if any(m == package or m.startswith(package + ".") for m in loaded):
                out.append(f"import {module} loads {package}: {_chain(stderr, package)}")
    return out


def test_light_modules_do_not_load_heavy_packages():
    problems = closure_problems(ROOT, CLOSURE)
    assert not problems, "\n".join(problems)


def test_a_heavy_import_added_back_is_found_with_its_chain(tree_copy):
    # The JAX half of regions back into the scene reader, which prepare imports.
    target = tree_copy / "data_pipeline" / "scene.py"
    target.write_text(target.read_text() + "\nfrom slapjax import regions  # noqa: E402\n")
    problems = closure_problems(tree_copy, {"data_pipeline.prepare": ("jax", "grain")})
    assert len(problems) == 1, problems
    assert problems[0].startswith("import data_pipeline.prepare loads jax: data_pipeline.prepare")
    assert "> data_pipeline.scene > slapjax.regions > jax" in problems[0], problems[0]


def test_the_import_chain_is_read_from_the_importtime_tree():
    rows = [  # (depth, module), as -X importtime prints them: children first
        (1, "numpy"),
        (3, "jax._src"),
        (2, "jax"),
        (1, "slapjax.regions"),
        (0, "data_pipeline.prepare"),
    ]
    tree = "\n".join(f"import time: {7:>9} | {9:>10} | {'  ' * d}{name}" for d, name in rows)
    assert _chain(tree, "jax") == "data_pipeline.prepare > slapjax.regions > jax"
    assert _chain(tree, "numpy") == "data_pipeline.prepare > numpy"
    assert _chain(tree, "grain").startswith("(no import of grain")

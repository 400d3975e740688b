"""Session fixtures: what many test files need, built once per test session.

- `tfds_dir`: the scene fixture's three takes (tests/scene_fixture.py), built into a TFDS
  dataset with split seed 0.
- `smoke_run`: a one-step `smoke` run on that dataset, exported with
  `python -m slapjax export --exp smoke` (verified against JAX on the way);
  `smoke_predictor`: its export loaded by the torch predictor.
- `k3_run`: the same with `model.modes=3`, exported with `--workdir/--out`.
- `smoke_onnx`: `smoke_run`'s checkpoint exported again with `--format both` (the torch folder
  and its ONNX graphs, each checked against JAX on the way); `k3_onnx`: `k3_run`'s with
  `--format onnx` (the graphs alone).
- `tiny_run`: the tiny recipe of tests/run_fixture.py trained for its 5 steps (checkpoints at
  2, 4 and 5), for the checkpoint tests.
- `online_world`: those takes prepared at 32 px, a random tiny run reading them and each take
  as a stream (tests/online_fixture.py), for the online adapter's tests; per worker.
- `egoexo_root`: the generated Ego-Exo4D takes of tests/egoexo_fixture.py, pristine
  (`egoexo_copy`, per test: a copy of them to break).

Compiled programs are shared too: the session runs with JAX's persistent compilation cache
in a folder of its own (`JAX_COMPILATION_CACHE_DIR`, made before any worker starts, so every
worker and every subprocess a test starts inherits it; removed at the end), so that the many
tests that train the same tiny config compile its step once. A cached program is the same
executable XLA would compile again, so bit-equality tests are unchanged; a test whose point is
the compile itself (tests/test_determinism_under_load.py) takes the variables out of its
children's environment. A folder set before pytest starts is used and kept (the developer
loop's cache across sessions).

They are shared: a test reads them and never changes them. A test that damages, extends or
re-exports one works on its own copy (`shutil.copytree(x, tmp_path / ...)`).

`make test` runs pytest-xdist workers (`-n 2`), and a session fixture is per worker process.
So that each artefact is still built once per session, it is built under the folder the
workers share (the session's base temporary folder) behind a file lock: the first worker
that asks builds it, the others wait for it and read it (the pattern of pytest-xdist's docs,
"Making session-scoped fixtures execute only once"). What every worker needs in memory (a
config, parameters) it loads from the folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import pathlib
import shutil
import tempfile

import egoexo_fixture
import online_fixture
import pytest
import run_fixture
import scene_fixture

from data_pipeline import builder
from slapjax import checkpoints, train
from slapjax import config as cfg
from slapjax.export import cli as export_cli

# ------------------------------------------------------------------------------ compiles

_XLA_CACHE = {"made": None}


def pytest_configure(config):
    """The session's compilation cache: a folder made before the xdist workers start (they and
    every subprocess a test starts inherit the variables), set in this process's JAX too.

    Every compile is kept (by default only those over 1 s are); the size limit makes JAX lock
    the folder while it reads or writes, since two workers may write the same program at once.
    """
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        _XLA_CACHE["made"] = tempfile.mkdtemp(prefix="slapjax-xla-cache-")
        os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE["made"]
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 << 30))
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    min_s = float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_s)
    max_size = int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"])
    jax.config.update("jax_compilation_cache_max_size", max_size)


def _module_fixtures(item) -> set[str]:
    """The module-, class- or package-scoped fixtures `item` uses (built once per worker)."""
    info = getattr(item, "_fixtureinfo", None)  # a pytest.Function's
    if info is None:
        return set()
    wide = ("module", "class", "package")
    return {name for name, defs in info.name2fixturedefs.items() if defs[-1].scope in wide}


def pytest_collection_modifyitems(config, items):
    """How `make test` (pytest-xdist's `--dist loadgroup --no-loadscope-reorder`) spreads the
    tests over its workers, in groups that one worker runs.

    The tests of a file that share module- or class-scoped fixtures (directly or through a
    chain of others) are one group, so that each fixture is built once; a slow test without any
    is a group of its own, free to run beside another slow one of its file; every other test is
    in its file's group (what `--dist loadfile` did: a module's caches are built once). The slow
    tests (the long ones) go first: a long group started last would leave one worker running it
    while the other idles.
    """
    parent: dict[str, str] = {}  # union-find over "file::fixture"

    def root(x):
        while parent.setdefault(x, x) != x:
            x = parent[x]
        return x

    uses = {}
    for item in items:
        if item.get_closest_marker("xdist_group"):
            continue
        names = [f"{item.path.name}::{n}" for n in sorted(_module_fixtures(item))]
        for a in names[1:]:
            parent[root(a)] = root(names[0])
        uses[item] = names
    for item, names in uses.items():
        if names:
            group = f"{item.path.name}[{root(names[0]).split('::')[1]}]"
        elif item.get_closest_marker("slow"):
            continue
        else:
            group = item.path.name
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable


def pytest_unconfigure(config):
    """Removes the session's compilation cache, in the process that made it."""
    if _XLA_CACHE["made"]:
        shutil.rmtree(_XLA_CACHE["made"], ignore_errors=True)


# ------------------------------------------------------------------------------ sharing


@contextlib.contextmanager
def _locked(path: pathlib.Path):
    """An exclusive lock on `path` (created), held across processes until the block ends."""
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def shared_folder(tmp_path_factory, name: str, build) -> pathlib.Path:
    """The folder `name`, which `build(folder)` fills once per test session.

    Under xdist every worker's base temporary folder is a child of the session's; the folder
    lives there so that all workers see one copy. A build that raised leaves no marker, so the
    next worker to ask starts again from an empty folder.
    """
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    shared = base / "shared"
    shared.mkdir(exist_ok=True)
    folder, done = shared / name, shared / f"{name}.done"
    with _locked(shared / f"{name}.lock"):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


# ------------------------------------------------------------------------------ data


def _build_tfds(root: pathlib.Path) -> None:
    scene_fixture.write_scenes(root / "prepared")
    assert builder.main(["--data", str(root / "prepared"), "--out", str(root / "tfds")]) == 0


@pytest.fixture(scope="session")
def tfds_dir(tmp_path_factory) -> pathlib.Path:
    """The scene fixture's dataset (44 training images of 32 px): read it, never write it."""
    return shared_folder(tmp_path_factory, "tiny_tfds", _build_tfds) / "tfds"


@pytest.fixture(scope="session")
def egoexo_root(tmp_path_factory) -> pathlib.Path:
    """tests/egoexo_fixture.py's two takes, pristine (`egoexo_fixture.truths()`: their truth)."""
    return shared_folder(tmp_path_factory, "egoexo", egoexo_fixture.build)


@pytest.fixture(scope="session")
def online_world(tmp_path_factory, egoexo_root) -> dict:
    """`online_fixture.build_world` of the pristine takes, once per worker (it holds a `Run`)."""
    return online_fixture.build_world(tmp_path_factory.mktemp("online"), egoexo_root)


@pytest.fixture
def egoexo_copy(egoexo_root, tmp_path) -> pathlib.Path:
    """A copy of `egoexo_root` of this test's own, to break as it likes."""
    copy = tmp_path / "root"
    shutil.copytree(egoexo_root, copy)
    return copy


# ------------------------------------------------------------------------------ runs


def one_step_config(tfds_dir, *overrides):
    """The one-step runs' config: `smoke` on the fixture dataset, one epoch of batches of 8."""
    base = [f"data.dir={tfds_dir}", "train.epochs=1", "train.batch_size=8"]
    return cfg.load_experiment("smoke", None, [*base, *overrides])


def _one_step_run(folder, config, export_argv):
    workdir = folder / "runs" / "smoke"
    train.train_and_evaluate(config, str(workdir), stop_after=1, progress=False)
    cwd = os.getcwd()
    os.chdir(folder)  # --exp NAME means runs/NAME, exported to runs/NAME/export
    try:
        assert export_cli.main(export_argv) == 0
    finally:
        os.chdir(cwd)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory, tfds_dir) -> dict:
    """A one-step smoke run, exported with `python -m slapjax export --exp smoke` (verified).

    {root, workdir, export, config, clip_config, params}; the export is `workdir/export`.
    """
    config = one_step_config(tfds_dir)
    root = shared_folder(
        tmp_path_factory, "smoke_run", lambda f: _one_step_run(f, config, ["--exp", "smoke"])
    )
    workdir = root / "runs" / "smoke"
    _, clip_config, params = checkpoints.load_params(str(workdir))
    return dict(
        root=root,
        workdir=workdir,
        export=workdir / "export",
        config=config,
        clip_config=clip_config,
        params=params,
    )


K = 3  # the mixture runs' number of modes


@pytest.fixture(scope="session")
def smoke_predictor(smoke_run):
    """The torch predictor of `smoke_run`'s export (a test that patches it undoes the patch)."""
    from slapjax.export import torch_predictor  # torch: only for the tests that ask

    return torch_predictor.SlapPredictor.from_export(smoke_run["export"])


@pytest.fixture(scope="session")
def k3_run(tmp_path_factory, tfds_dir) -> dict:
    """The one-step smoke run with `model.modes=3`, exported to `root/export`.

    {root, workdir, export}: load it with `slapjax.run.Run.from_workdir(workdir)`.
    """
    config = one_step_config(tfds_dir, f"model.modes={K}")
    argv = ["--workdir", "runs/smoke", "--out", "export"]
    root = shared_folder(tmp_path_factory, "k3_run", lambda f: _one_step_run(f, config, argv))
    return dict(root=root, workdir=root / "runs" / "smoke", export=root / "export")


def _onnx_export(folder, workdir, format):
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        argv = ["--workdir", str(workdir), "--out", "export", "--format", format]
        assert export_cli.main(argv) == 0
    finally:
        os.chdir(cwd)


@pytest.fixture(scope="session")
def smoke_onnx(tmp_path_factory, smoke_run) -> pathlib.Path:
    """`smoke_run` exported with `--format both` (torch and ONNX): the export folder."""
    build = lambda f: _onnx_export(f, smoke_run["workdir"], "both")
    return shared_folder(tmp_path_factory, "smoke_onnx", build) / "export"


@pytest.fixture(scope="session")
def k3_onnx(tmp_path_factory, k3_run) -> pathlib.Path:
    """`k3_run` exported with `--format onnx` (the ONNX graphs alone): the export folder."""
    build = lambda f: _onnx_export(f, k3_run["workdir"], "onnx")
    return shared_folder(tmp_path_factory, "k3_onnx", build) / "export"


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, tfds_dir) -> pathlib.Path:
    """The tiny recipe's run folder (tests/run_fixture.py), trained; copy it to change it."""

    def build(folder):
        config = run_fixture.tiny_config(tfds_dir)
        train.train_and_evaluate(config, str(folder / "run"), progress=False)

    return shared_folder(tmp_path_factory, "tiny_run", build) / "run"

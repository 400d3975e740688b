"""The trainer on bad input: one line, no traceback, and a run folder nobody can poison.

Resuming compares the config with the run folder's; numbers are checked when a config is
loaded; the workdir is checked before any work and made only once the inputs are good; data
workers die with a killed trainer. The last test runs every bad input through the command
line as a subprocess. The tiny run is tests/conftest.py's, its helpers tests/run_fixture.py's.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np
import pytest
from processes import children, running
from run_fixture import (
    TINY,
    copy_run,
    damage,
    largest_file,
    params_file,
    snapshot,
    tiny_config,
)

from slapjax import checkpoints, train
from slapjax import clip as clip_lib
from slapjax import config as cfg

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read_only_place(tmp_path) -> Path:
    """A folder this process cannot write in (root ignores permission bits: use /sys)."""
    if os.geteuid() == 0:
        return Path("/sys")
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    return folder


# =============================================================================
# Resuming with another config
# =============================================================================


def test_a_changed_config_is_refused_before_any_restore_naming_every_field(
    tiny_run, tfds_dir, tmp_path
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    before = snapshot(workdir)
    changed = tiny_config(tfds_dir, "model.head_width=32", "optim.lr=1e-3")
    with pytest.raises(train.TrainingError) as info:
        train.train_and_evaluate(changed, str(workdir), progress=False)
    message = str(info.value)
    assert "\n" not in message
    assert "model.head_width 64 -> 32" in message and "optim.lr 0.003 -> 0.001" in message
    assert snapshot(workdir) == before  # config.json included: nothing written


def test_safe_changes_are_recorded_in_the_history_and_config_json_stays(
    tiny_run, tfds_dir, tmp_path
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    original = (workdir / "config.json").read_bytes()
    safe = tiny_config(tfds_dir, "train.log_every=2", "train.keep_checkpoints=4")
    train.train_and_evaluate(safe, str(workdir), progress=False)
    assert (workdir / "config.json").read_bytes() == original
    history = checkpoints.config_history(workdir)
    assert len(history) == 1 and history[0]["step"] == 5 and "time" in history[0]
    assert history[0]["changes"] == {
        "train.keep_checkpoints": {"old": 3, "new": 4},
        "train.log_every": {"old": 1, "new": 2},
    }
    # The run's config is now the changed one: the same overrides again record nothing.
    assert checkpoints.load_config(str(workdir)).train.log_every == 2
    assert checkpoints.config_changes(safe, workdir) == {}


def test_more_epochs_need_a_learning_rate_that_ignores_the_total(tfds_dir, tmp_path):
    for schedule, allowed in (("cosine", False), ("constant", True)):
        workdir = tmp_path / schedule
        workdir.mkdir()
        old = tiny_config(tfds_dir, f"optim.schedule={schedule}")
        (workdir / "config.json").write_text(json.dumps(old.to_dict()))
        longer = tiny_config(tfds_dir, f"optim.schedule={schedule}", "train.epochs=3")
        if allowed:
            changes = checkpoints.config_changes(longer, workdir)
            assert changes == {"train.epochs": {"old": 1, "new": 3}}
        else:
            with pytest.raises(checkpoints.RunError, match=r"train\.epochs 1 -> 3 \(the learn"):
                checkpoints.config_changes(longer, workdir)


def test_another_worker_count_is_refused_saying_why(tiny_run, tfds_dir):
    # grain's saved state is per worker, and the batches themselves depend on the count.
    with pytest.raises(checkpoints.RunError, match=r"data\.worker_count 0 -> 2 \(the saved"):
        checkpoints.config_changes(tiny_config(tfds_dir, "data.worker_count=2"), tiny_run)


# =============================================================================
# Numbers, the workdir, a missing dataset
# =============================================================================


@pytest.mark.parametrize(
    "override",
    [
        "train.batch_size=0",
        "train.checkpoint_every=0",
        "train.log_every=0",
        "train.epochs=0",
        "train.eval_every=-1",
        "train.keep_checkpoints=0",
        "optim.lr=0",
        "optim.lr=nan",
        "optim.b2=1.0",
        "model.head_depth=1",
        "data.worker_count=-1",
    ],
)
def test_numbers_are_checked_when_the_config_is_loaded(override):
    field = override.split("=")[0]
    with pytest.raises(cfg.ConfigError, match=f"config field '{field}' must be"):
        cfg.load_experiment("smoke", None, [override])


def test_the_workdir_must_be_a_writable_folder_before_any_work(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    # data.dir is empty too: the workdir is checked first.
    config = cfg.load_experiment("base")
    for workdir, what in (
        (a_file, "is a file, not a folder"),
        (a_file / "run", "which is a file"),
        (read_only_place(tmp_path) / "run", "is not writable"),
    ):
        with pytest.raises(train.TrainingError, match=what):
            train.train_and_evaluate(config, str(workdir), progress=False)
        assert not os.path.exists(workdir) or workdir == a_file


def test_base_without_data_leaves_no_run_folder(tmp_path, capsys):
    workdir = tmp_path / "runs" / "base"
    assert train.main(["--exp", "base", "--workdir", str(workdir)]) == 2
    assert "config.data.dir is empty" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


# =============================================================================
# Data workers die with the trainer
# =============================================================================


def serving(pid: int) -> list[int]:
    """The grain worker processes of `pid` that run their reader threads."""
    out = []
    for child in children(pid):
        try:
            spawned = b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes()
            threads = len(list(Path(f"/proc/{child}/task").iterdir()))
        except OSError:
            continue
        if spawned and threads >= 8:
            out.append(child)
    return out


def test_data_workers_exit_when_the_trainer_is_killed(tfds_dir, tmp_path):
    workdir = tmp_path / "run"
    argv = ["--exp", "base", "--arg", f"data={tfds_dir}", "--workdir", str(workdir)]
    for s in [*TINY, "data.worker_count=2", "train.epochs=1000", "train.checkpoint_every=100000"]:
        argv += ["--set", s]
    log = open(tmp_path / "stderr.txt", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "slapjax", "train", *argv],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    workers: set[int] = set()
    try:
        # The workers are serving once each runs grain's reader threads (8, besides its own).
        deadline = time.time() + 240
        while time.time() < deadline and len(serving(proc.pid)) < 2:
            assert proc.poll() is None, (tmp_path / "stderr.txt").read_text()[-2000:]
            time.sleep(0.5)
        assert len(serving(proc.pid)) >= 2, "no data workers started"
        workers = children(proc.pid)  # every child, the resource tracker too
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 5
        while time.time() < deadline and any(map(running, workers)):
            time.sleep(0.1)
        assert not [w for w in workers if running(w)], "workers outlived the trainer"
    finally:
        proc.kill()
        proc.wait()
        for w in workers:  # never leave them behind, even when the test fails
            if running(w):
                os.kill(w, signal.SIGKILL)
        log.close()


# =============================================================================
# Every bad input through the command line
# =============================================================================


def test_every_bad_input_is_one_line_and_touches_no_file(tiny_run, tfds_dir, tmp_path):
    tiny = [x for s in TINY for x in ("--set", s)]
    data = ["--exp", "base", "--arg", f"data={tfds_dir}"]

    a_file = tmp_path / "a_file"
    a_file.write_text("")
    clip_dir = tmp_path / "clip"
    clip_config = clip_lib.preset("tiny")
    params = jax.tree.map(np.asarray, clip_lib.init_params(clip_config, jax.random.key(0)))
    clip_lib.save_hf(clip_config, params, clip_dir)
    damage(clip_dir / "model.safetensors", "truncate")

    def run_copy(name):
        return copy_run(tiny_run, tmp_path / name)

    changed = run_copy("changed")
    workers = run_copy("workers")
    broken = run_copy("broken")
    for path in [params_file(broken, s) for s in (2, 4, 5)]:
        damage(path, "truncate")
    truncated = run_copy("truncated")
    step5 = params_file(truncated, 5)
    damage(step5, "truncate")
    missing = run_copy("missing")
    gone = params_file(missing, 5)
    damage(gone, "delete")
    legacy = run_copy("legacy")
    (legacy / "frozen" / checkpoints.MANIFEST).unlink()
    frozen = largest_file(legacy / "frozen")
    damage(frozen, "truncate")

    fresh = tmp_path / "fresh"  # must stay absent
    cases = {
        # name: (argv after `python -m slapjax`, what its one line must name)
        "batch_size": (["train", *data, *tiny, "--set", "train.batch_size=0"], "train.batch_size"),
        "checkpoint_every": (
            ["train", *data, *tiny, "--set", "train.checkpoint_every=0"],
            "train.checkpoint_every",
        ),
        "log_every": (["train", *data, *tiny, "--set", "train.log_every=0"], "train.log_every"),
        "workdir_is_a_file": (["train", *data, *tiny, "--workdir", str(a_file)], str(a_file)),
        "read_only_workdir": (
            ["train", *data, *tiny, "--workdir", str(read_only_place(tmp_path) / "run")],
            "not writable",
        ),
        "truncated_clip_init": (
            ["train", "--exp", "base", "--arg", f"data={tfds_dir},clip={clip_dir}", *tiny],
            str(clip_dir / "model.safetensors"),
        ),
        "no_data": (["train", "--exp", "base"], "config.data.dir is empty"),
        "changed_config": (
            ["train", *data, *tiny, "--set", "model.head_width=32", "--workdir", str(changed)],
            "model.head_width 64 -> 32",
        ),
        "worker_count": (
            ["train", *data, *tiny, "--set", "data.worker_count=2", "--workdir", str(workers)],
            "data.worker_count 0 -> 2",
        ),
        "no_intact_step": (
            ["train", *data, *tiny, "--workdir", str(broken)],
            "no intact checkpoint",
        ),
        "export_truncated_step": (
            ["export", "--workdir", str(truncated), "--step", "5", "--out", str(fresh)],
            str(step5),
        ),
        "export_missing_file": (
            ["export", "--workdir", str(missing), "--step", "5", "--out", str(fresh)],
            str(gone),
        ),
        "export_unverified_truncated": (
            ["export", "--workdir", str(legacy), "--out", str(fresh)],
            str(legacy / "frozen"),
        ),
    }
    watched = [tmp_path]  # every run folder, the CLIP folder and `fresh` are in it
    for name, (argv, _) in cases.items():
        if name != "workdir_is_a_file" and "--workdir" not in argv and argv[0] == "train":
            argv += ["--workdir", str(fresh)]
    before = {str(w): snapshot(w) for w in watched}

    def run(argv):
        return subprocess.run(
            [sys.executable, "-m", "slapjax", *argv],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=300,
        )

    # Three at a time: each is mostly the import of JAX (and torch for export).
    with ThreadPoolExecutor(3) as pool:
        outcomes = list(pool.map(run, [argv for argv, _ in cases.values()]))
    results = dict(zip(cases, outcomes, strict=True))
    problems = []
    for name, res in results.items():
        named = cases[name][1]
        lines = res.stderr.strip().splitlines()
        if res.returncode == 0 or len(lines) > 3 or named not in res.stderr:
            problems.append(f"{name}: rc={res.returncode}, {len(lines)} lines: {res.stderr[-600:]}")
    assert not problems, "\n".join(problems)
    assert not fresh.exists()
    assert {str(w): snapshot(w) for w in watched} == before

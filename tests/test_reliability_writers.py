"""One writer per run folder, steps that hold every item, and a full disk in one line.

The run is tests/conftest.py's `tiny_run` (5 steps, checkpoints at 2, 4 and 5), trained once
per session; each test works on a copy of it, or trains the same recipe afresh and compares
with it. A full disk is injected where the trainer meets it: orbax's wrapped ValueError from a
background save (the form a real ENOSPC takes, measured on a full tmpfs), and OSError ENOSPC
from the metrics file's write.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from run_fixture import TINY, copy_run, damage, metrics, params_file, snapshot, tiny_config

from slapjax import checkpoints, files, lock, train

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = [2, 4, 5]


def train_argv(tfds_dir, workdir, *overrides) -> list[str]:
    argv = ["--exp", "base", "--arg", f"data={tfds_dir}", "--workdir", str(workdir)]
    for s in [*TINY, *overrides]:
        argv += ["--set", s]
    return argv


def assert_same_params(a_run, b_run):
    _, _, a = checkpoints.load_params(str(a_run))
    _, _, b = checkpoints.load_params(str(b_run))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)  # the same program, resumed: the same bits


def assert_rows_once(workdir, tiny_run):
    """metrics.jsonl holds every training step once, with the uninterrupted run's losses."""
    rows = [r for r in metrics(workdir) if "loss" in r]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    expected = [r["loss"] for r in metrics(tiny_run) if "loss" in r]
    assert [r["loss"] for r in rows] == expected


def error_lines(err: str) -> list[str]:
    """The `error:` lines of a command's stderr, which holds no traceback (the progress bar
    and a library's one-time warning may be there too)."""
    assert "Traceback" not in err, err[-3000:]
    return [line for line in err.splitlines() if line.startswith("error:")]


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


# =============================================================================
# The lock
# =============================================================================


def test_the_lock_names_its_holder_and_is_released(tmp_path):
    folder = tmp_path / "run"
    with lock.RunLock(folder, "first") as held:
        info = json.loads(held.path.read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        with pytest.raises(lock.LockError) as refused:
            lock.RunLock(folder, "second").acquire()
        message = str(refused.value)
        assert "\n" not in message
        assert f"pid {os.getpid()} on host {socket.gethostname()} (first" in message
    assert not (folder / lock.LOCK).exists()
    lock.RunLock(folder, "again").acquire().release()  # free once released


def test_a_dead_processs_lock_is_taken_over_saying_so(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    pid = dead_pid()
    stale = {"host": socket.gethostname(), "pid": pid, "command": "killed", "since": "then"}
    (folder / lock.LOCK).write_text(json.dumps(stale))
    said = []
    with lock.RunLock(folder, "new", say=said.append) as held:
        assert json.loads(held.path.read_text())["pid"] == os.getpid()
    assert len(said) == 1 and f"stale lock of pid {pid}" in said[0] and "is gone" in said[0]


def test_a_lock_of_another_host_is_refused_naming_the_file(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    other = {"host": "elsewhere", "pid": 1, "command": "train", "since": "then"}
    (folder / lock.LOCK).write_text(json.dumps(other))
    with pytest.raises(lock.LockError, match=f"remove {folder / lock.LOCK}"):
        lock.RunLock(folder, "new").acquire()
    assert json.loads((folder / lock.LOCK).read_text()) == other  # left for its owner


def test_a_trainer_on_a_held_folder_stops_in_one_line_and_touches_nothing(
    tiny_run, tfds_dir, tmp_path, capsys
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    with lock.RunLock(workdir, "another trainer"):
        before = snapshot(workdir)
        assert train.main(train_argv(tfds_dir, workdir)) == 2
        assert snapshot(workdir) == before
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err  # refused before any work
    assert "in use by another writer" in err[0] and f"pid {os.getpid()}" in err[0]


@pytest.mark.slow
def test_two_trainers_started_together_one_is_refused(tfds_dir, tmp_path):
    """Two real processes on one new --workdir: one trains, the other stops in one line."""
    workdir = tmp_path / "run"
    argv = train_argv(tfds_dir, workdir, "train.epochs=3")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "slapjax", "train", *argv],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    outcomes = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in outcomes)
    assert codes[0] == 0 and codes[1] != 0, outcomes
    refused = next(err for rc, err in outcomes if rc != 0)
    errors = [line for line in refused.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(workdir) in errors[0], refused
    assert "another writer" in errors[0] or "another run started" in errors[0]
    # The folder as one writer leaves it: every step once, every kept step whole.
    assert [r["step"] for r in metrics(workdir) if "loss" in r] == list(range(1, 16))
    for step in checkpoints.checkpoint_steps(workdir):
        assert checkpoints.verify(checkpoints.step_dir(workdir, step), checkpoints.TRAINER_ITEMS)
    assert not (workdir / lock.LOCK).exists()


# =============================================================================
# A step must hold every item
# =============================================================================


def test_a_step_missing_an_item_is_rejected_by_verify_and_skipped_on_resume(
    tiny_run, tfds_dir, tmp_path, capsys
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    step5 = checkpoints.step_dir(workdir, 5)
    # What a second writer left: step 5 without opt_state/, sealed with a manifest of the rest.
    shutil.rmtree(step5 / "opt_state")
    checkpoints.write_manifest(step5)
    with pytest.raises(checkpoints.CheckpointCorrupt, match=f"{step5 / 'opt_state'}: missing"):
        checkpoints.verify(step5, checkpoints.TRAINER_ITEMS)
    assert checkpoints.verify(step5)  # the manifest alone passes it: what the issue found
    train.train_and_evaluate(tiny_config(tfds_dir), str(workdir), progress=False)
    err = capsys.readouterr().err
    assert "opt_state" in err and "using checkpoint step 4" in err
    assert (workdir / checkpoints.SET_ASIDE / "5").is_dir()
    assert_same_params(workdir, tiny_run)


def test_resume_falls_back_past_a_step_orbax_cannot_read(tiny_run, tfds_dir, tmp_path, capsys):
    workdir = copy_run(tiny_run, tmp_path / "run")
    step5 = checkpoints.step_dir(workdir, 5)
    (step5 / checkpoints.MANIFEST).unlink()  # no checksums to catch it: orbax's read fails
    damage(params_file(workdir, 5), "truncate")
    train.train_and_evaluate(tiny_config(tfds_dir), str(workdir), progress=False)
    err = capsys.readouterr().err
    assert "skipping checkpoint step 5" in err and "using checkpoint step 4" in err
    assert (workdir / checkpoints.SET_ASIDE / "5").is_dir()
    assert checkpoints.verify(step5, checkpoints.TRAINER_ITEMS)  # saved again, sealed
    assert_same_params(workdir, tiny_run)


# =============================================================================
# A full disk
# =============================================================================


ENOSPC_TEXT = (
    'RESOURCE_EXHAUSTED: Error writing "count/0" in OCDBT database at local file '
    '"{dir}.orbax-checkpoint-tmp/opt_state.orbax-checkpoint-tmp/ocdbt.process_0/": Failed '
    "writing: ...: Failed to write 22279 bytes to file 11: No space left on device "
    "[os_error_code='28']"
)


def test_a_full_disk_while_checkpointing_is_one_line_and_resume_is_exact(
    tiny_run, tfds_dir, tmp_path, capsys, monkeypatch
):
    workdir = tmp_path / "run"
    real_save, real_wait = ocp.CheckpointManager.save, ocp.CheckpointManager.wait_until_finished
    failing = {}

    def save(self, step, *args, **kw):
        saved = real_save(self, step, *args, **kw)
        if step == 4:  # step 4's background write fails, as it does when the disk fills up
            failing["error"] = ValueError(ENOSPC_TEXT.format(dir=self.directory / "4"))
        return saved

    def wait_until_finished(self):
        real_wait(self)
        if "error" in failing:
            raise failing.pop("error")

    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    monkeypatch.setattr(ocp.CheckpointManager, "wait_until_finished", wait_until_finished)
    assert train.main(train_argv(tfds_dir, workdir)) == 1
    err = error_lines(capsys.readouterr().err)
    assert len(err) == 1, err
    assert err[0].startswith(f"error: {workdir / 'checkpoints' / '4'}: no space left on device")
    # Step 4 (written, never sealed) is gone, so the next run resumes from step 2.
    assert checkpoints.checkpoint_steps(workdir) == [2]
    assert not list((workdir / "checkpoints").glob("*tmp*"))
    assert not (workdir / lock.LOCK).exists()
    monkeypatch.undo()
    assert train.main(train_argv(tfds_dir, workdir)) == 0
    assert checkpoints.checkpoint_steps(workdir) == STEPS
    assert_rows_once(workdir, tiny_run)
    assert_same_params(workdir, tiny_run)


class _FullDisk:
    """A metrics.jsonl whose writes fail with ENOSPC from the `rows`-th row on."""

    def __init__(self, f, rows: int):
        self.f, self.rows = f, rows

    def write(self, text):
        self.rows -= 1
        if self.rows <= 0:
            self.f.write(text[: len(text) // 2])  # half a row reaches the disk
            self.f.flush()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self.f.write(text)

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_a_full_disk_writing_metrics_is_one_line_and_no_row_repeats(
    tiny_run, tfds_dir, tmp_path, capsys, monkeypatch
):
    workdir = tmp_path / "run"

    def full_open(path, *args, **kw):
        f = open(path, *args, **kw)
        appending = str(path).endswith(train.METRICS) and "a" in (args[0] if args else "")
        return _FullDisk(f, rows=4) if appending else f

    monkeypatch.setattr(train, "open", full_open, raising=False)
    assert train.main(train_argv(tfds_dir, workdir)) == 1
    err = error_lines(capsys.readouterr().err)
    assert len(err) == 1, err
    metrics_path = workdir / train.METRICS
    assert err[0] == (
        f"error: {metrics_path}: no space left on device (writing the metrics of step 4)"
    )
    assert checkpoints.checkpoint_steps(workdir) == [2]  # step 4 was never saved
    monkeypatch.undo()
    assert train.main(train_argv(tfds_dir, workdir)) == 0
    assert_rows_once(workdir, tiny_run)  # rows 3 and half of 4 were cut back to step 2
    assert_same_params(workdir, tiny_run)


def test_storage_failures_are_recognised_in_every_form():
    for error in (
        OSError(errno.ENOSPC, "No space left on device"),
        ValueError(ENOSPC_TEXT.format(dir="/x/4")),
        RuntimeError("wrapped"),
    ):
        if isinstance(error, RuntimeError):
            error.__cause__ = OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))
        assert files.storage_reason(error) in ("no space left on device", "disk quota exceeded")
    assert files.storage_reason(OSError(errno.EROFS, "x")) == "read-only file system"
    assert files.storage_reason(OSError(errno.EIO, "x")) == "input/output error"
    assert files.storage_reason(ValueError("shape mismatch")) is None
    assert files.storage_reason(OSError(errno.ENOENT, "x")) is None
    with pytest.raises(files.StorageError, match=r"^/p: read-only file system \(saving x\)$"):
        with files.writing("/p", "saving x"):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
    with pytest.raises(KeyError):  # anything else passes unchanged
        with files.writing("/p", "saving x"):
            raise KeyError("k")


def test_metrics_are_cut_back_to_the_restored_step(tmp_path):
    path = tmp_path / train.METRICS
    rows = [{"step": s, "loss": float(s)} for s in (1, 2, 3, 4)]
    text = "".join(json.dumps(r) + "\n" for r in rows) + '{"step": 5, "lo'
    path.write_text(text)
    train.cut_metrics(str(path), 2)
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [1, 2]
    train.cut_metrics(str(path), 0)
    assert path.read_text() == ""
    assert not Path(tmp_path / "none.jsonl").exists()
    train.cut_metrics(str(tmp_path / "none.jsonl"), 3)  # no file: nothing to do


def test_a_full_disk_while_exporting_is_one_line_and_leaves_no_folder(
    tiny_run, tmp_path, capsys, monkeypatch
):
    from slapjax.export import cli as export_cli
    from slapjax.export import writer

    def full(folder):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as f.write() raises it

    monkeypatch.setattr(writer, "write_manifest", full)
    out = tmp_path / "export"
    assert export_cli.main(["--workdir", str(tiny_run), "--out", str(out), "--no-verify"]) == 1
    err = error_lines(capsys.readouterr().err)
    assert err == [f"error: {out}: no space left on device (writing the export)"]
    assert sorted(os.listdir(tmp_path)) == []  # neither the export nor its temporary sibling

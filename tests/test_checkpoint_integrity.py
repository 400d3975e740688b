"""Checkpoints carry checksums: damaged steps are named and skipped, never loaded silently.

One tiny real run (5 steps, checkpoints at 2, 4 and 5) is trained once per session
(tests/conftest.py's `tiny_run`); each test damages a copy of it by flipping, truncating or
deleting bytes of its real orbax files (tests/run_fixture.py).
"""

from __future__ import annotations

import hashlib
import json

import jax
import numpy as np
import pytest
from run_fixture import (
    copy_run,
    damage,
    largest_file,
    params_file,
    tiny_config,
)

from slapjax import checkpoints, run, train

STEPS = [2, 4, 5]  # the tiny run (tests/conftest.py): 44 training images // 8 = 5 steps;
# checkpoint_every is 2 and keep_checkpoints 3


def assert_same_params(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


# =============================================================================
# Writing
# =============================================================================


def test_every_saved_step_and_frozen_carry_a_manifest_of_their_files(tiny_run):
    assert checkpoints.checkpoint_steps(tiny_run) == STEPS
    for folder in [*(tiny_run / "checkpoints" / str(s) for s in STEPS), tiny_run / "frozen"]:
        manifest = json.loads((folder / checkpoints.MANIFEST).read_text())
        on_disk = {
            str(p.relative_to(folder))
            for p in folder.rglob("*")
            if p.is_file() and p.name != checkpoints.MANIFEST
        }
        assert set(manifest["files"]) == on_disk
        for name, entry in manifest["files"].items():
            data = (folder / name).read_bytes()
            assert entry == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        assert checkpoints.verify(folder)


# =============================================================================
# Reading: Run.from_workdir / checkpoints.restore
# =============================================================================


@pytest.mark.parametrize("how", ["flip", "truncate", "delete"])
def test_a_damaged_newest_step_is_named_and_the_newest_intact_one_used(
    tiny_run, tmp_path, capsys, how
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, how)
    loaded = run.Run.from_workdir(str(workdir))
    err = capsys.readouterr().err
    assert loaded.step == 4
    assert str(bad) in err and "using checkpoint step 4" in err
    assert len(err.strip().splitlines()) == 2, err
    _, _, expected = checkpoints.load_params(str(tiny_run), step=4)
    assert_same_params(loaded.params, expected)


def test_no_intact_step_is_one_line(tiny_run, tmp_path):
    workdir = copy_run(tiny_run, tmp_path / "run")
    bad = [params_file(workdir, step) for step in STEPS]
    for path in bad:
        damage(path, "truncate")
    with pytest.raises(checkpoints.RunError, match="no intact checkpoint") as info:
        checkpoints.restore(str(workdir), say=lambda _: None)
    assert "\n" not in str(info.value)
    assert all(str(path) in str(info.value) for path in bad)


def test_a_named_damaged_step_is_refused_naming_the_file(tiny_run, tmp_path):
    workdir = copy_run(tiny_run, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, "flip")
    with pytest.raises(checkpoints.CheckpointCorrupt, match="sha256") as info:
        checkpoints.restore(str(workdir), step=5)
    assert str(bad) in str(info.value)


def test_damaged_frozen_parameters_are_named(tiny_run, tmp_path):
    workdir = copy_run(tiny_run, tmp_path / "run")
    bad = largest_file(workdir / "frozen")
    damage(bad, "flip")
    with pytest.raises(checkpoints.CheckpointCorrupt, match=str(bad)):
        checkpoints.restore(str(workdir))


def test_steps_saved_before_manifests_load_unverified(tiny_run, tmp_path, capsys):
    workdir = copy_run(tiny_run, tmp_path / "run")
    for folder in [*(workdir / "checkpoints" / str(s) for s in STEPS), workdir / "frozen"]:
        (folder / checkpoints.MANIFEST).unlink()
    loaded = run.Run.from_workdir(str(workdir))
    assert loaded.step == 5
    err = capsys.readouterr().err
    assert err.count("unverified") == 1, err
    _, _, expected = checkpoints.load_params(str(tiny_run))
    assert_same_params(loaded.params, expected)


def test_an_unverified_truncated_file_is_one_line_naming_it(tiny_run, tmp_path):
    # Without a manifest the damage is found by orbax itself: one error, naming the folder.
    workdir = copy_run(tiny_run, tmp_path / "run")
    (workdir / "frozen" / checkpoints.MANIFEST).unlink()
    damage(largest_file(workdir / "frozen"), "truncate")
    with pytest.raises(checkpoints.CheckpointCorrupt) as info:
        checkpoints.restore(str(workdir), say=lambda _: None)
    message = str(info.value)
    assert "\n" not in message and "cannot read the checkpoint" in message
    assert str(workdir / "frozen") in message


# =============================================================================
# Resuming and exporting
# =============================================================================


def test_training_resumes_from_the_newest_intact_step_and_sets_the_damaged_one_aside(
    tiny_run, tfds_dir, tmp_path, capsys
):
    workdir = copy_run(tiny_run, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, "flip")
    train.train_and_evaluate(tiny_config(tfds_dir), str(workdir), progress=False)
    err = capsys.readouterr().err
    assert str(bad) in err and "using checkpoint step 4" in err
    assert (workdir / checkpoints.SET_ASIDE / "5").is_dir()
    # Step 5 again, from step 4: the same numbers as the uninterrupted run, now sealed.
    assert checkpoints.verify(workdir / "checkpoints" / "5")
    _, _, redone = checkpoints.load_params(str(workdir))
    _, _, expected = checkpoints.load_params(str(tiny_run))
    for a, b in zip(jax.tree.leaves(redone), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_export_uses_the_newest_intact_step(tiny_run, tmp_path, capsys):
    from slapjax.export import writer

    workdir = copy_run(tiny_run, tmp_path / "run")
    damage(params_file(workdir, 5), "truncate")
    summary = writer.export_run(workdir, tmp_path / "export", check=False)
    assert summary["step"] == 4
    assert "using checkpoint step 4" in capsys.readouterr().err

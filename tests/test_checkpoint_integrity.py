"""Checkpoints carry checksums: damaged steps are named and skipped, never loaded silently.

One tiny real run (5 steps, checkpoints at 2, 4 and 5) is trained once per session; each test
damages a copy of it by flipping, truncating or deleting bytes of its real orbax files. The
helpers here (the tiny run, `snapshot`) are shared with test_reliability_train.py.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from data_pipeline import builder
from slapjax import checkpoints, run, train
from slapjax import config as cfg

sys.path.insert(0, os.path.dirname(__file__))
import scene_fixture  # noqa: E402

# The smoke experiment's model on the fixture's 32 px frames, as `base` overrides, so that a
# subprocess can rebuild exactly this config: `--exp base --arg data=DIR` plus these.
TINY = [
    "clip.preset=tiny",
    "clip.require_init=false",
    "data.image_size=32",
    "data.worker_count=0",
    "model.head_width=64",
    "optim.lr=3e-3",
    "optim.vision_lr_mult=0.3",
    "optim.warmup_fraction=0.0",
    "train.epochs=1",
    "train.batch_size=8",
    "train.log_every=1",
    "train.checkpoint_every=2",
    "train.eval_every=0",
]
STEPS = [2, 4, 5]  # 44 training images // 8 = 5 steps; keep_checkpoints is 3


def tiny_config(tfds_dir, *overrides):
    return cfg.load_experiment("base", f"data={tfds_dir}", [*TINY, *overrides])


def tiny_data(tmp_path_factory) -> str:
    """The fixture's TFDS dataset, built once per session."""
    root = tmp_path_factory.getbasetemp() / "tiny_data"
    if not (root / "tfds").exists():
        scene_fixture.write_scenes(root / "prepared")
        assert builder.main(["--data", str(root / "prepared"), "--out", str(root / "tfds")]) == 0
    return str(root / "tfds")


def pristine_run(tmp_path_factory) -> Path:
    """The tiny run, trained once per session; copy it before changing anything."""
    folder = tmp_path_factory.getbasetemp() / "tiny_run"
    if not (folder / "config.json").exists():
        tfds_dir = tiny_data(tmp_path_factory)
        train.train_and_evaluate(tiny_config(tfds_dir), str(folder), progress=False)
    return folder


def copy_run(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def snapshot(folder) -> dict | None:
    """Every file under `folder` with its size, mtime and sha256 (None: no such folder)."""
    folder = Path(folder)
    if not folder.exists():
        return None
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            stat = path.stat()
            out[str(path.relative_to(folder))] = (
                stat.st_size,
                stat.st_mtime_ns,
                hashlib.sha256(path.read_bytes()).hexdigest(),
            )
    return out


def largest_file(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def damage(path: Path, how: str) -> None:
    if how == "flip":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif how == "truncate":
        with open(path, "r+b") as f:
            f.truncate(path.stat().st_size // 3)
    else:
        path.unlink()


def params_file(workdir: Path, step: int) -> Path:
    """The largest data file of a step's parameters (a real array chunk)."""
    return largest_file(workdir / "checkpoints" / str(step) / "params" / "ocdbt.process_0")


@pytest.fixture(scope="module")
def tfds_dir(tmp_path_factory):
    return tiny_data(tmp_path_factory)


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return pristine_run(tmp_path_factory)


def assert_same_params(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


# =============================================================================
# Writing
# =============================================================================


def test_every_saved_step_and_frozen_carry_a_manifest_of_their_files(pristine):
    assert checkpoints.checkpoint_steps(pristine) == STEPS
    for folder in [*(pristine / "checkpoints" / str(s) for s in STEPS), pristine / "frozen"]:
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
    pristine, tmp_path, capsys, how
):
    workdir = copy_run(pristine, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, how)
    loaded = run.Run.from_workdir(str(workdir))
    err = capsys.readouterr().err
    assert loaded.step == 4
    assert str(bad) in err and "using checkpoint step 4" in err
    assert len(err.strip().splitlines()) == 2, err
    _, _, expected = checkpoints.load_params(str(pristine), step=4)
    assert_same_params(loaded.params, expected)


def test_no_intact_step_is_one_line(pristine, tmp_path):
    workdir = copy_run(pristine, tmp_path / "run")
    bad = [params_file(workdir, step) for step in STEPS]
    for path in bad:
        damage(path, "truncate")
    with pytest.raises(checkpoints.RunError, match="no intact checkpoint") as info:
        checkpoints.restore(str(workdir), say=lambda _: None)
    assert "\n" not in str(info.value)
    assert all(str(path) in str(info.value) for path in bad)


def test_a_named_damaged_step_is_refused_naming_the_file(pristine, tmp_path):
    workdir = copy_run(pristine, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, "flip")
    with pytest.raises(checkpoints.CheckpointCorrupt, match="sha256") as info:
        checkpoints.restore(str(workdir), step=5)
    assert str(bad) in str(info.value)


def test_damaged_frozen_parameters_are_named(pristine, tmp_path):
    workdir = copy_run(pristine, tmp_path / "run")
    bad = largest_file(workdir / "frozen")
    damage(bad, "flip")
    with pytest.raises(checkpoints.CheckpointCorrupt, match=str(bad)):
        checkpoints.restore(str(workdir))


def test_steps_saved_before_manifests_load_unverified(pristine, tmp_path, capsys):
    workdir = copy_run(pristine, tmp_path / "run")
    for folder in [*(workdir / "checkpoints" / str(s) for s in STEPS), workdir / "frozen"]:
        (folder / checkpoints.MANIFEST).unlink()
    loaded = run.Run.from_workdir(str(workdir))
    assert loaded.step == 5
    err = capsys.readouterr().err
    assert err.count("unverified") == 1, err
    _, _, expected = checkpoints.load_params(str(pristine))
    assert_same_params(loaded.params, expected)


def test_an_unverified_truncated_file_is_one_line_naming_it(pristine, tmp_path):
    # Without a manifest the damage is found by orbax itself: one error, naming the folder.
    workdir = copy_run(pristine, tmp_path / "run")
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
    pristine, tfds_dir, tmp_path, capsys
):
    workdir = copy_run(pristine, tmp_path / "run")
    bad = params_file(workdir, 5)
    damage(bad, "flip")
    train.train_and_evaluate(tiny_config(tfds_dir), str(workdir), progress=False)
    err = capsys.readouterr().err
    assert str(bad) in err and "using checkpoint step 4" in err
    assert (workdir / checkpoints.SET_ASIDE / "5").is_dir()
    # Step 5 again, from step 4: the same numbers as the uninterrupted run, now sealed.
    assert checkpoints.verify(workdir / "checkpoints" / "5")
    _, _, redone = checkpoints.load_params(str(workdir))
    _, _, expected = checkpoints.load_params(str(pristine))
    for a, b in zip(jax.tree.leaves(redone), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_export_uses_the_newest_intact_step(pristine, tmp_path, capsys):
    from slapjax.export import writer

    workdir = copy_run(pristine, tmp_path / "run")
    damage(params_file(workdir, 5), "truncate")
    summary = writer.export_run(workdir, tmp_path / "export", check=False)
    assert summary["step"] == 4
    assert "using checkpoint step 4" in capsys.readouterr().err

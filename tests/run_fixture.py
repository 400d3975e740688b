"""Small SLAP run folders for the tests, and tools to inspect and damage them.

Two kinds of run:
- `tiny` + `write_run`: a random tiny model written as `train` leaves a run folder, without
  training (evaluation, loading and adaptation need parameters, not training; random ones keep
  those tests fast).
- `TINY` + `tiny_config`: the smoke experiment's model on the scene fixture's 32 px frames,
  written as `base` overrides so that a subprocess can rebuild exactly this config
  (`--exp base --arg data=DIR` plus these). tests/conftest.py trains it once per session
  (`tiny_run`); the checkpoint tests damage copies of it with `damage`, and `snapshot` shows
  that a refused command changed nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from slapjax import checkpoints, model
from slapjax import clip as clip_lib
from slapjax import config as cfg

# ------------------------------------------------------------------ random runs, untrained


def tiny(seed=0, overrides=(), **clip_changes):
    """(config, clip_config, params) of a random tiny SLAP model: the smoke experiment with
    `overrides` ("a.b=value"), the tiny CLIP with `clip_changes`."""
    config = cfg.load_experiment("smoke", None, list(overrides))
    clip_config = clip_lib.preset("tiny").replace(**clip_changes)
    head = model.head_from_config(config)
    x = np.zeros((1, clip_config.projection_dim), np.float32)
    params = {
        "clip": jax.tree.map(np.asarray, clip_lib.init_params(clip_config, jax.random.key(seed))),
        "head": jax.tree.map(np.asarray, head.init(jax.random.key(seed), x, x[:, None])["params"]),
    }
    return config, clip_config, params


def tiny_run(*overrides):
    """A `Run` of the smoke experiment (with `overrides`, "a.b=value") on the tiny CLIP, its
    head freshly initialised: a run in memory, no folder, for the prediction APIs."""
    from slapjax.run import Run

    return Run(*tiny(overrides=overrides))


def write_run(workdir, config, clip_config, steps: dict):
    """A run folder as `train` leaves it, with one checkpoint per {step: params}."""
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, checkpoints.CONFIG), "w") as f:
        json.dump(config.to_dict(), f)
    with open(os.path.join(workdir, checkpoints.CLIP_CONFIG), "w") as f:
        json.dump(clip_config.to_hf(), f)
    mngr = checkpoints.manager(workdir, config.train.keep_checkpoints)
    for step, params in steps.items():
        mngr.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params)))
    mngr.wait_until_finished()
    mngr.close()
    return str(workdir)


# ------------------------------------------------------------------ smoke runs, and what runs log


def smoke_config(tfds_dir, *overrides):
    """`smoke` on the scene fixture's dataset, batches of 8, every step logged; then `overrides`."""
    base = [f"data.dir={tfds_dir}", "train.batch_size=8", "train.log_every=1"]
    return cfg.load_experiment("smoke", None, [*base, *overrides])


def metrics(workdir) -> list[dict]:
    """Every record of the run's metrics.jsonl, in order."""
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def losses(workdir) -> list[float]:
    """The logged training losses, in order."""
    return [r["loss"] for r in metrics(workdir) if "loss" in r]


# ------------------------------------------------------------------ the tiny trained run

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


def tiny_config(tfds_dir, *overrides):
    return cfg.load_experiment("base", f"data={tfds_dir}", [*TINY, *overrides])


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


def random_images(run, n, seed):
    """n random uint8 images at the run's tower size (a run fixture's dict)."""
    size = run["clip_config"].vision.image_size
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)

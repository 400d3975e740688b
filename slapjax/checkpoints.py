"""What a run folder holds on disk, and reading it back.

`python -m slapjax train` leaves in its workdir:

    config.json        the experiment's config (ml_collections, as JSON)
    clip_config.json   the CLIP architecture, as transformers' CLIPConfig dict
    checkpoints/<step>/params      trainable parameters (orbax, one folder per step)
    checkpoints/<step>/opt_state   optimizer state, data/  the input iterator's state
    frozen/            the frozen parameters (orbax), written once: they never change

A run's full parameter tree is the step's trainable leaves merged over the
frozen ones. `restore` is the one reader: `slapjax.run.Run` (evaluation, export,
the predictor, navigation) and fine-tuning's `init_from` go through it.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

from slapjax import clip as clip_lib

CONFIG = "config.json"
CLIP_CONFIG = "clip_config.json"
CHECKPOINTS = "checkpoints"
FROZEN = "frozen"


class RunError(RuntimeError):
    """A run folder cannot be read (no config.json, no checkpoint); the message names it."""


def save_frozen(workdir: str, frozen) -> None:
    """Writes the frozen parameters once; a run that resumes keeps the first copy."""
    path = os.path.join(os.path.abspath(workdir), FROZEN)
    if frozen and not os.path.exists(path):
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path, frozen)


def load_frozen(workdir: str, like=None):
    """The frozen parameters of a run ({} when every parameter trained)."""
    path = os.path.join(os.path.abspath(workdir), FROZEN)
    if not os.path.exists(path):
        return {}
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(path, like) if like is not None else ckptr.restore(path)


def load_config(workdir: str) -> ml_collections.ConfigDict:
    path = os.path.join(os.path.abspath(workdir), CONFIG)
    if not os.path.exists(path):
        raise RunError(f"{os.path.abspath(workdir)} is not a training run (no {CONFIG})")
    with open(path) as f:
        return ml_collections.ConfigDict(json.load(f))


class Restored(NamedTuple):
    config: ml_collections.ConfigDict
    clip_config: clip_lib.ClipConfig  # computes in the run's `model.dtype`
    params: dict  # {"clip": ..., "head": ...} as numpy arrays
    step: int


def restore(workdir: str, step: int | None = None) -> Restored:
    """A trained run at `step` (default: the latest); RunError names what is missing."""
    workdir = os.path.abspath(workdir)
    config = load_config(workdir)
    mngr = ocp.CheckpointManager(os.path.join(workdir, CHECKPOINTS))
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise RunError(f"{workdir}/{CHECKPOINTS} holds no checkpoint")
    restored = mngr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore()))
    params = merge_params(restored["params"], load_frozen(workdir))
    with open(os.path.join(workdir, CLIP_CONFIG)) as f:
        clip_config = clip_lib.ClipConfig.from_hf(json.load(f)).replace(dtype=config.model.dtype)
    return Restored(config, clip_config, jax.tree.map(np.asarray, params), int(step))


def load_params(workdir: str, step: int | None = None):
    """(config, clip_config, params) of a trained run: `restore` without the step."""
    config, clip_config, params, _ = restore(workdir, step)
    return config, clip_config, params


def merge_params(trained, frozen):
    """One parameter tree from the trainable and the frozen leaves."""
    flat = {
        **traverse_util.flatten_dict(frozen, sep="/"),
        **traverse_util.flatten_dict(trained, sep="/"),
    }
    return traverse_util.unflatten_dict(flat, sep="/")

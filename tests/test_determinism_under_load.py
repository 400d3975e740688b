"""A run is deterministic on one machine whatever the load: the same smoke run twice, the
second beside a CPU hog, gives bit-equal losses (metrics.jsonl) and final parameters.

The usual way for load to leak into numbers is a multi-threaded reduction whose split
follows timing (a thread pool that hands out work as threads come free), or a loader whose
order follows which worker answers first. Each run is a fresh process (`python -m slapjax
train` minus its data-making `prepare` hook: the data is the session's `tfds_dir`,
tests/conftest.py), so XLA compiles the step again in each, under different load (the
session's compilation cache is taken out of their environment).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = """
import sys
from slapjax import config, train
cfg = config.load_experiment("smoke", None, sys.argv[2:])
train.train_and_evaluate(cfg, sys.argv[1], progress=False)
"""
HOG = "while True: pass"
UNCACHED = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


def train_smoke(workdir, data_dir, *overrides) -> None:
    sets = [f"data.dir={data_dir}", "train.epochs=4", "train.checkpoint_every=1000", *overrides]
    subprocess.run(
        [sys.executable, "-c", TRAIN, str(workdir), *sets],
        cwd=ROOT,
        env={**{k: v for k, v in os.environ.items() if k not in UNCACHED}, "JAX_PLATFORMS": "cpu"},
        check=True,
        capture_output=True,
    )


def losses(workdir) -> list[dict]:
    keys = ("step", "loss", "grad_norm", "param_norm")
    with open(workdir / "metrics.jsonl") as f:
        rows = [json.loads(line) for line in f]
    return [{k: r[k] for k in keys if k in r} for r in rows if "loss" in r]


def final_params(workdir) -> dict:
    import jax

    from slapjax import checkpoints

    params = checkpoints.load_params(str(workdir))
    return {
        jax.tree_util.keystr(p): np.asarray(x)
        for p, x in jax.tree_util.tree_leaves_with_path(params)
    }


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [(), ("data.cache=device",)], ids=["grain", "device"])
def test_the_same_run_beside_a_cpu_hog_is_equal_to_the_bit(tmp_path, tfds_dir, overrides):
    train_smoke(tmp_path / "quiet", tfds_dir, *overrides)
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(os.cpu_count() or 2)]
    try:
        train_smoke(tmp_path / "loaded", tfds_dir, *overrides)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
    quiet, loaded = losses(tmp_path / "quiet"), losses(tmp_path / "loaded")
    assert len(quiet) >= 3 and quiet == loaded
    a, b = final_params(tmp_path / "quiet"), final_params(tmp_path / "loaded")
    assert a.keys() == b.keys()
    differ = [k for k in a if not np.array_equal(a[k], b[k])]
    assert not differ, f"{len(differ)} of {len(a)} parameter arrays differ, e.g. {differ[:3]}"

"""The online tests' world: the Ego-Exo4D fixture's takes prepared and built at 32 px, a run
folder of a random tiny model (the `smoke` recipe) reading them, and each take as a stream.

`conftest.online_world` builds it once per worker; tests/test_online.py and
tests/test_reliability_adapter.py read it and never change it.
"""

from __future__ import annotations

import pathlib

from run_fixture import tiny, write_run

from data_pipeline import builder, prepare
from data_pipeline.stream import take_stream
from data_pipeline.take_to_scene import PrepareOptions
from slapjax.online import AdapterConfig
from slapjax.run import Run

STRIDE, MIN_STILL, SIZE = 2, 5, 32
OPTIONS = PrepareOptions(image_size=SIZE, frame_stride=STRIDE, min_still_frames=MIN_STILL)
TAKES = ("fixt_k1_1", "fixt_k1_2")


def small(**changes) -> AdapterConfig:
    """A small adapter: a few steps per update, a small replay buffer."""
    base = dict(
        steps_per_update=3,
        final_steps=2,
        batch_size=4,
        replay_fraction=0.5,
        replay_size=16,
        min_still_frames=MIN_STILL,
        frame_stride=STRIDE,
        max_tasks=8,
    )
    return AdapterConfig(**{**base, **changes})


def build_world(root: pathlib.Path, raw: pathlib.Path) -> dict:
    """`raw` (the pristine takes) prepared and built under `root`, its run, and its streams."""
    prepared, tfds_dir = root / "prepared", root / "tfds"
    args = ["--root", str(raw), "--out", str(prepared), "--image-size", str(SIZE)]
    args += ["--frame-stride", str(STRIDE), "--min-still-frames", str(MIN_STILL)]
    assert prepare.main(args) == 0
    assert builder.main(["--data", str(prepared), "--out", str(tfds_dir)]) == 0
    config, clip_config, params = tiny(0)  # a random tiny model: the machinery
    config.data.dir = str(tfds_dir)
    workdir = write_run(root / "run", config, clip_config, {1: params})
    run = Run.from_workdir(workdir)
    streams = {t: list(take_stream(raw, t, SIZE, OPTIONS)) for t in TAKES}
    return {"root": root, "raw": raw, "prepared": prepared, "run": run, "streams": streams}

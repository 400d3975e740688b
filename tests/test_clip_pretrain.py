"""A short contrastive pretraining run on two synthetic kitchens lowers the loss, saves a CLIP."""

from __future__ import annotations

import json

import numpy as np

from data_pipeline.synth import dataset
from slapjax import clip, clip_pretrain
from slapjax import config as config_lib
from slapjax.sim import views, world


def _ground_truth_only(root, n=2, image_size=32):
    # Pretraining renders its own views: the kitchens' ground truth is all it reads.
    kitchens = [world.make_kitchen(k, np.random.default_rng([5, k])) for k in range(n)]
    gt = dataset.ground_truth(
        kitchens, {}, seed=5, image_size=image_size, fps=10.0, traj_rate=100.0
    )
    (root / dataset.GROUND_TRUTH).write_text(json.dumps(gt))
    return kitchens


def test_captions_describe_what_is_in_view():
    kitchen = world.make_kitchen(0, np.random.default_rng([0, 0]))
    images, canon, words = views.captioned_views(
        kitchen, 6, 32, np.random.default_rng(0), variants=2, station_fraction=1.0
    )
    assert images.shape == (6, 32, 32, 3) and len(canon) == 6 and all(len(w) == 2 for w in words)
    assert kitchen.wall_colour in canon[0]
    # Views from station spots see stations; captions name uses, not keysteps.
    assert sum(" for " in c or " where " in c for c in canon) >= 4


def test_short_pretraining_lowers_the_loss(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    _ground_truth_only(root)
    config = config_lib.load_experiment(
        "clip_synthetic",
        "runlocal",
        [
            f"data.root={root}",
            "data.frames_per_kitchen=16",
            "data.heldout_per_kitchen=6",
            "train.steps=20",
        ],
    )
    result = clip_pretrain.pretrain(config, root, tmp_path / "run")
    assert result["loss_last"] < result["loss_first"]
    saved = json.loads((tmp_path / "run" / "retrieval.json").read_text())
    assert {"top1", "top5", "chance_top1", "chance_top5", "before_training"} <= set(saved)
    assert 0 <= saved["top1"] <= saved["top5"] <= 1
    cfg, params = clip.load(tmp_path / "run" / "clip")
    assert cfg.vision.image_size == 32 and clip.count_params(params) == result["params"]

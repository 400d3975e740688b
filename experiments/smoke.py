"""A tiny SLAP run for tests and first contact: under 2 minutes on 2 CPU cores.

    make train EXP=smoke
    python -m slapjax train --exp smoke [--set train.epochs=2]

Generates a tiny synthetic dataset (2 kitchens, 2 takes each, 32 px frames)
under data/smoke/ if it is missing, and trains the whole model (E_V trained,
E_L frozen, the head) from a randomly initialised `tiny` CLIP: no pretraining,
so it checks the machinery, not the method.
"""

import ml_collections

from experiments import base
from slapjax.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, root="data/smoke", epochs=6)
    c = base.get_config()
    c.smoke = ml_collections.ConfigDict(dict(root=arg.root, kitchens=2, takes_per_kitchen=2))
    c.data.dir = f"{arg.root}/tfds"
    c.data.image_size = 32
    c.data.worker_count = 0
    c.clip.preset = "tiny"
    c.clip.init = ""
    c.clip.require_init = False
    c.model.head_width = 64
    c.optim.lr = 3e-3
    c.optim.vision_lr_mult = 0.3
    c.optim.warmup_fraction = 0.0
    c.train.epochs = arg.epochs
    c.train.batch_size = 8
    c.train.log_every = 5
    c.train.checkpoint_every = 20
    c.train.eval_every = 0
    return c


def prepare(config):
    """Makes the tiny synthetic dataset when it is missing."""
    from experiments.orchestrate import synthetic_data

    synthetic_data.ensure_data(
        config.smoke.root,
        kitchens=config.smoke.kitchens,
        takes_per_kitchen=config.smoke.takes_per_kitchen,
        image_size=config.data.image_size,
        seed=config.seed,
    )

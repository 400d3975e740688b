"""The paper's recipe on the synthetic kitchens, sized for about 10 minutes on 2 CPU cores.

(7 minutes of training measured.)

    make train EXP=synthetic
    python -m slapjax train --exp synthetic [--arg epochs=40] [--arg images=still]

Data: 12 synthetic kitchens (data/synthetic/, generated, prepared and built on
first use); two kitchens are held out of training for the per-scene
fine-tuning study (`finetune_head`, `finetune_all`). Towers: the small CLIP
pretrained contrastively on the kitchens' frames and captions
(`experiments/clip_synthetic.py`, saved as an ordinary Hugging Face CLIP
folder and loaded through `slapjax.clip.load`, like a real checkpoint).
Everything else is `base`: E_V trained, E_L frozen, the 4-layer head, the
Fréchet loss, 80/20 task split, 10% held-out image block.

`images=all` (the default) trains on every posed frame, moving or not
(`prepare --images all`), a dataset prepared in data/synthetic_all/ (`data_root`)
from the same kitchens; `images=still` on the still frames only (the paper's
images, data/synthetic/tfds). The regions are the same in both. `epochs=0` is the
recipe's budget for the chosen images (`EPOCHS`: the same number of steps).

`robot_views=N` adds N rendered robot views per take of the held-in kitchens to the
training images (`python -m data_pipeline robot-views`: the free floor, any heading,
the demonstrators' pitch; a pose stream apart from the evaluation's), in
data/synthetic_all_rv<N>/; `epochs=0` then shrinks the epochs so the steps stay the
same (`epochs`). Domain-specific: only a renderer can make them; real data has none.
"""

import math

import ml_collections

from experiments import base
from slapjax.config import ConfigError, parse_arg

ROOT = "data/synthetic"
CLIP_RUN = "runs/clip_synthetic"
HELDOUT_KITCHENS = "synth/1011,synth/1012"


# The recipe's epochs per `images` setting (the same number of steps).
EPOCHS = {"still": 60, "all": 42}


# The held-in kitchens' training images (not held out) of the demo's data, per `images`, and
# its held-in takes: what `epochs` scales by when rendered views are added.
TRAIN_IMAGES = {"still": 2906, "all": 4175}
HELD_IN_TAKES = 30


def epochs(images: str, robot_views: int = 0) -> int:
    """The recipe's epochs: EPOCHS[images], fewer over the rendered views' extra images so the
    number of steps stays about the same."""
    n = TRAIN_IMAGES[images]
    return max(1, math.floor(EPOCHS[images] * n / (n + HELD_IN_TAKES * robot_views)))


def data_root(root: str, images: str, robot_views: int = 0) -> str:
    """Where the prepared scenes and the TFDS dataset of `images` go: ROOT for the still frames,
    ROOT_all for every posed frame (both prepared from the one ROOT/egoexo), with `_rv<N>`
    when N rendered robot views per take are added."""
    out = root if images == "still" else f"{root}_{images}"
    return f"{out}_rv{robot_views}" if robot_views else out


def get_config(arg=None):
    arg = parse_arg(
        arg,
        root=ROOT,
        clip_run=CLIP_RUN,
        epochs=0,
        kitchens=12,
        image_size=64,
        images="all",
        robot_views=0,
    )
    if arg.images not in base.IMAGES:
        raise ConfigError(f"--arg images={arg.images!r}: expected one of {', '.join(base.IMAGES)}")
    rv = arg.robot_views
    if isinstance(rv, bool) or not isinstance(rv, int) or rv < 0:
        raise ConfigError(f"--arg robot_views={rv!r}: expected a non-negative integer")
    c = base.get_config(f"images={arg.images}")
    c.synthetic = ml_collections.ConfigDict(
        dict(
            root=arg.root,
            clip_run=arg.clip_run,
            kitchens=arg.kitchens,
            takes_per_kitchen=3,
            robot_views=rv,
        )
    )
    c.data.dir = f"{data_root(arg.root, arg.images, rv)}/tfds"
    c.data.image_size = arg.image_size
    c.data.exclude_kitchens = HELDOUT_KITCHENS
    c.data.worker_count = 0
    c.clip.init = f"{arg.clip_run}/clip"
    c.model.head_width = 256
    c.optim.lr = 1e-3
    c.optim.vision_lr_mult = 0.1
    # 0: the recipe's budget, the same ~5400 steps either way: 60 epochs over the still frames,
    # 42 over every posed frame (43% more images).
    c.train.epochs = arg.epochs or epochs(arg.images, rv)
    c.train.batch_size = 32
    c.train.log_every = 10
    c.train.checkpoint_every = 200
    c.train.eval_every = 0
    return c


def prepare(config):
    """Makes the synthetic kitchens and pretrains their CLIP when missing."""
    from experiments.orchestrate import synthetic_data

    synthetic_data.ensure_data(
        config.synthetic.root,
        kitchens=config.synthetic.kitchens,
        takes_per_kitchen=config.synthetic.takes_per_kitchen,
        image_size=config.data.image_size,
        seed=config.seed,
        images=config.data.images,
        out=data_root(
            config.synthetic.root, config.data.images, config.synthetic.get("robot_views", 0)
        ),
        robot_views=True,
        train_views=config.synthetic.get("robot_views", 0),
        exclude_kitchens=HELDOUT_KITCHENS,
    )
    synthetic_data.ensure_clip(config.synthetic.root, config.synthetic.clip_run)

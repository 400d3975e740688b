"""Contrastive pretraining of a small CLIP (both towers) on the synthetic kitchens.

    python -m slapjax.clip_pretrain --data data/synthetic/egoexo --out runs/clip_synthetic \
        [--arg runlocal]
        [--set train.steps=600]

Frames are rendered directly with the synthetic renderer (not decoded from
the videos) from the kitchens in the dataset's ground-truth file, at poses
like a person's (on station spots looking at the station, or anywhere on the
walkable floor looking anywhere), at the dataset's image size; each has a
caption of what it shows (stations in view with colour, image position and
use; wall and floor), several wordings per frame for training and a canonical
one for evaluation. Held-out frames are other poses in the same kitchens.
The model is CLIP's architecture at a small width with the real BPE
tokenizer; it is saved with `slapjax.clip.save_hf` to WORKDIR/clip/ and
zero-shot caption retrieval on the held-out frames goes to
WORKDIR/retrieval.json. A few minutes on 2 CPU cores.

Switches in `arg`: `runlocal` (a seconds-long run for tests).
"""

import ml_collections

from slapjax.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, runlocal=False)
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.data = dict(
        root="",  # the synthetic dataset root (has synth_ground_truth.json); --data sets it
        frames_per_kitchen=300,
        heldout_per_kitchen=40,
        image_size=0,  # 0: the dataset's image size
        station_fraction=0.6,  # share of poses on a station's spot, looking at it
        caption_variants=4,  # training wordings per frame
    )
    c.model = dict(
        width=96,
        vision_layers=4,
        text_layers=3,
        heads=4,
        patch_size=16,  # 96 px: 6 x 6 patches; 64 px: 4 x 4
        projection_dim=128,
    )
    c.train = dict(
        steps=800,
        batch_size=64,
        lr=2e-3,
        warmup_steps=40,
        weight_decay=0.1,
        log_every=25,
    )
    if arg.runlocal:
        c.data.frames_per_kitchen = 24
        c.data.heldout_per_kitchen = 8
        c.data.caption_variants = 2
        c.model.width = 32
        c.model.patch_size = 8
        c.model.vision_layers = 1
        c.model.text_layers = 1
        c.model.projection_dim = 32
        c.train.steps = 30
        c.train.batch_size = 16
        c.train.warmup_steps = 3
        c.train.log_every = 5
    return c

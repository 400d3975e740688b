"""The paper's recipe: SLAP on Ego-Exo4D cooking takes with CLIP ViT-B/32.

    make train EXP=base ARG='data=/path/to/tfds_dir,clip=/path/to/clip-vit-base-patch32'
    python -m slapjax train --exp base --arg data=...,clip=... [--set train.batch_size=32]

E_V (CLIP vision tower) is trained, E_L (CLIP text tower) is frozen and its
embeddings cached, A_theta is a 4-layer MLP with LayerNorm (~1M parameters on
the 512+512 ViT-B/32 embeddings), the loss is the Fréchet distance to each
task region rectified into the image's egocentric frame, 150 epochs, tasks split
80/20 into seen/unseen per take, a consecutive 10% block of each take's images
held out, still frames below 0.1 m/s.

`images=` says which frames of the takes are the dataset's images: `still`
(the default, the paper's: prepare's still frames) or `all` (every frame with a
pose, moving or not: `python -m data_pipeline prepare --images all`). The
regions are fitted to the still frames either way. The dataset records which
it holds (metadata `images`), and training checks that it agrees (`prepare`).

Switches in `arg`: `runlocal` shrinks everything to run on a laptop CPU;
`data=` the TFDS directory written by `python -m data_pipeline build`;
`clip=` a CLIP checkpoint (Hugging Face folder or OpenAI .pt) for the towers;
`clip_preset=` the architecture of randomly initialised towers when there is no checkpoint
(vit_b32, vit_b16, vit_l14, vit_l14_336, tiny; the same as `--set clip.preset=...`).
"""

import ml_collections

from slapjax import augment
from slapjax.config import ConfigError, parse_arg

# `prepare --images`: the still frames (the paper's images), or every frame with a pose.
IMAGES = ("still", "all")


def get_config(arg=None):
    arg = parse_arg(arg, runlocal=False, data="", clip="", clip_preset="", images="still")
    if arg.images not in IMAGES:
        raise ConfigError(f"--arg images={arg.images!r}: expected one of {', '.join(IMAGES)}")
    if arg.clip and arg.clip_preset:
        raise ConfigError(
            f"experiment arguments clip={arg.clip!r} and clip_preset={arg.clip_preset!r}: a "
            "checkpoint brings its own architecture; clip_preset is for random towers"
        )
    c = ml_collections.ConfigDict()
    c.seed = 0

    # The dataset: still frames (< 0.1 m/s), the 80/20 task split and the 10% held-out block
    # are chosen when it is made (`data_pipeline prepare --velocity-threshold`, `build
    # --seen-fraction --heldout-fraction --seed`) and recorded in its metadata, not here.
    c.data = dict(
        dir=arg.data,  # TFDS dir from `python -m data_pipeline build`
        images=arg.images,  # the dataset's images: "still" | "all" (prepare --images)
        egoexo_root="",  # only for messages: where raw takes come from
        image_size=224,
        rephrase=True,  # sample rephrasings as the task text when training
        kitchens="",  # comma-separated kitchens to train on ("" = all)
        exclude_kitchens="",  # held out of training (the fine-tuning study)
        takes="",  # comma-separated takes ("" = all): one demonstration
        train_on_heldout_images=False,  # True: train on every image (per-scene fine-tuning)
        worker_count=4,  # grain worker processes
        cache="none",  # "none" (grain) | "host" | "device": decoded once (slapjax.data_cache)
        cache_budget_gb=8.0,  # per device ("host": host memory); replicated if a copy fits,
        # else sharded over the batch axes, else refused at start
    )

    c.clip = dict(
        init=arg.clip,  # checkpoint path for both towers
        # architecture used when init is empty (tests, benchmarks): vit_b32, vit_b16, vit_l14,
        # vit_l14_336, tiny (--arg clip_preset=vit_l14_336 or --set clip.preset=vit_l14_336)
        preset=arg.clip_preset or "vit_b32",
        require_init=True,  # refuse to train from random CLIP weights
    )

    c.model = dict(
        head_width=512,  # 1024 -> 512 -> 512 -> 512 -> 4: ~1.05M parameters
        head_depth=4,
        sigma_min=0.01,  # m; softplus(sigma) + sigma_min keeps sigma > 0
        # K Gaussians per task region (a mixture, trained with the mixture Wasserstein loss);
        # 1 = the paper's single region. May not change on resume (the head's shape).
        modes=1,
        # K > 1: the weight of the assignment term beside MW2 (slapjax.train_step
        # .mode_assignment): every true mode gets its own component, pulled to it whatever
        # its weight, so that components cannot die (issue 26); 0 = MW2 alone.
        mode_assignment=1.0,
        # its share on pairs whose target has one mode: 0 = MW2 alone there, which keeps one
        # point where the term spreads the components over an uncertain target (measured on
        # the kitchens: second modes on 21% of one-mode pairs instead of 94%)
        mode_assignment_single=0.0,
        # a heading per region (per mode): which way to face, a von Mises over the ego-frame
        # yaw from a Dense of its own (issue 29); False = the paper's head and outputs exactly.
        # Needs a dataset with headings (target_heading). May not change on resume.
        heading=False,
        heading_weight=0.1,  # the von Mises NLL's weight beside the region loss
        # whether the term's gradient reaches the head's trunk and E_V (False: only the
        # head's output layer; the trunk and E_V then learn from MW2 alone, issue 26)
        mode_assignment_trunk=True,
        # whether it reaches E_V (False: the whole head learns from the term, E_V from MW2
        # alone; with mode_assignment_trunk False E_V never gets it)
        mode_assignment_image=True,
        train_vision=True,  # False: the paper's E_V-frozen ablation
        # compute dtype of the towers and the head: "auto" = bfloat16 on a GPU or TPU, float32
        # on a CPU; or "float32" | "bfloat16". Parameters, optimizer state, LayerNorm
        # statistics, softmax, the loss and the metrics stay float32.
        dtype="auto",
        scan_layers=False,  # True: nn.scan over each encoder's stacked layers (compiles faster)
        remat="none",  # "none" | "full" | "dots": recompute activations in the backward pass
    )
    # Mesh(devices, ('data', 'fsdp')): the batch over both axes; parameters and optimizer
    # moments split over 'fsdp' (slapjax.sharding). -1 takes the devices the other leaves.
    c.mesh = dict(
        data=-1,
        fsdp=1,  # 1: every device holds the whole state (data parallelism)
        min_shard_bytes=2**20,  # smaller arrays stay replicated (slapjax.sharding)
    )
    # Parameter path patterns (regex over "a/b/c" paths) -> "train" | "frozen".
    # First match wins; every parameter must match some rule.
    c.freeze_rules = (
        ("clip/text_model/.*", "frozen"),
        ("clip/text_projection/.*", "frozen"),
        ("clip/logit_scale.*", "frozen"),
        ("clip/vision_model/.*", "train"),
        ("clip/visual_projection/.*", "train"),
        ("head/.*", "train"),
    )

    # Image augmentations in the training step (slapjax.augment), each off by default: flip
    # (the lateral target coordinate mirrored), crop (random resized, within the input),
    # color (brightness, contrast, saturation), roll (about the optical axis; targets stay).
    # Not applied with E_V frozen (cached embeddings: the trainer says so).
    c.augment = augment.config_group()

    c.init_from = ""  # a previous SLAP workdir (fine-tuning)

    c.optim = dict(
        name="adamw",
        lr=1e-4,  # head learning rate
        vision_lr_mult=0.1,  # E_V learns 10x slower than the fresh head
        weight_decay=0.05,
        b1=0.9,
        b2=0.98,
        grad_clip=1.0,
        warmup_fraction=0.05,
        schedule="cosine",  # "cosine" | "constant"
    )

    c.train = dict(
        epochs=150,
        batch_size=64,  # images per micro-batch; every task of each image is a pair
        accum_steps=1,  # micro-batches per update: the effective batch is accum x batch_size
        log_every=50,
        checkpoint_every=1000,
        keep_checkpoints=3,
        eval_every=2000,
        eval_batches=0,  # 0: whole held-out set
    )

    if arg.runlocal:
        c.train.epochs = 1
        c.train.batch_size = 4
        c.train.log_every = 1
        c.data.worker_count = 0
    return c


def prepare(config):
    """Checks that the dataset holds the images the config names (`data.images`)."""
    import json
    import os

    from slapjax import input_pipeline

    try:
        folder = input_pipeline.dataset_dir(config.data.dir)
        metadata = json.loads((folder / "metadata.json").read_text())
    except (FileNotFoundError, ValueError, OSError):
        return  # no dataset (yet), or an unreadable one: the trainer names what is wrong
    found = metadata.get("images", "still")  # built before the field: still frames only
    if found != config.data.images:
        raise ConfigError(
            f"{os.fspath(folder)}: its images are {found!r} (prepare --images {found}) "
            f"but config.data.images is {config.data.images!r}; give --arg images={found} "
            f"or prepare and build the data with --images {config.data.images}"
        )

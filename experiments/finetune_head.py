"""Per-scene fine-tuning of the head only (the paper's "FT A"), from a trained run.

    python -m slapjax train --exp finetune_head \
        --arg from=runs/synthetic,take=synth_k10_0,parent=synthetic --workdir runs/ft_head_k10

Starts from every parameter of the run in `from` and trains A_theta for 25
epochs on all images of one demonstration (`take`) of a kitchen held out of
that run's training; E_V stays frozen, so image embeddings are cached.
"""

from slapjax.config import ConfigError, experiment_module, parse_arg


def finetune_config(arg, *, train_vision: bool):
    arg = parse_arg(arg, parent="base", **{"from": "", "take": "", "data": "", "epochs": 25})
    parent = experiment_module(arg.parent)
    c = parent.get_config(None)
    c.parent = arg.parent
    c.init_from = arg["from"]
    if arg.data:
        c.data.dir = arg.data
    c.data.takes = arg.take
    c.data.exclude_kitchens = ""
    c.data.train_on_heldout_images = True
    c.model.train_vision = train_vision
    c.clip.require_init = False  # the weights come from `from`
    c.train.epochs = arg.epochs
    c.train.batch_size = min(c.train.batch_size, 16)
    c.train.log_every = 5
    c.optim.warmup_fraction = 0.0
    return c


def check(config):
    if not config.init_from or not config.data.takes:
        raise ConfigError("fine-tuning needs from=<trained workdir> and take=<take name> in --arg")


def get_config(arg=None):
    return finetune_config(arg, train_vision=False)


def prepare(config):
    check(config)

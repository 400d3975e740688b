"""The paper's ablation: E_V frozen (original CLIP image features), only the head trains.

    make train EXP=ev_frozen ARG='data=DIR,clip=CKPT'          # on top of `base`
    python -m slapjax train --exp ev_frozen --arg parent=synthetic[,images=all]

With every CLIP parameter frozen, image embeddings are computed once and
cached, so a step costs only the head.
"""

from slapjax.config import experiment_module, parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, parent="base", data="", clip="", images="")
    parent = experiment_module(arg.parent)
    c = parent.get_config(f"images={arg.images}" if arg.images else None)
    if arg.data:
        c.data.dir = arg.data
    if arg.clip:
        c.clip.init = arg.clip
    c.parent = arg.parent
    c.model.train_vision = False
    c.optim.vision_lr_mult = 0.0
    return c


def prepare(config):
    parent = experiment_module(config.parent)
    if hasattr(parent, "prepare"):
        parent.prepare(config)

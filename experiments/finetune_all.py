"""Per-scene fine-tuning of E_V and the head (the paper's "FT all"), from a trained run.

    python -m slapjax train --exp finetune_all \
        --arg from=runs/synthetic,take=synth_k10_0,parent=synthetic --workdir runs/ft_all_k10

Like `finetune_head`, but the image tower trains too (E_L stays frozen).
"""

from experiments.finetune_head import check, finetune_config


def get_config(arg=None):
    return finetune_config(arg, train_vision=True)


def prepare(config):
    check(config)

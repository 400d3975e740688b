"""The synthetic recipe with mixture regions: K = 3 Gaussians per task (issue 16).

    make train EXP=synthetic_modes
    python -m slapjax train --exp synthetic_modes [--arg epochs=40]

Everything is `synthetic` (the same kitchens, CLIP, seeds, schedule and switches) except
`model.modes` = 3: the head answers three weighted modes per task and is trained with the
mixture Wasserstein distance MW2 to each task's target mixture (`slapjax.regions`), plus
base's assignment term on the pairs whose target has two or more modes (issue 26:
`model.mode_assignment`, `model.mode_assignment_single`; without it the mixture collapses
to one Gaussian). Its run
folder (runs/synthetic_modes) sits beside the unimodal run's for the report to compare.
"""

from experiments import synthetic

MODES = 3


def get_config(arg=None):
    c = synthetic.get_config(arg)
    c.model.modes = MODES
    return c


prepare = synthetic.prepare  # the same data and CLIP, made when missing

"""Online adaptation's budgets (issue 17): `python -m slapjax adapt --arg ...` reads them.

    python -m slapjax adapt --workdir runs/synthetic --take synth_k10_0 \
        [--arg steps=40,replay=0.75,lr=3e-4,recent=512] [--set online.batch_size=32]

Not a training recipe: the adapter (`slapjax.online.Adapter`) starts from a trained run and
takes these fields as its `AdapterConfig`. Each time a task's segment ends it runs `steps`
optimizer steps (head only unless `train_vision`, constant `lr`), each on a batch of
`batch` images, `replay` of them from the run's own training data; when the stream ends a
last update of `final_steps`. `recent` kept frames are remembered.

The defaults were chosen on the synthetic kitchens held out of training (six takes,
synth_k10_* and synth_k11_*): smaller replay shares or higher rates adapt as well but forget
the trained kitchens (+13% to +57% d_F there at replay 0.25-0.5); these keep that rise under
5% with the unseen tasks' d_F within 5% of the offline `finetune_head`, and an update
(40 steps of 48 images) takes about 0.4 s on 2 CPU cores.
"""

import ml_collections

from slapjax.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(
        arg,
        steps=40,
        final_steps=40,
        batch=48,
        replay=0.75,
        replay_size=1024,
        lr=3e-4,
        recent=512,
        train_vision=False,
        seed=0,
    )
    c = ml_collections.ConfigDict()
    c.online = dict(
        steps_per_update=arg.steps,
        final_steps=arg.final_steps,
        batch_size=arg.batch,
        replay_fraction=arg.replay,
        replay_size=arg.replay_size,
        lr=arg.lr,
        vision_lr_mult=0.1,
        weight_decay=0.05,
        train_vision=arg.train_vision,
        recent_frames=arg.recent,
        max_tasks=0,  # task slots per image: 0 = the dataset's num_targets
        max_stream_tasks=64,
        velocity_threshold=0.1,  # prepare's still-frame rule and its defaults
        min_still_frames=10,
        sample_fps=2.0,
        frame_stride=0,  # 0: from sample_fps
        seed=arg.seed,
    )
    # Evaluation during the stream (the adapt command): held-out images of the trained
    # kitchens scored after each update (a seeded sample; 0: all of them).
    c.eval_images = 512
    return c

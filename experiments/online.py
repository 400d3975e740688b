"""Online adaptation's budgets (issue 17): `python -m slapjax adapt --arg ...` reads them.

    python -m slapjax adapt --workdir runs/synthetic --take synth_k10_0 \
        [--arg steps=40,replay=0.9,lr=2e-4,recent=512] [--set online.batch_size=32]

Not a training recipe: the adapter (`slapjax.online.Adapter`) starts from a trained run and
takes these fields as its `AdapterConfig`. Each time a task's segment ends it runs `steps`
optimizer steps (head only unless `train_vision`, constant `lr`), each on a batch of
`batch` images, `replay` of them from the run's own training data; when the stream ends a
last update of `final_steps`. `recent` kept frames are remembered.

The defaults were chosen on the demo's six streamed takes (the synthetic kitchens held out
of training, synth_k10_* and synth_k11_*), so the demo's online figures are measured on the
takes that chose them. Means over the six takes, d_F on their unseen tasks against the
offline `finetune_head`, and the rise of the trained kitchens' held-out d_F:

    replay 0.75, lr 3e-4   -1.8%, +6.3%     replay 0.9, lr 3e-4   +4.8%, +5.2%
    replay 0.75, lr 2e-4   +1.1%, +5.2%     replay 0.9, lr 2e-4   +7.0%, +4.0%  (the default)

(in the world before two-station tasks, replay 0.25-0.5 forgot +13% to +57%). More replay
or a lower rate forgets less and adapts less. An update (40 steps of 48 images) takes about
0.3-0.5 s on 2 CPU cores.
"""

import ml_collections

from slapjax.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(
        arg,
        steps=40,
        final_steps=40,
        batch=48,
        replay=0.9,
        replay_size=1024,
        lr=2e-4,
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

"""The synthetic kitchens written in the Ego-Exo4D layout.

    python -m data_pipeline synth --out ROOT [--kitchens 12] [--takes-per-kitchen 3] [--seed 0]
        [--image-size 96] [--fps 10] [--trajectory-rate 100] [--keysteps 6 12]

The world itself (rooms, the person, the renderer, the words) is simulated in
`slapjax.sim`; this package only turns simulated takes into files: `dataset`
(generation and the files listed in `slapjax.sim`'s docstring, including
`synth_ground_truth.json`) and `cli` (the command).
"""

"""Learning rates of the smoke run: `make sweep SWEEP=smoke_lr`."""

EXPERIMENT = "smoke"
ARG = None
RUNS = [
    {"name": "lr_1e-3", "set": ["optim.lr=1e-3"]},
    {"name": "lr_3e-3", "set": ["optim.lr=3e-3"]},
]

"""slapjax command line: `python -m slapjax <command> --help`.

Each command is a thin flag parser over an importable function in its own
module; modules are imported only when their command runs. `demo`, `sweep` and
`adapt` orchestrate experiments, so they live above slapjax, in `experiments.orchestrate`,
and are named here as strings, never imported.
"""

from __future__ import annotations

import sys

from slapjax.cli import dispatch

COMMANDS = {
    "train": (
        "slapjax.train",
        "train an experiment: --exp NAME [--arg ...] [--set field=value ...]",
    ),
    "eval": ("slapjax.evaluate", "evaluate a trained run: report.md, report.json and plots"),
    "sweep": (
        "experiments.orchestrate.sweep",
        "run the overrides listed in experiments/sweeps/<name>.py",
    ),
    "export": ("slapjax.export.cli", "export a run for the PyTorch service"),
    "predict": ("slapjax.export.predict_cli", "predict a task region from an image with an export"),
    "serve": ("slapjax.export.serve", "serve an export over HTTP (PyTorch or onnxruntime, no JAX)"),
    "navigate": (
        "slapjax.navigation.cli",
        "task-directed navigation episodes in the synthetic kitchens",
    ),
    "adapt": (
        "experiments.orchestrate.adapt",
        "replay a take as a live demonstration to an online adapter of a run",
    ),
    "demo": (
        "experiments.orchestrate.demo",
        "the whole method end to end on the synthetic kitchens",
    ),
}


def main(argv=None) -> int:
    return dispatch("python -m slapjax", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())

"""slapjax command line: `python -m slapjax <command> --help`.

Each command is a thin flag parser over an importable function in its own
module; modules are imported only when their command runs.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "train": (
        "slapjax.train",
        "train an experiment: --exp NAME [--arg ...] [--set field=value ...]",
    ),
    "eval": ("slapjax.evaluate", "evaluate a trained run: report.md, report.json and plots"),
    "sweep": ("slapjax.sweep", "run the overrides listed in experiments/sweeps/<name>.py"),
    "export": ("slapjax.export.cli", "export a run for the PyTorch service"),
    "predict": ("slapjax.export.predict_cli", "predict a task region from an image with an export"),
    "navigate": (
        "slapjax.navigation",
        "task-directed navigation episodes in the synthetic kitchens",
    ),
    "demo": ("slapjax.demo", "the whole method end to end on the synthetic kitchens"),
}


def _usage() -> str:
    lines = ["usage: python -m slapjax <command> [options]", "", "commands:"]
    lines += [f"  {name:<10}{doc}" for name, (_, doc) in COMMANDS.items()]
    lines += ["", "Run `python -m slapjax <command> --help` for a command's options."]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"unknown command {name!r}; choose one of: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(f"`{name}` is not built yet ({module_name} does not exist)", file=sys.stderr)
            return 1
        raise
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

"""Data pipeline commands: `python -m data_pipeline <command> --help`.

prepare   Ego-Exo4D takes (or the synthetic kitchens) -> prepared scenes
synth     write the synthetic kitchens in the Ego-Exo4D layout
build     prepared scenes -> TFDS dataset (array_record) of rectified examples
"""

from __future__ import annotations

import importlib
import sys

# Each command lives in its own module; import lazily so `--help` is instant.
COMMANDS = {
    "prepare": ("data_pipeline.prepare", "Ego-Exo4D takes -> prepared scenes"),
    "synth": ("data_pipeline.synth.cli", "write the synthetic kitchens (Ego-Exo4D layout)"),
    "build": ("data_pipeline.builder", "prepared scenes -> TFDS array_record dataset"),
}


def _usage() -> str:
    lines = ["usage: python -m data_pipeline <command> [options]", "", "commands:"]
    lines += [f"  {name:<10}{doc}" for name, (_, doc) in COMMANDS.items()]
    lines += ["", "Run `python -m data_pipeline <command> --help` for a command's options."]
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
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())

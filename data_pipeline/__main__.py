"""Data pipeline commands: `python -m data_pipeline <command> --help`.

prepare   Ego-Exo4D takes (or the synthetic kitchens) -> prepared scenes
synth     write the synthetic kitchens in the Ego-Exo4D layout
build     prepared scenes -> TFDS dataset (array_record) of rectified examples
robot-views   render robot views into prepared synthetic scenes (training frames)
"""

from __future__ import annotations

import sys

from slapjax.cli import dispatch

# Each command lives in its own module; import lazily so `--help` is instant.
COMMANDS = {
    "prepare": ("data_pipeline.prepare", "Ego-Exo4D takes -> prepared scenes"),
    "synth": ("data_pipeline.synth.cli", "write the synthetic kitchens (Ego-Exo4D layout)"),
    "build": ("data_pipeline.builder", "prepared scenes -> TFDS array_record dataset"),
    "robot-views": (
        "data_pipeline.rendered_views",
        "render robot views into prepared synthetic scenes (training frames)",
    ),
}


def main(argv=None) -> int:
    return dispatch("python -m data_pipeline", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())

"""The synthetic kitchens' ground truth: one file, one loader.

`python -m data_pipeline synth` writes `synth_ground_truth.json` beside the
Ego-Exo4D layout (its schema is in `slapjax.sim`'s docstring). Navigation,
evaluation maps and CLIP pretraining all read it through `load`, which
accepts the file itself, the synthetic root (ROOT/egoexo/ holds the file when
`experiments.orchestrate.synthetic_data` made it) or the layout folder.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from slapjax.sim import world

FILE = "synth_ground_truth.json"
SCHEMA_VERSION = 1
DEFAULT_HEAD_HEIGHT = 1.6  # m; when a kitchen records no standing spot


class GroundTruthError(ValueError):
    """The ground-truth file is missing or unreadable; the message names it."""


@dataclasses.dataclass
class GroundTruth:
    path: str
    raw: dict  # the file's JSON
    kitchens: dict  # kitchen key ("<university>/<setting uid>") -> world.Kitchen
    heights: dict  # kitchen key -> mean head height of its takes (m)
    keysteps: dict  # str(step_unique_id) -> {"name", "description", "kind"}


def find(location: str) -> str | None:
    """The ground-truth file at `location` (the file, its folder, or ROOT/egoexo/), or None."""
    location = os.fspath(location)
    if os.path.isfile(location):
        return location
    for path in (os.path.join(location, FILE), os.path.join(location, "egoexo", FILE)):
        if os.path.isfile(path):
            return path
    return None


def read(location: str) -> tuple[str, dict]:
    """(path, JSON) of the ground truth at `location`; GroundTruthError names what is wrong."""
    path = find(location)
    if path is None:
        raise GroundTruthError(
            f"{location}: no {FILE} in it or in its egoexo/ folder; write the synthetic "
            "kitchens with `python -m data_pipeline synth --out ROOT`"
        )
    try:
        with open(path) as f:
            raw = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise GroundTruthError(f"{path}: unreadable ground truth ({e})") from e
    if not isinstance(raw, dict) or raw.get("schema_version") != SCHEMA_VERSION:
        version = raw.get("schema_version") if isinstance(raw, dict) else None
        raise GroundTruthError(f"{path}: schema_version {version!r}, expected {SCHEMA_VERSION}")
    return path, raw


def load(location: str) -> GroundTruth:
    """Every kitchen of the ground truth at `location`, with head heights and keysteps."""
    path, raw = read(location)
    try:
        entries = raw["kitchens"]
        keysteps = dict(raw.get("keysteps", {}))
        kitchens, heights = {}, {}
        for key, entry in entries.items():
            kitchens[key] = world.Kitchen.from_json(key, entry)
            # Standing spots carry the kitchen's mean head height as their z.
            zs = [
                s["stand"][2]
                for s in entry.get("stations", {}).values()
                if len(s.get("stand", [])) > 2
            ]
            heights[key] = float(np.mean(zs)) if zs else DEFAULT_HEAD_HEIGHT
    except (KeyError, TypeError, ValueError) as e:
        raise GroundTruthError(f"{path}: malformed ground truth ({e!r})") from e
    return GroundTruth(path, raw, kitchens, heights, keysteps)

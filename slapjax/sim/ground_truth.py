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
    keysteps: dict  # str(step_unique_id) -> {"name", "description", "kind", "stations"}

    def keystep_stations(self, step_unique_id) -> list[str]:
        """The station kinds keystep `step_unique_id` may be done at (one or two)."""
        entry = self.keysteps[str(step_unique_id)]
        return list(entry.get("stations") or [entry["kind"]])

    def take(self, kitchen: str, take: str) -> dict:
        """The JSON entry of take `take` in kitchen `kitchen`; GroundTruthError names a miss."""
        try:
            return self.raw["kitchens"][kitchen]["takes"][take]
        except KeyError as e:
            raise GroundTruthError(f"{self.path}: no take {take!r} in kitchen {kitchen!r}") from e

    def take_modes(self, kitchen: str, take: str) -> dict[str, list[str]]:
        """{str(step_unique_id): [the stations the take did it at, in order of first visit]}.

        Read from the take's `modes`; files written before it existed give the same
        from the take's segments.
        """
        entry = self.take(kitchen, take)
        if "modes" in entry:
            return {uid: list(stations) for uid, stations in entry["modes"].items()}
        out: dict[str, list[str]] = {}
        for segment in entry.get("segments", []):
            stations = out.setdefault(str(segment["step_unique_id"]), [])
            if segment["station"] not in stations:
                stations.append(segment["station"])
        return out

    def mode_spots(self, kitchen: str, take: str) -> dict[str, np.ndarray]:
        """{str(step_unique_id): [M, 3] standing spots of its modes (x, y, head height)}.

        One row per station of `take_modes`, in the same order: the true centres of a
        task's modes (world frame; z is the take's head height).
        """
        entry = self.take(kitchen, take)
        height = float(entry.get("head_height", self.heights[kitchen]))
        stations = self.kitchens[kitchen].stations
        return {
            uid: np.array([[*stations[name].stand[:2], height] for name in names], np.float64)
            for uid, names in self.take_modes(kitchen, take).items()
        }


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

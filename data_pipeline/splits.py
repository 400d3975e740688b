"""What a build decides before it writes: indices, the seeded splits, the task table.

`make_plan(scenes, seed=..., seen_fraction=..., heldout_fraction=...)` turns
the prepared scenes (`data_pipeline.scene.load_scenes`) into a `Plan` that the
TFDS builder (`data_pipeline.builder`) writes out.

Splits are deterministic given the seed and independent between takes (each
take draws from its own stream keyed by its name), so adding a take leaves
the others' splits unchanged:
  * tasks: round(seen_fraction * n) of a take's n tasks are seen, chosen at
    random; the rest are unseen.
  * images: the take's kept images, ordered by frame index, lose one
    consecutive block of round(heldout_fraction * n) images (at least one when
    the fraction is positive and the take has two or more), starting at a
    random position. n counts the video's frames only: rendered frames
    (`rendered: true`, `data_pipeline.rendered_views`; their indices follow
    every video frame's) are never held out, and the block is the same with
    or without them.

The task table (`Plan.table`, written as tasks.json inside the dataset
folder) is the side table of task texts: {"kitchens": [...],
"takes": [{index, take_name, take_uid, kitchen, kitchen_index, scenario,
pose_source, num_images, heldout_frames: [first, last] frame indices or null,
tasks: [global task indices]}], "tasks": [{index, take_name, take_index,
kitchen, task_id, description, rephrasings, seen, mean (world), sigma}],
plus the split parameters and T ("num_targets"). The builder adds K
("num_modes") and each task's world-frame modes ([{weight, mean, sigma}]).
"""

from __future__ import annotations

import dataclasses
import zlib

import numpy as np
from absl import logging

from data_pipeline.scene import SceneError

# The TFDS dataset's name (the builder class SlapScenes, in snake case).
DATASET_NAME = "slap_scenes"
# The split parameters a config name leaves out.
DEFAULT_SEEN_FRACTION = 0.8
DEFAULT_HELDOUT_FRACTION = 0.1


def _take_rng(seed: int, take_name: str, stream: int) -> np.random.Generator:
    # crc32 rather than hash(): str hashes are salted per process.
    return np.random.default_rng([seed, zlib.crc32(take_name.encode()), stream])


def seen_tasks(num_tasks: int, take_name: str, seed: int, seen_fraction: float) -> np.ndarray:
    """bool [num_tasks]: which of a take's tasks are seen (round(f * n) of them)."""
    num_seen = int(round(seen_fraction * num_tasks))
    order = _take_rng(seed, take_name, 0).permutation(num_tasks)
    seen = np.zeros(num_tasks, bool)
    seen[order[:num_seen]] = True
    return seen


def heldout_block(
    num_images: int, take_name: str, seed: int, heldout_fraction: float
) -> tuple[int, int]:
    """[start, stop) positions of a take's held-out images in frame order."""
    size = int(round(heldout_fraction * num_images))
    if heldout_fraction > 0 and num_images >= 2:
        size = max(size, 1)
    size = min(size, num_images)
    start = int(_take_rng(seed, take_name, 1).integers(0, num_images - size + 1))
    return start, start + size


def config_name(seed: int, seen_fraction: float, heldout_fraction: float) -> str:
    """The TFDS config name: "seed<N>", plus the fractions when they are not the defaults."""
    name = f"seed{seed}"
    if (seen_fraction, heldout_fraction) != (DEFAULT_SEEN_FRACTION, DEFAULT_HELDOUT_FRACTION):

        def pct(x):
            return f"{100 * x:g}".replace(".", "p")

        name += f"_seen{pct(seen_fraction)}_heldout{pct(heldout_fraction)}"
    return name


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything decided before writing: indices, splits and the task table."""

    scenes: list
    kitchens: list[str]
    num_targets: int
    image_size: int
    table: dict
    # Per take (aligned with `scenes`): global task indices, seen flags, block.
    task_indices: list
    seen: list
    blocks: list


def make_plan(
    scenes: list[dict], *, seed: int, seen_fraction: float, heldout_fraction: float
) -> Plan:
    kept = []
    for s in scenes:
        if not s["tasks"] or not s["frames"]:
            # An image with no targets, or a take with no images, trains nothing.
            logging.warning(
                "take %s has %d tasks and %d frames: left out",
                s["take_name"],
                len(s["tasks"]),
                len(s["frames"]),
            )
            continue
        kept.append(s)
    if not kept:
        raise SceneError(["no prepared scene has both frames and tasks"])
    kitchens = sorted({s["kitchen"] for s in kept})
    takes, tasks, task_indices, seen_all, blocks = [], [], [], [], []
    for take_index, s in enumerate(kept):
        seen = seen_tasks(len(s["tasks"]), s["take_name"], seed, seen_fraction)
        # Over the video's frames: rendered frames (`robot-views`) come last and train only.
        num_video = sum(not f.get("rendered", False) for f in s["frames"])
        start, stop = heldout_block(num_video, s["take_name"], seed, heldout_fraction)
        indices = list(range(len(tasks), len(tasks) + len(s["tasks"])))
        for k, t in enumerate(s["tasks"]):
            tasks.append(
                {
                    "index": indices[k],
                    "take_name": s["take_name"],
                    "take_index": take_index,
                    "kitchen": s["kitchen"],
                    "task_id": t["id"],
                    "description": t["description"],
                    "rephrasings": list(t.get("rephrasings", [])),
                    "seen": bool(seen[k]),
                    "mean": [float(v) for v in t["mean"]],
                    "sigma": float(t["sigma"]),
                }
            )
        frames = s["frames"]
        takes.append(
            {
                "index": take_index,
                "take_name": s["take_name"],
                "take_uid": s["take_uid"],
                "kitchen": s["kitchen"],
                "kitchen_index": kitchens.index(s["kitchen"]),
                "scenario": s.get("scenario"),
                "pose_source": s.get("pose_source"),
                "num_images": len(frames),
                "heldout_frames": (
                    [frames[start]["index"], frames[stop - 1]["index"]] if stop > start else None
                ),
                "tasks": indices,
            }
        )
        task_indices.append(indices)
        seen_all.append(seen)
        blocks.append((start, stop))
    num_targets = max(len(s["tasks"]) for s in kept)
    table = {
        "dataset": DATASET_NAME,
        "seed": seed,
        "seen_fraction": seen_fraction,
        "heldout_fraction": heldout_fraction,
        "num_targets": num_targets,
        "image_size": kept[0]["image_size"],
        "kitchens": kitchens,
        "takes": takes,
        "tasks": tasks,
    }
    return Plan(
        kept, kitchens, num_targets, kept[0]["image_size"], table, task_indices, seen_all, blocks
    )

"""The TFDS dataset's file names and schema, and the side table's reader, without TFDS or grain.

The dataset (`python -m data_pipeline build`, data_pipeline/builder.py) is one folder
`TFDS_DIR/slap_scenes/<config>/<version>/` holding TFDS's own files (`DATASET_INFO`,
`FEATURES_FILE`, `METADATA`, the array_record shards) and the task table `TASK_TABLE`
that the builder writes beside them. Its examples have the features `FEATURES` (name ->
dtype, shape and meaning; shapes in the symbols S: image size, T: task slots, K: modes).
The builder writes them, the input pipeline types its batches and metadata columns by
them, and the evaluators check a dataset's columns against them; this module imports
neither TFDS nor grain (nor JAX), so reading a file name or a task table costs nothing.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

# The task table, written by the builder inside the dataset folder (atomically, with it).
TASK_TABLE = "tasks.json"
# TFDS's files in the dataset folder: its info (splits, shard lengths), the features, and
# the builder's metadata (split parameters and sizes, `METADATA_KEYS`).
DATASET_INFO = "dataset_info.json"
FEATURES_FILE = "features.json"
METADATA = "metadata.json"


@dataclasses.dataclass(frozen=True)
class Feature:
    """One feature of an example: numpy dtype (`str` for text), shape and meaning."""

    dtype: type
    shape: tuple[int | str, ...]  # ints, or "S" (image size), "T" (task slots), "K" (modes)
    doc: str

    def resolved_shape(self, sizes: dict[str, int]) -> tuple[int, ...]:
        """The shape with its symbols replaced by `sizes`, e.g. {"S": 224, "T": 9, "K": 3}."""
        return tuple(sizes[d] if isinstance(d, str) else d for d in self.shape)


# Every feature of an example, in the builder's order (its module docstring says more).
FEATURES = {
    "image": Feature(np.uint8, ("S", "S", 3), "JPEG as prepared (S = the scenes' image_size)"),
    "kitchen": Feature(str, (), '"<university>/<physical_setting_uid>"'),
    "kitchen_index": Feature(np.int32, (), 'index into tasks.json "kitchens"'),
    "take_name": Feature(str, (), "the take's name"),
    "take_index": Feature(np.int32, (), 'index into tasks.json "takes"'),
    "frame_index": Feature(np.int32, (), "video frame index within the take"),
    "position": Feature(np.float32, (3,), "camera centre, world frame"),
    "yaw": Feature(np.float32, (), "egocentric frame's yaw (rad)"),
    "heldout": Feature(np.bool_, (), "in the take's held-out consecutive block"),
    "target_mean": Feature(np.float32, ("T", 3), "task region means in this image's ego frame"),
    "target_sigma": Feature(np.float32, ("T",), "task region sigmas"),
    "task_index": Feature(np.int32, ("T",), 'global index into tasks.json "tasks"'),
    "task_seen": Feature(np.bool_, ("T",), "task is in the take's seen split"),
    "task_mask": Feature(np.bool_, ("T",), "real target (False: padding)"),
    "active_target": Feature(np.int32, (), "target slot of the task done in this image, or -1"),
    "target_modes": Feature(
        np.float32, ("T", "K", 5), "per slot and mode: weight, ego mean x, y, z, sigma"
    ),
    "target_mode_mask": Feature(np.bool_, ("T", "K"), "real mode (False: padding)"),
    "still": Feature(np.bool_, (), "the frame is still (True for scenes of still frames only)"),
    "target_heading": Feature(
        np.float32, ("T", 2), "per slot: heading (ego-frame mean yaw, kappa); padding (0, 0)"
    ),
    "target_mode_heading": Feature(
        np.float32, ("T", "K", 2), "per slot and mode: (ego-frame mean yaw, kappa); padding (0, 0)"
    ),
}
# Text features: left out of batches, so a batch can go to a device as is.
STRING_FEATURES = tuple(k for k, f in FEATURES.items() if f.dtype is str)
# The mixture targets: datasets built before mixture regions lack them, and batches have
# them exactly when the dataset does.
MODE_FEATURES = ("target_modes", "target_mode_mask")
# The heading targets (slapjax.headings): datasets from scenes prepared before headings lack
# them, and batches have them exactly when the dataset does.
HEADING_FEATURES = ("target_heading", "target_mode_heading")
# Every feature only some datasets have.
OPTIONAL_FEATURES = MODE_FEATURES + HEADING_FEATURES
# Metadata columns that are not batch fields, with their value in datasets built before them:
# `still` (scenes prepared with `--images still`, or before the flag, hold still frames only).
METADATA_ONLY = {"still": True}
# Columns the input pipeline adds to every batch: the record's position in the dataset
# (-1 for padding) and whether the row is real (False only for evaluation padding).
BATCH_EXTRAS = {"example_index": np.int32, "valid": np.bool_}
# `input_pipeline.example_metadata`'s columns: every feature but the image.
METADATA_COLUMNS = tuple(k for k in FEATURES if k != "image")
# Those every dataset has (the mixture and heading targets are optional).
REQUIRED_COLUMNS = tuple(
    k for k in METADATA_COLUMNS if k not in OPTIONAL_FEATURES and k not in METADATA_ONLY
)
# The builder's TFDS metadata (METADATA): split parameters, sizes and the table's file name.
METADATA_KEYS = (
    "seed",
    "seen_fraction",
    "heldout_fraction",
    "num_targets",
    "num_modes",
    "image_size",
    "num_kitchens",
    "num_takes",
    "num_tasks",
    "task_table",
    "images",
    "num_still_images",
)


def dataset_dir(data_dir) -> pathlib.Path:
    """The dataset folder for `data_dir`: that folder, or the one build below it.

    Accepts the folder holding dataset_info.json, or any folder above exactly one
    (e.g. the TFDS_DIR given to `build --out`).
    """
    path = pathlib.Path(data_dir)
    if (path / DATASET_INFO).is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(
            f"{path}: no such folder (expected a TFDS dataset from `python -m data_pipeline build`)"
        )
    # Builds in progress live in "incomplete.*" (TFDS) and ".rebuild-*" (an
    # overwrite) folders until renamed into place; never read those.
    found = sorted(
        p.parent
        for p in path.glob(f"**/{DATASET_INFO}")
        if not any(
            part.startswith(("incomplete", ".")) or part.endswith(".replaced")
            for part in p.relative_to(path).parts
        )
    )
    if not found:
        raise FileNotFoundError(
            f"{path}: no TFDS dataset below it (no {DATASET_INFO}); build one with "
            "`python -m data_pipeline build`"
        )
    if len(found) > 1:
        raise ValueError(
            f"{path}: holds {len(found)} datasets ({', '.join(map(str, found))}); "
            "pass the one to use"
        )
    return found[0]


def load_task_table(data_dir) -> dict:
    """tasks.json of the dataset: {"kitchens", "takes", "tasks", "num_targets", split params}."""
    path = dataset_dir(data_dir) / TASK_TABLE
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FileNotFoundError(f"{path}: unreadable task table: {e}") from e

"""Writing takes in the Ego-Exo4D on-disk layout.

This module is the inverse of the reader (`data_pipeline.egoexo`): it writes
what `../shared/specs/egoexo4d-format.md` describes, so that the tests and the
synthetic kitchens produce data the real reader reads unchanged.

The interface (owned by the reader's author; the synthetic kitchens call it):

    spec = TakeSpec(...)            # one take: video frames, trajectory, keysteps
    write_dataset(root, [spec, ...], rephrasings=None)

Conventions of a `TakeSpec`:
  * `frames` are the upright RGB video frames (uint8 [N, H, W, 3]) written as
    `takes/<take_name>/frame_aligned_videos/<aria_id>_214-1.mp4` at `fps`.
  * `frame_device_time_ns[i]` is the Aria device clock (capture timestamp) of
    video frame i; it is written to the capture's timesync.csv in the rows
    `timesync_start_idx + 1 + i`.
  * The trajectory is sampled at its own rate on the same device clock:
    `traj_time_us` [M] (int), `T_world_device` [M, 4, 4], and
    `velocity_device` [M, 3] (m/s, in the device frame).
  * `T_device_rgb` [4, 4] is written to `trajectory/online_calibration.jsonl`
    for the label "camera-rgb" when given (None: no calibration file).
  * `segments` are keystep segments with times in seconds relative to the
    take's first video frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Segment:
    start_time: float
    end_time: float
    step_unique_id: int
    step_id: int
    step_name: str
    step_description: str
    is_essential: bool = True


@dataclasses.dataclass
class TakeSpec:
    take_name: str  # e.g. "synth_k03_2"; capture name = take_name minus "_<idx>"
    take_uid: str
    university_name: str  # kitchen = (university_name, physical_setting_uid)
    physical_setting_uid: int
    task_name: str  # scenario, e.g. "Cooking Noodles"
    frames: np.ndarray  # uint8 [N, H, W, 3], upright
    fps: float
    frame_device_time_ns: np.ndarray  # int64 [N]
    traj_time_us: np.ndarray  # int64 [M]
    T_world_device: np.ndarray  # float64 [M, 4, 4]
    velocity_device: np.ndarray  # float64 [M, 3]
    segments: list[Segment]
    T_device_rgb: np.ndarray | None = None
    aria_id: str = "aria01"
    split: str = "train"  # which keystep file: "train" or "val"
    parent_task_name: str = "Cooking"

"""What a live demonstration sends the adapter: frames and task events, in time order.

A stream (e.g. `data_pipeline.stream`, which replays a recorded take) starts with one
`StreamStart`, then sends `Frame`s and `TaskEvent`s in the order they happen, and ends
with `StreamEnd`. Times are seconds since the stream started (a frame's video time).

Every frame carries its pose and speed, so that the still-frame rule (`stills.StillRule`)
can run on all of them; only some carry an image (a camera sampled below the pose rate).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class StreamStart:
    take: str  # a name for the demonstration (the take's name when replayed)
    fps: float  # frames per second of `Frame.index`


@dataclasses.dataclass(frozen=True)
class Frame:
    index: int  # frame number since the start (time_s = index / fps)
    time_s: float
    position: np.ndarray | None  # [3] camera position, world frame (None: no pose)
    yaw: float  # heading of the egocentric frame (geometry.ego_frame)
    speed: float  # device speed, m/s (the still rule compares it to a threshold)
    image: np.ndarray | None = None  # [S, S, 3] uint8 at the run's image size, or None


@dataclasses.dataclass(frozen=True)
class TaskEvent:
    kind: str  # "start" | "end": one segment of the task started or ended
    task_id: str  # the same id for every segment of one task
    text: str  # the task's description
    time_s: float  # the segment's start or end time as annotated


@dataclasses.dataclass(frozen=True)
class StreamEnd:
    time_s: float


KINDS = ("start", "end")

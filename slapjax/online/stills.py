"""Task regions fitted from a stream of poses: prepare's still-frame rule and region fit.

`data_pipeline.take_to_scene` fits each task from a whole take: a frame is still when it
has a pose and its speed is below `velocity_threshold`; a task's region is
`regions.fit_region` of the positions of *all* still frames (not only the kept ones) whose
time t = index / fps lies in one of its segments, start <= t <= end (start clipped at 0);
a task with fewer than `min_still_frames` such frames gets no region. Images are kept for
the still frames whose index is a multiple of the stride (round(fps / sample_fps)).

`TaskRegions` applies the same rule to what has streamed so far: after the last segment of
a task has ended, its region equals the one prepare fits from the whole take.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from slapjax import regions


@dataclasses.dataclass(frozen=True)
class StillRule:
    """prepare's defaults (`PrepareOptions`): 0.1 m/s, 10 still frames, 2 images per second."""

    velocity_threshold: float = 0.1
    min_still_frames: int = 10
    sample_fps: float = 2.0
    frame_stride: int = 0  # 0: round(fps / sample_fps), at least 1

    def stride(self, fps: float) -> int:
        if self.frame_stride:
            return int(self.frame_stride)
        return max(1, int(round(fps / self.sample_fps)))

    def still(self, position, speed) -> bool:
        return position is not None and float(speed) < self.velocity_threshold


class TaskRegions:
    """The poses seen so far and each task's segments; `fit(task_id)` its region now."""

    def __init__(self, rule: StillRule):
        self.rule = rule
        self.times: list[float] = []  # still frames only
        self.positions: list[np.ndarray] = []
        self.segments: dict[str, list[list[float]]] = {}  # task id -> closed [start, end]
        self.open: dict[str, float] = {}  # task id -> start of its open segment

    def add_pose(self, time_s: float, position, speed) -> bool:
        """Records a frame's pose; True when the frame is still."""
        if not self.rule.still(position, speed):
            return False
        self.times.append(float(time_s))
        self.positions.append(np.asarray(position, np.float64).reshape(3))
        return True

    def start(self, task_id: str, time_s: float) -> None:
        self.open[task_id] = float(time_s)

    def end(self, task_id: str, time_s: float) -> None:
        """Closes the task's open segment (a segment ended without a start began at 0)."""
        start = self.open.pop(task_id, 0.0)
        self.segments.setdefault(task_id, []).append([max(0.0, start), float(time_s)])

    def still_count(self, task_id: str) -> int:
        return int(self._inside(task_id).sum())

    def _inside(self, task_id: str) -> np.ndarray:
        times = np.asarray(self.times, np.float64)
        inside = np.zeros(len(times), bool)
        for s, e in self.segments.get(task_id, ()):
            inside |= (times >= s) & (times <= e)
        return inside

    def fit(self, task_id: str) -> regions.Region | None:
        """The task's region from its closed segments' still frames; None below the minimum."""
        inside = self._inside(task_id)
        if int(inside.sum()) < max(1, self.rule.min_still_frames):
            return None
        return regions.fit_region(np.stack(self.positions)[inside])

    def state(self) -> dict:
        return {
            "times": list(self.times),
            "positions": [p.tolist() for p in self.positions],
            "segments": self.segments,
            "open": self.open,
        }

    def load(self, state: dict) -> None:
        self.times = [float(t) for t in state["times"]]
        self.positions = [np.asarray(p, np.float64) for p in state["positions"]]
        self.segments = {k: [list(map(float, s)) for s in v] for k, v in state["segments"].items()}
        self.open = {k: float(v) for k, v in state["open"].items()}

"""The adapter's budgets and rules; the defaults are `experiments/online.py`'s."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class AdapterConfig:
    steps_per_update: int = 40  # optimizer steps each time a task's segment ends
    final_steps: int = 40  # steps of the last update, when the stream ends (0: none)
    batch_size: int = 48  # images per step (every fitted task of each image is a pair)
    replay_fraction: float = 0.9  # share of each batch drawn from the replay buffer
    replay_size: int = 1024  # training records of the run kept for replay (0: no replay)
    lr: float = 2e-4  # head learning rate (constant; E_V at vision_lr_mult x)
    vision_lr_mult: float = 0.1
    weight_decay: float = 0.05
    train_vision: bool = False  # True: E_V trains too, as finetune_all
    recent_frames: int = 512  # kept frames (images, embeddings, poses) remembered
    max_tasks: int = 0  # task slots per image (the newest fitted tasks); 0: the dataset's
    max_stream_tasks: int = 64  # distinct tasks one stream may teach
    velocity_threshold: float = 0.1  # prepare's still-frame rule (m/s)
    min_still_frames: int = 10  # still frames a task needs for a region
    sample_fps: float = 2.0  # images kept per second of still video
    frame_stride: int = 0  # prepare's --frame-stride (0: round(fps / sample_fps))
    seed: int = 0

    def check(self) -> None:
        """ValueError naming the field when a budget is out of range."""
        for name in ("steps_per_update", "batch_size", "recent_frames"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"online.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("final_steps", "replay_size", "min_still_frames", "frame_stride", "max_tasks"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"online.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.replay_fraction <= 1.0:
            raise ValueError(
                f"online.replay_fraction must be in [0, 1], got {self.replay_fraction}"
            )
        for name in ("lr", "velocity_threshold", "sample_fps"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"online.{name} must be > 0, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, d) -> AdapterConfig:
        """From a mapping (e.g. the `online` ConfigDict); unknown keys are refused by name."""
        d = dict(d)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"online: unknown fields {unknown}; known: {sorted(names)}")
        config = cls(**d)
        config.check()
        return config

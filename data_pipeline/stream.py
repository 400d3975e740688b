"""One recorded take replayed as a live stream of observations (`slapjax.online.events`).

    for obs in take_stream(root, "synth_k10_0", image_size=64):
        adapter.observe(obs)            # StreamStart, Frame, TaskEvent, ..., StreamEnd

It reads what `take_to_scene.prepare_take` reads (takes.json, the keystep annotations,
timesync, the MPS closed-loop trajectory, the online calibration, the RGB video) and takes
every frame's pose from prepare's own `take_to_scene.take_poses`: the nearest trajectory
sample, composed with the RGB camera's calibration, as the egocentric frame (position, yaw),
the device speed, and "no pose" past the trajectory's gap. Every video frame is sent with
its pose and speed (the still-frame rule needs them all); frames on the image stride
(`options.stride(fps)`) also carry their image, resized as prepare resizes it. A keystep
segment is sent as a `TaskEvent` "start" before the first frame at or after its start and
"end" before the first frame after its end (the rest at the end of the video), its text the
task's description as prepare names it (`take_to_scene.segments_by_task`). `pace` replays
in real time (1.0), faster, or (None) as fast as it can be read.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_pipeline import egoexo
from data_pipeline import egoexo_layout as layout
from data_pipeline.take_to_scene import (
    PrepareOptions,
    choose_video,
    clip_resize,
    segments_by_task,
    take_poses,
)
from slapjax.online import events


def find_take(root, take_name: str) -> tuple[egoexo.Take, egoexo.KeystepRecord]:
    """The take named `take_name` of the download `root` and its keystep annotation.

    Annotations are matched to takes.json by take_uid, then by name, as prepare does.
    Raises `egoexo.EgoExoError` naming the file when either is missing.
    """
    root = Path(root)
    records = {r["take_name"]: r for r in egoexo.read_takes_json(root)}
    if take_name not in records:
        raise egoexo.EgoExoError(root / layout.TAKES_JSON, f"no take named {take_name!r}")
    take = egoexo.parse_take(root, records[take_name])
    found = None
    for rel in layout.KEYSTEP_FILES.values():
        path = root / rel
        if not path.exists():
            continue
        for uid, rec in egoexo.read_keysteps(path).items():
            if uid == take.take_uid or rec.take_name == take_name:
                if found is None:
                    found = rec
                else:
                    found.segments.extend(rec.segments)
    if found is None:
        raise egoexo.EgoExoError(root / "annotations", f"no keystep annotation for {take_name}")
    return take, found


def _task_events(keysteps: egoexo.KeystepRecord) -> list[events.TaskEvent]:
    """Start and end events of every segment, by time; a task's text is prepare's."""
    segments = sorted(egoexo.parse_segments(keysteps), key=lambda s: (s.start_time, s.end_time))
    names = {uid: segs[0].step_name for uid, segs in segments_by_task(segments).items()}
    out = []
    for s in segments:
        uid, text = str(s.step_unique_id), names[s.step_unique_id]
        out.append(events.TaskEvent("start", uid, text, float(s.start_time)))
        out.append(events.TaskEvent("end", uid, text, float(s.end_time)))
    return sorted(out, key=lambda e: (e.time_s, e.kind == "start"))


def take_stream(
    root,
    take_name: str,
    image_size: int,
    options: PrepareOptions | None = None,
    pace: float | None = None,
) -> Iterator:
    """The observations of one take (module docstring); `pace` None: as fast as possible.

    `options` (default: prepare's) give the still rule's image stride and the video copy.
    """
    options = options or PrepareOptions()
    take, keysteps = find_take(root, take_name)
    poses = take_poses(take)
    position, yaw, speed, has_pose = poses.position, poses.yaw, poses.speed, poses.has_pose
    pending = _task_events(keysteps)
    t0 = time.perf_counter()

    def wait_until(t: float) -> None:
        if pace:
            delay = t / pace - (time.perf_counter() - t0)
            if delay > 0:
                time.sleep(delay)

    with egoexo.RgbVideo(choose_video(take, options)) as video:
        fps = video.fps
        stride = options.stride(fps)
        yield events.StreamStart(take.take_name, fps)
        k = 0
        last = 0.0
        for i, frame in video.frames():
            if i >= len(has_pose):
                break
            t = i / fps
            last = t
            while k < len(pending) and (
                pending[k].time_s < t if pending[k].kind == "end" else pending[k].time_s <= t
            ):
                yield pending[k]
                k += 1
            wait_until(t)
            pose = bool(has_pose[i])
            image = None
            if i % stride == 0:
                image = np.asarray(clip_resize(egoexo.frame_image(frame), image_size), np.uint8)
            yield events.Frame(
                index=i,
                time_s=t,
                position=position[i].copy() if pose else None,
                yaw=float(yaw[i]),
                speed=float(speed[i]),
                image=image,
            )
        yield from pending[k:]
        yield events.StreamEnd(last)

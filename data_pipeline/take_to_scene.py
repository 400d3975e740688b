"""One Ego-Exo4D take -> one prepared scene (`data_pipeline.scene`).

`prepare_take(root, take, keysteps, out_dir, options)` reads the take's
capture timesync.csv, MPS closed-loop trajectory and online calibration and
its frame-aligned Aria RGB video (`data_pipeline.egoexo` explains the time
alignment and the camera orientation), keeps the still frames, fits one region
per task (`slapjax.regions.fit_region`; docs/conventions.md, "Regions") and
writes `out_dir/scenes/<take_name>/` = `scene.json` + `frames/<index:06d>.jpg`.

Frames. A frame is still when the device speed (the norm of the trajectory's
device-frame velocity at the frame's nearest trajectory sample) is below
`velocity_threshold` m/s. Frames without a pose (no trajectory sample
within max(50 ms, the trajectory's sampling interval), or no timesync time)
are never still. The kept frames are the frames whose video index is a
multiple of the stride (`frame_stride`, or round(fps / `sample_fps`),
default 2 frames per second, at least 1) among the still frames (`images`
"still", the default and the paper's images) or among every frame with a pose,
moving or not (`images` "all": the walking views between stations, what a
robot sees; each such frame also records `still`). Images are resized as CLIP
preprocesses: the shorter side to `image_size` (bicubic), then a centre
crop to a square.

Tasks. Keystep segments are grouped by `step_unique_id`; all their segments
are pooled. Segments are clipped to the video, [0, num_frames / fps]; a frame
at time t = index / fps is in a segment when start <= t <= end. A task's
region is fitted to the camera positions of *all* still frames in its
segments, before sub-sampling (whichever `images`: the regions and modes
never change with it); a task with fewer than `min_still_frames`
such frames is dropped (listed in `dropped_tasks`). The same frames are also
fitted as a mixture (`slapjax.regions.fit_modes`, the task's `modes`): each
segment's still frames are one visit (a frame inside two of the task's
overlapping segments counts once, for the segment that starts first; a
segment with no still frame is no visit); visits whose centres lie within
`mode_radius` m of each other on the ground plane are one mode, fitted as
the single region is, weighing its share of the frames; past `max_modes`
the lightest mode is merged into the nearest. The single region (`mean`,
`sigma`) is unchanged by this. The task's facing (`heading`: a von Mises mean
yaw and concentration, `slapjax.headings.fit`; docs/conventions.md,
"Headings") is fitted to the egocentric yaw of the same still frames, and
each mode's to the yaw of its visits' still frames. The description is the
keystep name; its rephrasings are the distinct annotator descriptions of its
segments followed by the rephrasings table's entries for the description
(a JSON object: description -> list of strings).

A scene is written to a temporary folder and renamed into place, so a failed
take never leaves a partial scene (nor the output folders it had to create); a
scene from an earlier run is replaced only on success.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from data_pipeline import egoexo
from data_pipeline import egoexo_layout as layout
from data_pipeline.scene import POSE_DEVICE, POSE_RGB, SCENE_FILE, SCENES_DIR, missing_folders
from slapjax import geometry, headings
from slapjax import regions_np as regions

VIDEOS = ("auto", "full", "448")
# Which frames become images (`--images`): the still ones (the paper's), or every posed one.
IMAGES = ("still", "all")


@dataclasses.dataclass(frozen=True)
class PrepareOptions:
    """Every option of `python -m data_pipeline prepare`, with the command's defaults."""

    image_size: int = 224
    frame_stride: int | None = None  # None: from sample_fps
    sample_fps: float = 2.0
    min_still_frames: int = 10
    velocity_threshold: float = 0.1  # m/s
    video: str = "auto"  # "auto": the 448 px copy when present and enough, "full", "448"
    scenario_filter: str | None = None  # keep takes whose scenario contains it (any case)
    rephrasings: str | os.PathLike | None = None  # JSON: description -> [rephrasings]
    jobs: int = 1  # takes prepared at once, each in its own process
    shard: tuple[int, int] = (1, 1)  # (i, n): only the takes i, i + n, i + 2n, ... (1-based)
    mode_radius: float = regions.MODE_RADIUS  # m: visits closer than this are one mode
    max_modes: int = regions.MAX_MODES  # modes per task, at most
    images: str = "still"  # "still": still frames only; "all": every frame with a pose

    def stride(self, fps: float) -> int:
        if self.frame_stride is not None:
            return self.frame_stride
        return max(1, int(round(fps / self.sample_fps)))

    def check(self) -> None:
        """Raises ValueError naming the command's flags when an option is out of range."""
        if self.image_size <= 0 or (self.frame_stride is not None and self.frame_stride <= 0):
            raise ValueError("--image-size and --frame-stride must be positive")
        if self.sample_fps <= 0 or self.min_still_frames < 0 or self.velocity_threshold <= 0:
            raise ValueError(
                "--sample-fps, --velocity-threshold must be positive, "
                "--min-still-frames non-negative"
            )
        if self.images not in IMAGES:
            raise ValueError(f"--images must be one of {', '.join(IMAGES)}, got {self.images!r}")
        if self.video not in VIDEOS:
            raise ValueError(f"--video must be one of {', '.join(VIDEOS)}, got {self.video!r}")
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ValueError(f"--jobs must be a positive integer, got {self.jobs!r}")
        i, n = self.shard
        if not 1 <= i <= n:
            raise ValueError(f"--shard {i}/{n}: need 1 <= i <= n")
        radius = self.mode_radius
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not radius >= 0:
            raise ValueError(f"--mode-radius must be a number >= 0 (metres), got {radius!r}")
        if not math.isfinite(radius):
            raise ValueError(f"--mode-radius must be finite, got {radius!r}")
        m = self.max_modes
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"--max-modes must be a positive integer, got {m!r}")


def clip_resize(image: Image.Image, size: int) -> Image.Image:
    """CLIP's preprocessing geometry: shorter side to `size` (bicubic), centre crop."""
    w, h = image.size
    scale = size / min(w, h)
    nw, nh = max(size, round(w * scale)), max(size, round(h * scale))
    image = image.resize((nw, nh), Image.BICUBIC)
    left, top = (nw - size) // 2, (nh - size) // 2
    return image.crop((left, top, left + size, top + size))


def _rel(path: Path, root: Path) -> str:
    try:
        return str(path.relative_to(root))
    except ValueError:
        return str(path)


@dataclasses.dataclass(frozen=True)
class TakePoses:
    """The pose of every timesync frame of a take (`take_poses`); N = its timesync rows."""

    position: np.ndarray  # [N, 3] the RGB camera's egocentric frame: origin (m, world)
    yaw: np.ndarray  # [N] and yaw (rad)
    speed: np.ndarray  # [N] device speed (m/s) at the nearest trajectory sample
    has_pose: np.ndarray  # [N] bool: a trajectory sample within `trajectory.max_gap_s()`
    device_ns: np.ndarray  # [N] the frames' device times (ns), NaN where timesync has none
    trajectory: egoexo.Trajectory
    calibration: egoexo.RgbCalibration | None  # None: poses of the device, not the camera
    trajectory_path: Path
    timesync_path: Path
    aria_id: str

    def check(self) -> None:
        """Raises `egoexo.EgoExoError` when no frame has a time, or none has a pose."""
        device_ns, traj = self.device_ns, self.trajectory
        if not np.isfinite(device_ns).any():
            raise egoexo.EgoExoError(
                self.timesync_path, f"no {self.aria_id} RGB times in the take's rows"
            )
        if not self.has_pose.any():
            span = np.nanmin(device_ns) * 1e-9, np.nanmax(device_ns) * 1e-9
            raise egoexo.EgoExoError(
                self.trajectory_path,
                f"no video frame has a pose: frames are at device time "
                f"{span[0]:.3f}..{span[1]:.3f} s, the trajectory covers "
                f"{traj.time_us[0] * 1e-6:.3f}..{traj.time_us[-1] * 1e-6:.3f} s",
            )


def take_poses(take: egoexo.Take) -> TakePoses:
    """Every timesync frame's pose (module docstring, "Frames"), from the take's timesync, MPS
    closed-loop trajectory (the take's, else the capture's) and online calibration.

    The nearest trajectory sample's device pose, composed with the RGB camera's calibration
    when there is one, as the egocentric frame; frames without a pose are only marked
    (`has_pose`): `TakePoses.check` raises when there are none.
    """
    calib = egoexo.read_rgb_calibration(take.take_dir / layout.ONLINE_CALIBRATION)
    traj_path = take.take_dir / layout.TRAJECTORY_CSV
    if not traj_path.exists() and (take.capture_dir / layout.TRAJECTORY_CSV).exists():
        traj_path = take.capture_dir / layout.TRAJECTORY_CSV  # capture-level MPS, same clock
    traj = egoexo.read_closed_loop_trajectory(traj_path)
    timesync_path = take.capture_dir / layout.TIMESYNC_CSV
    device_ns = egoexo.read_frame_device_times(
        timesync_path, take.aria_id, take.timesync_start_idx, take.timesync_end_idx
    )
    offset_ns = calib.time_offset_ns if calib else 0
    nearest, gap = traj.nearest((device_ns - offset_ns) / 1e3)
    T_world_cam = traj.T_world_device[nearest]
    if calib is not None:
        T_world_cam = geometry.compose(T_world_cam, calib.T_device_rgb)
    position, yaw = geometry.ego_frame(
        T_world_cam, egoexo.UPRIGHT_IMAGE_UP if calib else egoexo.DEVICE_IMAGE_UP
    )
    return TakePoses(
        position=position,
        yaw=yaw,
        speed=np.linalg.norm(traj.velocity_device[nearest], axis=-1),
        has_pose=gap <= traj.max_gap_s(),
        device_ns=device_ns,
        trajectory=traj,
        calibration=calib,
        trajectory_path=traj_path,
        timesync_path=timesync_path,
        aria_id=take.aria_id,
    )


def choose_video(take: egoexo.Take, options: PrepareOptions) -> Path:
    """The RGB video `options.video` names; "auto": the 448 px copy when it exists and
    `options.image_size` <= 448 (it loses nothing then and decodes ~10x faster), else the full."""
    which = options.video
    if which == "auto":
        small = options.image_size <= 448 and take.video_path("448").exists()
        which = "448" if small else "full"
    return take.video_path(which)


def segments_by_task(segments) -> dict[int, list[egoexo.KeystepSegment]]:
    """step_unique_id -> its segments by (start, end), the tasks by first start; a task's
    description is its first segment's `step_name`."""
    by_id: dict[int, list[egoexo.KeystepSegment]] = {}
    for seg in sorted(segments, key=lambda s: (s.start_time, s.end_time)):
        by_id.setdefault(seg.step_unique_id, []).append(seg)
    return by_id


def prepare_take(
    root,
    take: egoexo.Take,
    keysteps: egoexo.KeystepRecord,
    out_dir,
    options: PrepareOptions = PrepareOptions(),
    rephrasings: dict[str, list[str]] | None = None,
    warn=lambda line: None,
) -> dict:
    """Prepares one take into `out_dir/scenes/<take_name>/`; returns the scene dict.

    Raises `egoexo.EgoExoError` for bad input; then nothing is left behind.
    """
    root = Path(root)
    segments = egoexo.parse_segments(keysteps)

    poses = take_poses(take)
    poses.check()
    calib, traj, device_ns = poses.calibration, poses.trajectory, poses.device_ns
    traj_path, timesync_path = poses.trajectory_path, poses.timesync_path
    position, yaw, speed, has_pose = poses.position, poses.yaw, poses.speed, poses.has_pose
    still = has_pose & (speed < options.velocity_threshold)
    every = options.images == "all"
    # The frames that may become images; the regions are fitted to `still` either way.
    imaged = has_pose if every else still

    scenes_dir = Path(out_dir) / SCENES_DIR
    created = missing_folders(scenes_dir)  # removed again, if still empty, when the take fails
    tmp = None
    try:
        scenes_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{take.take_name}.", suffix=".tmp", dir=scenes_dir))
        # Decode once: save the sub-sampled frames that may be images, count the frames.
        (tmp / "frames").mkdir()
        video_path = choose_video(take, options)
        with egoexo.RgbVideo(video_path) as video:
            fps = video.fps
            stride = options.stride(fps)
            num_video = 0
            for i, frame in video.frames():
                num_video += 1
                if i < len(imaged) and imaged[i] and i % stride == 0:
                    clip_resize(egoexo.frame_image(frame), options.image_size).save(
                        tmp / "frames" / f"{i:06d}.jpg", quality=95
                    )
        n = min(num_video, len(device_ns))
        if num_video != len(device_ns):
            warn(
                f"{video_path}: {num_video} video frames, {len(device_ns)} timesync rows; "
                f"using the first {n}"
            )
        # Say which file lacks what: a frame's time (timesync) or a pose near it (trajectory).
        no_time = ~np.isfinite(device_ns[:n])
        no_sample = ~has_pose[:n] & ~no_time
        if no_time.any():
            warn(
                f"{timesync_path}: {int(no_time.sum())} of {n} frames have no time in column "
                f"{egoexo.timesync_column(take.aria_id)!r} (empty or NaN cells, first at row "
                f"{take.timesync_start_idx + 1 + int(np.argmax(no_time))}), so no pose"
            )
        if no_sample.any():
            warn(
                f"{traj_path}: {int(no_sample.sum())} of {n} frames have no pose (no sample "
                f"within {traj.max_gap_s() * 1e3:.0f} ms of their time)"
            )
        still, imaged, position, yaw = still[:n], imaged[:n], position[:n], yaw[:n]
        kept = np.flatnonzero(imaged & (np.arange(n) % stride == 0))

        tasks, dropped = _tasks(segments, still, kept, fps, position, yaw, options, rephrasings)
        frame_task = _frame_tasks(tasks, kept, fps)
        frames = [
            {
                "index": int(i),
                "time_s": i / fps,
                "file": f"frames/{i:06d}.jpg",
                "position": [float(v) for v in position[i]],
                "yaw": float(yaw[i]),
                "speed": float(speed[i]),
                # Only with --images all: a still-only scene stays byte for byte as before.
                **({"still": bool(still[i])} if every else {}),
                "task": frame_task.get(int(i)),
            }
            for i in kept
        ]
        scene = {
            "take_name": take.take_name,
            "take_uid": take.take_uid,
            "kitchen": take.kitchen,
            "university": take.university_name,
            "physical_setting_uid": take.physical_setting_uid,
            "scenario": take.task_name or keysteps.scenario,
            "fps": fps,
            "pose_source": POSE_RGB if calib else POSE_DEVICE,
            "image_size": options.image_size,
            "aria_id": take.aria_id,
            "source": {
                "video": _rel(video_path, root),
                "trajectory": _rel(traj_path, root),
                "calibration": _rel(calib.path, root) if calib else None,
                "timesync": _rel(timesync_path, root),
            },
            "frames": frames,
            "tasks": tasks,
            "dropped_tasks": dropped,
            "stats": {
                "video_frames": num_video,
                "timesync_frames": len(device_ns),
                "frames": n,
                "frames_without_pose": int((~has_pose[:n]).sum()),
                "still_frames": int(still.sum()),
                "kept_frames": len(frames),
                "frame_stride": stride,
                "velocity_threshold": options.velocity_threshold,
                "min_still_frames": options.min_still_frames,
                **({"images": options.images} if every else {}),
            },
        }
        (tmp / SCENE_FILE).write_text(json.dumps(scene, indent=1))
        _move_into_place(tmp, scenes_dir / take.take_name)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        for folder in created:  # deepest first
            try:
                folder.rmdir()
            except FileNotFoundError:  # its own mkdir failed
                continue
            except OSError:  # not empty: another take's scene is in it
                break
        raise
    return scene


def _tasks(segments, still, kept, fps, position, yaw, options, rephrasings):
    """(kept task dicts, dropped task dicts), one per step_unique_id, by first start."""
    duration = len(still) / fps
    by_id = segments_by_task(segments)
    times = np.arange(len(still)) / fps
    tasks, dropped = [], []
    for uid, segs in by_id.items():
        description = segs[0].step_name
        clipped = [
            [max(0.0, s.start_time), min(s.end_time, duration)]
            for s in segs
            if min(s.end_time, duration) >= max(0.0, s.start_time)
        ]
        inside = np.zeros(len(still), bool)
        for s, e in clipped:
            inside |= (times >= s) & (times <= e)
        fit = inside & still
        count = int(fit.sum())
        if count < options.min_still_frames:
            reason = (
                "all segments are outside the video"
                if not clipped
                else f"{count} still frames (< --min-still-frames {options.min_still_frames})"
            )
            dropped.append(
                {"id": str(uid), "description": description, "reason": reason,
                 "num_still_frames": count}
            )  # fmt: skip
            continue
        region = regions.fit_region(position[fit])
        tasks.append(
            {
                "id": str(uid),
                "description": description,
                "rephrasings": _rephrasings(description, segs, rephrasings),
                "mean": [float(v) for v in region.mean],
                "sigma": float(region.sigma),
                "heading": headings.to_json(*headings.fit(yaw[fit])),
                "frames": [int(i) for i in kept if inside[i]],
                "num_still_frames": count,
                "segments": clipped,
                "modes": _modes(clipped, times, still, position, yaw, options),
            }
        )
    return tasks, dropped


def _modes(clipped, times, still, position, yaw, options) -> list[dict]:
    """The task's modes (scene.json `modes`): one visit per segment with a still frame.

    A still frame inside several of the segments belongs to the first (they come by start), so
    the visits share out exactly the frames the single region is fitted to. A mode's heading
    is fitted to the yaw of its visits' frames.
    """
    free = still.copy()
    visits, visit_yaws, visit_segments = [], [], []
    for s, e in clipped:
        mine = free & (times >= s) & (times <= e)
        free &= ~mine
        if mine.any():
            visits.append(position[mine])
            visit_yaws.append(yaw[mine])
            visit_segments.append([s, e])
    fitted = regions.fit_modes(visits, radius=options.mode_radius, max_modes=options.max_modes)
    return [
        dict(
            mode.to_json(),
            heading=headings.to_json(
                *headings.fit(np.concatenate([visit_yaws[v] for v in mode.visits]))
            ),
            segments=[visit_segments[v] for v in mode.visits],
        )
        for mode in fitted
    ]


def _rephrasings(description, segs, table) -> list[str]:
    """Distinct annotator descriptions, then the table's entries; never the description."""
    out, seen = [], {description.strip().lower()}
    for text in [s.step_description for s in segs] + list((table or {}).get(description, [])):
        key = text.strip().lower()
        if key and key not in seen:
            seen.add(key)
            out.append(text.strip())
    return out


def _frame_tasks(tasks, kept, fps) -> dict[int, str]:
    """Kept frame index -> id of the task whose segment covers it, earliest start first."""
    spans = sorted((s, e, t["id"]) for t in tasks for s, e in t["segments"])
    out = {}
    for i in kept:
        t = i / fps
        for s, e, tid in spans:
            if s <= t <= e:
                out[int(i)] = tid
                break
    return out


def _move_into_place(tmp: Path, final: Path) -> None:
    """Renames the finished temporary scene over `final` (replacing an older one)."""
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(old)
    tmp.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)

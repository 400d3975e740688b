"""Ego-Exo4D takes (or the synthetic kitchens) -> prepared scenes.

    python -m data_pipeline prepare --root EGOEXO_ROOT --out DATA_DIR \\
        [--scenario-filter cooking] [--takes NAME ...] [--rephrasings FILE] \\
        [--image-size 224] [--frame-stride N | --sample-fps F] \\
        [--min-still-frames 10] [--velocity-threshold 0.1] [--video auto|full|448]

For every selected take with keystep annotations it reads takes.json, the
keystep train/val files, the capture's timesync.csv, the take's MPS
closed-loop trajectory and online calibration, and its frame-aligned Aria RGB
video (`data_pipeline.egoexo` explains the time alignment and the camera
orientation), keeps the still frames, fits one region per task
(`slapjax.regions.fit_region`, ../shared/DESIGN.md) and writes
`DATA_DIR/scenes/<take_name>/` = `scene.json` + `frames/<index:06d>.jpg`.

Frames. A frame is still when the device speed (the norm of the trajectory's
device-frame velocity at the frame's nearest trajectory sample) is below
`--velocity-threshold` m/s. Frames without a pose (no trajectory sample
within max(50 ms, the trajectory's sampling interval), or no timesync time)
are never still. The kept frames are the still frames whose video index is a
multiple of the stride (`--frame-stride`, or round(fps / `--sample-fps`),
default 2 frames per second, at least 1). Images are resized as CLIP
preprocesses: the shorter side to `--image-size` (bicubic), then a centre
crop to a square.

Tasks. Keystep segments are grouped by `step_unique_id`; all their segments
are pooled. Segments are clipped to the video, [0, num_frames / fps]; a frame
at time t = index / fps is in a segment when start <= t <= end. A task's
region is fitted to the camera positions of *all* still frames in its
segments, before sub-sampling; a task with fewer than `--min-still-frames`
such frames is dropped (listed in `dropped_tasks`). The description is the
keystep name; its rephrasings are the distinct annotator descriptions of its
segments followed by the `--rephrasings` file's entries for the description
(a JSON object: description -> list of strings).

scene.json (every position in the world frame, metres, +z up):

  take_name, take_uid      str
  kitchen                  str "<university_name>/<physical_setting_uid>"
  university, physical_setting_uid   str, the two parts of `kitchen`
  scenario                 str, takes.json `task_name` (e.g. "Cooking Noodles")
  fps                      float, the video container's frame rate
  pose_source              "T_world_device@T_device_rgb" (RGB camera, from
                           online_calibration.jsonl) or "T_world_device"
                           (no calibration: the device frame is used)
  image_size               int, side of the square JPEGs
  aria_id                  str, the ego camera id (e.g. "aria01")
  source                   {video, trajectory, calibration, timesync}: the
                           input files, relative to --root (calibration may be null)
  frames                   kept frames, by index:
      index                int, video frame index
      time_s               float, index / fps (the keystep time base)
      file                 str, "frames/<index:06d>.jpg" relative to the scene
      position             [x, y, z] camera centre
      yaw                  float rad, the egocentric frame's heading
                           (`slapjax.geometry.ego_frame`)
      speed                float m/s, device speed
      task                 str id of the task whose segment covers the frame
                           (several: the segment that starts first), or null
  tasks                    kept tasks, by first segment start:
      id                   str(step_unique_id)
      description          str, the keystep name
      rephrasings          [str]
      mean                 [x, y, z] region mean
      sigma                float m, region sigma on the ground plane
      frames               [int] video frame `index` values of the kept frames
                           inside the task's segments (a frame may be in
                           several tasks)
      num_still_frames     int, still frames the region was fitted to
      segments             [[start_s, end_s], ...] clipped to the video
  dropped_tasks            [{id, description, reason, num_still_frames}]
  stats                    counts: video_frames, timesync_frames, frames
                           (= the smaller two), frames_without_pose,
                           still_frames, kept_frames, frame_stride,
                           velocity_threshold, min_still_frames

Bad input (a missing or unreadable file, a corrupt video, NaN or missing
poses, an annotation naming an unknown take) gives one `error:` line per
problem naming the take and the file; the other takes are still prepared; a
summary ends the run. The exit status is 1 if any take failed or any problem
was found (2 for bad arguments or an unreadable takes.json). A scene is
written to a temporary folder and renamed into place, so a failed take never
leaves a partial scene; a scene from an earlier run is replaced only on
success.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from data_pipeline import egoexo
from data_pipeline import egoexo_layout as layout
from slapjax import geometry, regions

SCENES_DIR = "scenes"
SCENE_FILE = "scene.json"
POSE_RGB = "T_world_device@T_device_rgb"
POSE_DEVICE = "T_world_device"


@dataclasses.dataclass(frozen=True)
class Options:
    image_size: int = 224
    frame_stride: int | None = None  # None: from sample_fps
    sample_fps: float = 2.0
    min_still_frames: int = 10
    velocity_threshold: float = 0.1  # m/s
    video: str = "auto"  # "auto": the 448 px copy when present and enough, "full", "448"

    def stride(self, fps: float) -> int:
        if self.frame_stride is not None:
            return self.frame_stride
        return max(1, int(round(fps / self.sample_fps)))


# ---------------------------------------------------------------------------
# One take
# ---------------------------------------------------------------------------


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


def prepare_take(
    root,
    take: egoexo.Take,
    keysteps: egoexo.KeystepRecord,
    out_dir,
    options: Options = Options(),
    rephrasings: dict[str, list[str]] | None = None,
    warn=lambda line: None,
) -> dict:
    """Prepares one take into `out_dir/scenes/<take_name>/`; returns the scene dict.

    Raises `egoexo.EgoExoError` for bad input; then nothing is left behind.
    """
    root = Path(root)
    segments = egoexo.parse_segments(keysteps)

    # Poses for every timesync frame.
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
    has_pose = gap <= traj.max_gap_s()
    if not np.isfinite(device_ns).any():
        raise egoexo.EgoExoError(timesync_path, f"no {take.aria_id} RGB times in the take's rows")
    if not has_pose.any():
        span = np.nanmin(device_ns) * 1e-9, np.nanmax(device_ns) * 1e-9
        raise egoexo.EgoExoError(
            traj_path,
            f"no video frame has a pose: frames are at device time "
            f"{span[0]:.3f}..{span[1]:.3f} s, the trajectory covers "
            f"{traj.time_us[0] * 1e-6:.3f}..{traj.time_us[-1] * 1e-6:.3f} s",
        )
    T_world_cam = traj.T_world_device[nearest]
    if calib is not None:
        T_world_cam = geometry.compose(T_world_cam, calib.T_device_rgb)
    position, yaw = geometry.ego_frame(
        T_world_cam, egoexo.UPRIGHT_IMAGE_UP if calib else egoexo.DEVICE_IMAGE_UP
    )
    speed = np.linalg.norm(traj.velocity_device[nearest], axis=-1)
    still = has_pose & (speed < options.velocity_threshold)

    scenes_dir = Path(out_dir) / SCENES_DIR
    scenes_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{take.take_name}.", suffix=".tmp", dir=scenes_dir))
    try:
        # Decode once: save the still, sub-sampled frames, count the frames.
        (tmp / "frames").mkdir()
        which = options.video
        if which == "auto":  # the 448 px copy loses nothing at 448 px and decodes ~10x faster
            small = options.image_size <= 448 and take.video_path("448").exists()
            which = "448" if small else "full"
        video_path = take.video_path(which)
        with egoexo.RgbVideo(video_path) as video:
            fps = video.fps
            stride = options.stride(fps)
            num_video = 0
            for i, frame in video.frames():
                num_video += 1
                if i < len(still) and still[i] and i % stride == 0:
                    clip_resize(frame.to_image(), options.image_size).save(
                        tmp / "frames" / f"{i:06d}.jpg", quality=95
                    )
        n = min(num_video, len(device_ns))
        if num_video != len(device_ns):
            warn(
                f"{video_path}: {num_video} video frames, {len(device_ns)} timesync rows; "
                f"using the first {n}"
            )
        if (~has_pose[:n]).any():
            warn(f"{traj_path}: {int((~has_pose[:n]).sum())} of {n} frames have no pose")
        still = still[:n]
        kept = np.flatnonzero(still & (np.arange(n) % stride == 0))

        tasks, dropped = _tasks(segments, still, kept, fps, position, options, rephrasings)
        frame_task = _frame_tasks(tasks, kept, fps)
        frames = [
            {
                "index": int(i),
                "time_s": i / fps,
                "file": f"frames/{i:06d}.jpg",
                "position": [float(v) for v in position[i]],
                "yaw": float(yaw[i]),
                "speed": float(speed[i]),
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
            },
        }
        (tmp / SCENE_FILE).write_text(json.dumps(scene, indent=1))
        _move_into_place(tmp, scenes_dir / take.take_name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return scene


def _tasks(segments, still, kept, fps, position, options, rephrasings):
    """(kept task dicts, dropped task dicts), one per step_unique_id, by first start."""
    duration = len(still) / fps
    by_id: dict[int, list[egoexo.KeystepSegment]] = {}
    for seg in sorted(segments, key=lambda s: (s.start_time, s.end_time)):
        by_id.setdefault(seg.step_unique_id, []).append(seg)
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
                "frames": [int(i) for i in kept if inside[i]],
                "num_still_frames": count,
                "segments": clipped,
            }
        )
    return tasks, dropped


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


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m data_pipeline prepare",
        description="Ego-Exo4D takes -> prepared scenes (DATA_DIR/scenes/<take>/scene.json).",
    )
    p.add_argument("--root", required=True, type=Path, help="Ego-Exo4D download root")
    p.add_argument("--out", required=True, type=Path, help="DATA_DIR for the prepared scenes")
    p.add_argument(
        "--scenario-filter",
        default=None,
        help="keep takes whose scenario matches (case-insensitive), e.g. cooking",
    )
    p.add_argument(
        "--takes", nargs="+", default=None, metavar="NAME", help="prepare only these takes"
    )
    p.add_argument(
        "--rephrasings",
        type=Path,
        default=None,
        help="JSON object: task description -> list of rephrasings",
    )
    p.add_argument("--image-size", type=int, default=Options.image_size)
    rate = p.add_mutually_exclusive_group()
    rate.add_argument(
        "--frame-stride",
        type=int,
        default=None,
        help="keep every N-th video frame (of the still ones)",
    )
    rate.add_argument(
        "--sample-fps",
        type=float,
        default=Options.sample_fps,
        help="keep about this many frames per second (default %(default)s)",
    )
    p.add_argument(
        "--min-still-frames",
        type=int,
        default=Options.min_still_frames,
        help="drop tasks with fewer still frames (default %(default)s)",
    )
    p.add_argument(
        "--velocity-threshold",
        type=float,
        default=Options.velocity_threshold,
        help="still below this device speed, m/s (default %(default)s)",
    )
    p.add_argument(
        "--video",
        choices=("auto", "full", "448"),
        default="auto",
        help="which RGB video to decode; auto: the 448 px copy when present "
        "and --image-size <= 448",
    )
    return p


def _read_rephrasings(path: Path) -> dict[str, list[str]]:
    try:
        table = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise egoexo.EgoExoError(path, f"unreadable JSON ({e})") from e
    if not isinstance(table, dict) or not all(
        isinstance(v, list) and all(isinstance(s, str) for s in v) for v in table.values()
    ):
        raise egoexo.EgoExoError(path, "expected a JSON object: description -> list of strings")
    return table


def _scenario_matches(take: egoexo.Take, record, pattern: str | None) -> bool:
    if not pattern:
        return True
    names = [take.parent_task_name, take.task_name, record.scenario if record else ""]
    return any(pattern.lower() in n.lower() for n in names if n)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.image_size <= 0 or (args.frame_stride is not None and args.frame_stride <= 0):
        print("error: --image-size and --frame-stride must be positive", file=sys.stderr)
        return 2
    if args.sample_fps <= 0 or args.min_still_frames < 0 or args.velocity_threshold <= 0:
        print(
            "error: --sample-fps, --velocity-threshold must be positive, "
            "--min-still-frames non-negative",
            file=sys.stderr,
        )
        return 2
    options = Options(
        image_size=args.image_size,
        frame_stride=args.frame_stride,
        sample_fps=args.sample_fps,
        min_still_frames=args.min_still_frames,
        velocity_threshold=args.velocity_threshold,
        video=args.video,
    )
    root: Path = args.root
    problems: list[str] = []

    def error(line: str) -> None:
        problems.append(line)
        tqdm.write(f"error: {line}", file=sys.stderr)

    def warn(line: str) -> None:
        tqdm.write(f"warning: {line}", file=sys.stderr)

    try:
        records = egoexo.read_takes_json(root)
        table = _read_rephrasings(args.rephrasings) if args.rephrasings else None
    except egoexo.EgoExoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    # Keystep annotations, matched to takes.json by take_uid (then by name).
    by_uid = {str(r["take_uid"]): r for r in records}
    by_name = {r["take_name"]: r for r in records}
    keysteps: dict[str, egoexo.KeystepRecord] = {}
    found_any = False
    for rel in layout.KEYSTEP_FILES.values():
        path = root / rel
        if not path.exists():
            warn(f"{path}: not found")
            continue
        found_any = True
        try:
            file_records = egoexo.read_keysteps(path)
        except egoexo.EgoExoError as e:
            error(f"(all takes in it): {e}")
            continue
        for uid, rec in file_records.items():
            if uid not in by_uid:
                if rec.take_name in by_name:
                    uid = str(by_name[rec.take_name]["take_uid"])
                else:
                    error(
                        f"{rec.take_name or '?'} (take_uid {uid}): {path}: "
                        "the annotation names a take that is not in takes.json"
                    )
                    continue
            if uid in keysteps:
                keysteps[uid].segments.extend(rec.segments)
            else:
                keysteps[uid] = rec
    if not found_any:
        print(f"error: no keystep annotations under {root / 'annotations'}", file=sys.stderr)
        return 2

    # Selection.
    explicit = args.takes is not None
    failed: list[str] = []
    skipped: dict[str, int] = {}
    selected = []
    for name in args.takes or [r["take_name"] for r in records]:
        if name not in by_name:
            error(f"{name}: {root / layout.TAKES_JSON}: no such take")
            failed.append(name)
            continue
        try:
            take = egoexo.parse_take(root, by_name[name])
        except egoexo.EgoExoError as e:
            error(f"{name}: {e}")
            failed.append(name)
            continue
        record = keysteps.get(take.take_uid)
        reason = None
        if not _scenario_matches(take, record, args.scenario_filter):
            reason = "scenario filter"
        elif record is None:
            if explicit:
                error(f"{name}: {root / 'annotations'}: no keystep annotation for this take")
                failed.append(name)
                continue
            reason = "no keystep annotation"
        elif not explicit and take.is_dropped:
            reason = "is_dropped"
        elif not explicit and not take.take_dir.exists():
            reason = "not downloaded"
        if reason:
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        selected.append((take, record))

    prepared = []
    for take, record in tqdm(selected, desc="prepare", unit="take", file=sys.stderr):
        try:
            prepare_take(
                root,
                take,
                record,
                args.out,
                options,
                table,
                warn=lambda line, t=take.take_name: warn(f"{t}: {line}"),
            )
            prepared.append(take.take_name)
        except egoexo.EgoExoError as e:
            error(f"{take.take_name}: {e}")
            failed.append(take.take_name)
        except Exception as e:  # one bad take must not stop the others
            error(f"{take.take_name}: {take.take_dir}: {type(e).__name__}: {e}")
            failed.append(take.take_name)

    print(
        f"prepared {len(prepared)} of {len(selected)} selected takes into {args.out / SCENES_DIR}"
    )
    if skipped:
        print("skipped: " + ", ".join(f"{n} ({why})" for why, n in sorted(skipped.items())))
    if failed:
        print(f"failed: {len(failed)}: {', '.join(failed)}")
    other = len(problems) - len(failed)
    if other > 0:
        print(f"other problems: {other} (see the error lines above)")
    return 1 if (problems or not prepared) else 0


if __name__ == "__main__":
    sys.exit(main())

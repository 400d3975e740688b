"""Writing takes in the Ego-Exo4D on-disk layout.

This module is the inverse of the reader (`data_pipeline.egoexo`): it writes
what docs/egoexo4d-format.md describes, so that the tests and the synthetic
kitchens produce data the real reader reads unchanged. The format constants
both sides share (file names, the trajectory header, the raw/upright camera
rotation) are in `data_pipeline.egoexo_layout`.

The interface (owned by the reader's author; the synthetic kitchens call it):

    spec = TakeSpec(...)            # one take: video frames, trajectory, keysteps
    write_dataset(root, [spec, ...], rephrasings=None)

Conventions of a `TakeSpec`:
  * `frames` are the upright RGB video frames (uint8 [N, H, W, 3], H and W
    even) written as H.264/yuv420p
    `takes/<take_name>/frame_aligned_videos/<aria_id>_214-1.mp4` at `fps`
    (any rate; the reader takes it from the container).
  * `frame_device_time_ns[i]` is the Aria device clock (capture timestamp) of
    video frame i; it is written to the capture's timesync.csv in the rows
    `timesync_start_idx + 1 + i`, column `<aria_id>_214-1_capture_timestamp_ns`.
  * The trajectory is sampled at its own rate on the same device clock:
    `traj_time_us` [M] (int), `T_world_device` [M, 4, 4], and
    `velocity_device` [M, 3] (m/s, in the device frame). The world is +z up.
    The device frame is Aria's: for a level head x points down, y to the
    wearer's left, z forward.
  * `T_device_rgb` [4, 4] is the RGB camera in the device frame with the axes
    of the *upright* MP4 image: x right, y down, z forward (optical axis). So
    the RGB camera pose is `T_world_device @ T_device_rgb`; an RGB camera that
    coincides with the device is `T_device_rgb = upright_rgb_in_device()`.
    It is written to `takes/<take_name>/trajectory/online_calibration.jsonl`
    for the label "camera-rgb" the way MPS writes it, i.e. for the raw VRS
    image, which is the upright image rotated 90 degrees counter-clockwise:
    `T_device_rgb_raw = T_device_rgb @ inv(R_RAW_UPRIGHT)`. None: no
    calibration file (the reader then falls back to the device pose).
  * `segments` are keystep segments with times in seconds relative to the
    take's first video frame (they may run past the video's end).

Takes whose names differ only in a trailing `_<number>` share a capture
(`re.sub(r"_\\d+$", "", take_name)`, as the official tutorials derive it): one
`captures/<capture>/timesync.csv` holds their rows one after the other, after
a few lead-in rows, so every take's `timesync_start_idx` is non-zero.

`rephrasings` (task description -> list of rephrasings) is not part of
Ego-Exo4D; it is written to `<root>/rephrasings.json`, the format that
`python -m data_pipeline prepare --rephrasings FILE` reads.
"""

from __future__ import annotations

import dataclasses
import fractions
import json
import re
import uuid
from pathlib import Path

import av
import numpy as np

from data_pipeline.egoexo_layout import (
    CLOSED_LOOP_COLUMNS,
    EXO_CAM_ID,
    KEYSTEP_FILES,
    ONLINE_CALIBRATION,
    R_RAW_UPRIGHT,
    REPHRASINGS_JSON,
    RGB_LABEL,
    RGB_STREAM_ID,
    TAKES_JSON,
    TIMESYNC_CSV,
    TIMESYNC_LEAD_IN_ROWS,
    TRAJECTORY_CSV,
    capture_name_of,
)
from slapjax import files, geometry

# ---------------------------------------------------------------------------
# The take description.
# ---------------------------------------------------------------------------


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
    # "current" (the format since June 2023) or "stringified" (the older one,
    # where the calibration lists are Python-repr strings).
    calibration_format: str = "current"


# ---------------------------------------------------------------------------
# Writer.
# ---------------------------------------------------------------------------


def write_dataset(root, takes: list[TakeSpec], rephrasings: dict | None = None) -> None:
    """Writes `takes` under `root` in the Ego-Exo4D layout (see the module docstring).

    Writes takes.json, annotations/keystep_{train,val}.json, one timesync.csv
    per capture, and per take the RGB video, the closed-loop trajectory and
    (when `T_device_rgb` is given) the online calibration.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    names = [t.take_name for t in takes]
    if len(set(names)) != len(names):
        raise ValueError(f"take names must be unique, got {names}")
    for spec in takes:
        _check_spec(spec)

    # Captures, in first-appearance order; each take gets its timesync rows.
    captures: dict[str, list[TakeSpec]] = {}
    for spec in takes:
        captures.setdefault(capture_name_of(spec.take_name), []).append(spec)
    timesync_rows = {}
    for capture, specs in captures.items():
        timesync_rows.update(_write_timesync(root / "captures" / capture / TIMESYNC_CSV, specs))

    records = []
    for spec in takes:
        start_idx, end_idx = timesync_rows[spec.take_name]
        take_dir = root / "takes" / spec.take_name
        _write_video(
            take_dir / "frame_aligned_videos" / f"{spec.aria_id}_{RGB_STREAM_ID}.mp4",
            spec.frames,
            spec.fps,
        )
        _write_trajectory(take_dir / TRAJECTORY_CSV, spec)
        if spec.T_device_rgb is not None:
            _write_online_calibration(take_dir / ONLINE_CALIBRATION, spec)
        records.append(
            _take_record(spec, start_idx, end_idx, captures[capture_name_of(spec.take_name)])
        )
    _write_json(root / TAKES_JSON, records)
    _write_keysteps(root, takes)
    if rephrasings is not None:
        _write_json(
            root / REPHRASINGS_JSON, {str(k): [str(r) for r in v] for k, v in rephrasings.items()}
        )


def _check_spec(spec: TakeSpec) -> None:
    n = len(spec.frames)
    m = len(spec.traj_time_us)
    frames = np.asarray(spec.frames)
    if n == 0 or m == 0:
        raise ValueError(f"{spec.take_name}: needs at least one frame and one trajectory sample")
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"{spec.take_name}: frames must be uint8 [N, H, W, 3], got "
            f"{frames.dtype} {frames.shape}"
        )
    if frames.shape[1] % 2 or frames.shape[2] % 2:
        raise ValueError(
            f"{spec.take_name}: yuv420p needs even frame sizes, got {frames.shape[1:3]}"
        )
    if len(spec.frame_device_time_ns) != n:
        raise ValueError(f"{spec.take_name}: {n} frames but {len(spec.frame_device_time_ns)} times")
    if np.shape(spec.T_world_device) != (m, 4, 4) or np.shape(spec.velocity_device) != (m, 3):
        raise ValueError(
            f"{spec.take_name}: trajectory arrays must be [M, 4, 4] and [M, 3] "
            f"with M = len(traj_time_us) = {m}"
        )
    if spec.split not in KEYSTEP_FILES:
        raise ValueError(f"{spec.take_name}: split must be one of {sorted(KEYSTEP_FILES)}")
    if spec.calibration_format not in ("current", "stringified"):
        raise ValueError(
            f"{spec.take_name}: unknown calibration_format {spec.calibration_format!r}"
        )


def _uid(*parts) -> str:
    """A deterministic UUID string, so re-writing a dataset gives identical files."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "slapjax/" + "/".join(map(str, parts))))


def _write_json(path: Path, obj) -> None:
    files.atomic_write_json(path, obj, indent=1)


def _write_timesync(path: Path, specs: list[TakeSpec]) -> dict[str, tuple[int, int]]:
    """One capture's timesync.csv; returns take name -> (start_idx, end_idx).

    Take frame i is row start_idx + 1 + i and end_idx = start_idx + 1 + N, so
    `range(start_idx + 1, end_idx)` (the official tutorials' loop) visits the N
    frames. The boundary and lead-in rows get times extrapolated one frame
    period at a time from the neighbouring take.
    """
    aria_ids = list(dict.fromkeys(s.aria_id for s in specs))
    times: dict[str, list[float]] = {a: [] for a in aria_ids}  # NaN where a device is absent
    spans = {}

    def add_row(aria_id, t_ns):
        for a in aria_ids:
            times[a].append(t_ns if a == aria_id else np.nan)

    for k, spec in enumerate(specs):
        t = np.asarray(spec.frame_device_time_ns, np.int64)
        period = int(round(1e9 / spec.fps))
        lead = TIMESYNC_LEAD_IN_ROWS if k == 0 else 0
        for j in range(lead, 0, -1):
            add_row(spec.aria_id, int(t[0]) - (j + 1) * period)
        start = len(times[aria_ids[0]])
        add_row(spec.aria_id, int(t[0]) - period)
        for v in t:
            add_row(spec.aria_id, int(v))
        add_row(spec.aria_id, int(t[-1]) + period)
        spans[spec.take_name] = (start, start + 1 + len(t))

    n_rows = len(times[aria_ids[0]])
    header = [f"{EXO_CAM_ID}_pts", f"{EXO_CAM_ID}_frame_number"]
    for a in aria_ids:
        # The SLAM and eye-tracking streams are decoys a column-picking reader must skip.
        header += [
            f"{a}_1201-1_capture_timestamp_ns",
            f"{a}_{RGB_STREAM_ID}_capture_timestamp_ns",
            f"{a}_1201-2_capture_timestamp_ns",
            f"{a}_211-1_capture_timestamp_ns",
            f"{a}_{RGB_STREAM_ID}_frame_number",
        ]
    lines = [",".join(header)]
    for r in range(n_rows):
        row = [str(r * 1001), str(r)]  # GoPro pts / frame numbers: arbitrary but monotonic
        for a in aria_ids:
            t = times[a][r]
            if np.isnan(t):
                row += [""] * 5
            else:
                t = int(t)
                row += [str(t - 3_000_000), str(t), str(t - 2_000_000), str(t + 1_000_000), str(r)]
        lines.append(",".join(row))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return spans


def _write_video(path: Path, frames: np.ndarray, fps: float) -> None:
    """H.264 / yuv420p MP4 of upright RGB frames, as the frame-aligned videos are encoded."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rate = fractions.Fraction(fps).limit_denominator(1001)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "preset": "veryfast"}
        for frame in frames:
            for packet in stream.encode(
                av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            ):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _angular_velocity_device(time_us: np.ndarray, T_world_device: np.ndarray) -> np.ndarray:
    """Finite-difference body angular velocity (rad/s, device frame); only for realism."""
    from scipy.spatial.transform import Rotation

    R = T_world_device[:, :3, :3]
    if len(R) < 2:
        return np.zeros((len(R), 3))
    dt = np.diff(time_us.astype(np.float64)) * 1e-6
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_i^T R_{i+1}
    w = Rotation.from_matrix(rel).as_rotvec() / np.maximum(dt, 1e-9)[:, None]
    return np.concatenate([w, w[-1:]], axis=0)


def _write_trajectory(path: Path, spec: TakeSpec) -> None:
    T = np.asarray(spec.T_world_device, np.float64)
    t_us = np.asarray(spec.traj_time_us, np.int64)
    q = geometry.quat_xyzw(T)
    v = np.asarray(spec.velocity_device, np.float64)
    w = _angular_velocity_device(t_us, T)
    graph_uid = _uid("graph", capture_name_of(spec.take_name))
    lines = [",".join(CLOSED_LOOP_COLUMNS)]
    for i in range(len(t_us)):
        p = T[i, :3, 3]
        lines.append(
            f"{graph_uid},{t_us[i]},-1,"
            f"{p[0]:.9f},{p[1]:.9f},{p[2]:.9f},"
            f"{q[i, 0]:.12f},{q[i, 1]:.12f},{q[i, 2]:.12f},{q[i, 3]:.12f},"
            f"{v[i, 0]:.9f},{v[i, 1]:.9f},{v[i, 2]:.9f},"
            f"{w[i, 0]:.9f},{w[i, 1]:.9f},{w[i, 2]:.9f},"
            f"0.000000000,0.000000000,-9.810000000,1.000000"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _se3_json(T: np.ndarray) -> dict:
    x, y, z, w = geometry.quat_xyzw(T)
    return {
        "Translation": [float(v) for v in T[:3, 3]],
        "UnitQuaternion": [float(w), [float(x), float(y), float(z)]],
    }


def _camera_json(label: str, serial: str, T_device_camera: np.ndarray, params) -> dict:
    return {
        "Label": label,
        "SerialNumber": serial,
        "T_Device_Camera": _se3_json(T_device_camera),
        "Projection": {"Name": "FisheyeRadTanThinPrism", "Params": [float(p) for p in params]},
        "TimeOffsetSec_Device_Camera": 0.0,
    }


def _write_online_calibration(path: Path, spec: TakeSpec) -> None:
    """A few online-calibration records (MPS writes one per SLAM frame) with the RGB extrinsics."""
    T_raw = np.asarray(spec.T_device_rgb, np.float64).copy()
    T_raw[:3, :3] = T_raw[:3, :3] @ R_RAW_UPRIGHT.T
    T_slam_right = np.eye(4)
    T_slam_right[:3, 3] = [0.0, -0.105, 0.0]
    fisheye = [241.0, 318.0, 238.0] + [0.0] * 12
    cameras = [
        _camera_json("camera-slam-left", "0001", np.eye(4), fisheye),
        _camera_json("camera-slam-right", "0002", T_slam_right, fisheye),
        _camera_json(RGB_LABEL, "0003", T_raw, [610.0, 715.5, 703.5] + [0.0] * 12),
    ]
    eye3 = np.eye(3).tolist()
    imus = [
        {
            "Label": label,
            "Accelerometer": {
                "Model": {"RectificationMatrix": eye3},
                "Bias": {"Offset": [0.0] * 3},
            },
            "Gyroscope": {"Model": {"RectificationMatrix": eye3}, "Bias": {"Offset": [0.0] * 3}},
            "T_Device_Imu": _se3_json(np.eye(4)),
        }
        for label in ("imu-left", "imu-right")
    ]
    t_us = np.asarray(spec.traj_time_us, np.int64)
    lines = []
    for ts in np.unique(t_us[np.linspace(0, len(t_us) - 1, 3).astype(int)]):
        if spec.calibration_format == "current":
            record = {
                "tracking_timestamp_us": int(ts),
                "utc_timestamp_ns": -1,
                "CameraCalibrations": cameras,
                "ImuCalibrations": imus,
                "ImageSizes": [[640, 480], [640, 480], [1408, 1408]],
            }
        else:
            # Before June 2023 the values were strings, the lists Python reprs.
            record = {
                "tracking_timestamp_us": str(int(ts)),
                "utc_timestamp_ns": "-1",
                "CameraCalibrations": repr(cameras),
                "ImuCalibrations": repr(imus),
            }
        lines.append(json.dumps(record))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def _take_record(spec: TakeSpec, start_idx: int, end_idx: int, capture_specs) -> dict:
    capture = capture_name_of(spec.take_name)
    take_idx = re.search(r"_(\d+)$", spec.take_name)
    capture_uid = _uid("capture", capture)
    aria_ids = list(dict.fromkeys(s.aria_id for s in capture_specs))
    cameras = [
        {
            "cam_id": EXO_CAM_ID,
            "is_ego": False,
            "has_walkaround": False,
            "includes_audio": False,
            "device_type": "hero10",
            "relative_path": f"videos/{EXO_CAM_ID}.mp4",
            "video_artifact_uid": _uid("video", capture, EXO_CAM_ID),
        }
    ]
    cameras += [
        {
            "cam_id": a,
            "is_ego": True,
            "has_walkaround": False,
            "includes_audio": True,
            "device_type": "aria",
            "relative_path": f"videos/{a}.vrs",
            "video_artifact_uid": _uid("video", capture, a),
        }
        for a in aria_ids
    ]
    video_name = f"{spec.aria_id}_{RGB_STREAM_ID}.mp4"
    return {
        "root_dir": f"takes/{spec.take_name}",
        "take_name": spec.take_name,
        "take_uid": spec.take_uid,
        "participant_uid": 0,
        "is_dropped": False,
        "objects": [],
        "best_exo": EXO_CAM_ID,
        "task_start_sec": None,
        "task_end_sec": None,
        "task_id": None,
        "task_name": spec.task_name,
        "parent_task_id": 1000 if spec.parent_task_name == "Cooking" else None,
        "parent_task_name": spec.parent_task_name,
        "take_idx": int(take_idx.group(1)) if take_idx else 0,
        "duration_sec": len(spec.frames) / float(spec.fps),
        "is_narrated": False,
        "physical_setting_uid": spec.physical_setting_uid,
        "timesync_start_idx": start_idx,
        "timesync_end_idx": end_idx,
        "capture": {
            "root_dir": f"captures/{capture}",
            "capture_name": capture,
            "university_name": spec.university_name,
            "physical_setting_uid": spec.physical_setting_uid,
            "ds_recorded": None,
            "has_trajectory": True,
            "has_gaze": False,
            "has_postsurvey": False,
            "timesync_validated": True,
            "validated": True,
            "timesync_uid": _uid("timesync", capture),
            "capture_uid": capture_uid,
            "cameras": cameras,
        },
        "validated": True,
        "frame_aligned_videos": {
            spec.aria_id: {
                "rgb": {
                    "cam_id": spec.aria_id,
                    "stream_id": RGB_STREAM_ID,
                    "readable_stream_id": "rgb",
                    "is_collage": False,
                    "clip_uid": _uid("clip", spec.take_name, spec.aria_id),
                    "relative_path": f"frame_aligned_videos/{video_name}",
                }
            },
        },
        "university_name": spec.university_name,
        "capture_uid": capture_uid,
        "take_timing_uid": _uid("take_timing", spec.take_name),
        "timesync_uid": _uid("timesync", capture),
        "has_trimmed_trajectory": True,
        "has_trimmed_eye_gaze": False,
    }


def _write_keysteps(root: Path, takes: list[TakeSpec]) -> None:
    """keystep_{train,val}.json: annotations per take, taxonomy per scenario, vocabulary."""
    taxonomy: dict[str, dict[str, dict]] = {}
    vocabulary: dict[str, str] = {}
    for spec in takes:
        nodes = taxonomy.setdefault(
            spec.task_name,
            {
                "0": {
                    "id": 0,
                    "is_leafnode": False,
                    "name": spec.task_name,
                    "parent_id": None,
                    "parent_name": None,
                }
            },
        )
        for seg in spec.segments:
            nodes[str(seg.step_id)] = {
                "id": seg.step_id,
                "is_leafnode": True,
                "name": seg.step_name,
                "parent_id": 0,
                "parent_name": spec.task_name,
                "unique_id": seg.step_unique_id,
            }
            vocabulary[str(seg.step_unique_id)] = seg.step_name
    for split, rel in KEYSTEP_FILES.items():
        annotations = {}
        for spec in takes:
            if spec.split != split:
                continue
            annotations[spec.take_uid] = {
                "take_uid": spec.take_uid,
                "take_name": spec.take_name,
                "scenario": spec.task_name,
                "annotation_meta": {
                    "annotation_uid": _uid("keystep", spec.take_uid),
                    "annotator_id": 0,
                    "response_time": 0.0,
                    "job_id": 0,
                    "response_id": 0,
                },
                "segments": [
                    {
                        "start_time": float(s.start_time),
                        "end_time": float(s.end_time),
                        "step_id": int(s.step_id),
                        "step_unique_id": int(s.step_unique_id),
                        "step_name": s.step_name,
                        "step_description": s.step_description,
                        "is_essential": bool(s.is_essential),
                    }
                    for s in spec.segments
                ],
            }
        _write_json(
            root / rel, {"annotations": annotations, "taxonomy": taxonomy, "vocabulary": vocabulary}
        )

# Over 500 lines: one reader per Ego-Exo4D file, each checking every field it reads.
"""Reading Ego-Exo4D takes: metadata, keysteps, time alignment, poses and video.

The on-disk facts are in docs/egoexo4d-format.md; the shared constants (file
names, trajectory columns) are in `data_pipeline.egoexo_layout`, and
`data_pipeline.egoexo_writer` writes the same layout for the tests and the
synthetic kitchens.

Time alignment. Video frame i of a take is row `timesync_start_idx + 1 + i` of
its capture's timesync.csv, whose `<aria>_214-1_capture_timestamp_ns` column is
the Aria device clock; the MPS trajectory's `tracking_timestamp_us` is the same
clock in microseconds. Each frame takes the nearest trajectory sample (the
Ego-Exo4D docs' recommendation; MPS samples at 1 kHz). The frame rate comes
from the video container, never an assumed 30 fps; a frame's take-relative time
(the keystep annotations' time base) is `index / fps`.

Camera orientation. `online_calibration.jsonl` is MPS output, so its
"camera-rgb" T_Device_Camera is the calibration of the raw VRS image, which is
the upright MP4 image rotated 90 degrees counter-clockwise. We assume every
calibration file is of this raw kind (it is for all MPS output; the square
1408x1408 image size cannot tell the two apart) and turn it into the upright
camera of the MP4 as projectaria_tools' `rotate_camera_calib_cw90deg` does:
`T_device_rgb = T_device_rgb_raw @ rotZ(-90 deg)` (`egoexo_layout.R_RAW_UPRIGHT`).
The upright camera frame is x right, y down, z forward, so a frame's
egocentric yaw is `geometry.ego_frame(T_world_device @ T_device_rgb,
image_up=(0, -1, 0))`. (The rotation is about the optical axis, so it moves
neither the camera centre nor the viewing direction; it matters only for the
image-up fallback of a camera looking straight down.) Without a calibration
the device pose is used; the Aria device frame (the left SLAM camera) is
oriented like the raw RGB image, x ~ wearer-down, so its image-up axis is
(-1, 0, 0) (`DEVICE_IMAGE_UP`).

Every problem with an input raises `EgoExoError`, whose message names the file
and, where there is one, the record, row or field.
"""

from __future__ import annotations

import ast
import csv
import dataclasses
import json
import warnings
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
from PIL import Image

from data_pipeline import egoexo_layout as layout
from slapjax import geometry, images

# Image-up directions (camera-frame vectors) for `geometry.ego_frame`.
UPRIGHT_IMAGE_UP = (0.0, -1.0, 0.0)
DEVICE_IMAGE_UP = (-1.0, 0.0, 0.0)

# A frame whose nearest trajectory sample is further away than this (or than
# the trajectory's median sampling interval, if larger) has no pose.
MAX_POSE_GAP_S = 0.05


class EgoExoError(Exception):
    """A missing, unreadable or inconsistent input file."""

    def __init__(self, path, message: str):
        self.path = Path(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")


# ---------------------------------------------------------------------------
# takes.json
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Take:
    """The fields of one takes.json record that the pipeline uses."""

    take_name: str
    take_uid: str
    take_dir: Path  # absolute
    capture_dir: Path  # absolute
    university_name: str
    physical_setting_uid: str
    task_name: str  # the scenario, e.g. "Cooking an Omelet"
    parent_task_name: str
    is_dropped: bool
    timesync_start_idx: int
    timesync_end_idx: int
    aria_id: str
    video_relpath: str  # the RGB video, relative to take_dir

    @property
    def kitchen(self) -> str:
        return f"{self.university_name}/{self.physical_setting_uid}"

    def video_path(self, which: str = "full") -> Path:
        """The RGB video: "full" resolution or its "448" px copy (`downscaled/448/`)."""
        full = self.take_dir / self.video_relpath
        return full if which == "full" else full.parent / "downscaled" / "448" / full.name


def read_takes_json(root) -> list[dict]:
    """The raw records of `<root>/takes.json` (a JSON list of dicts with a string take_name)."""
    path = Path(root) / layout.TAKES_JSON
    records = _read_json(path)
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise EgoExoError(path, "expected a JSON list of take records")
    for k, r in enumerate(records):
        if "take_name" not in r or "take_uid" not in r:
            raise EgoExoError(path, f"a record has no take_name/take_uid: {sorted(r)[:8]}")
        if not isinstance(r["take_name"], str) or not r["take_name"]:
            raise EgoExoError(
                path,
                f"record {k}: field 'take_name' must be a non-empty string, got "
                f"{_json_type(r['take_name'])}",
            )
    return records


def parse_take(root, record: dict) -> Take:
    """A `Take` from one takes.json record; the ego camera comes from `capture.cameras`.

    A field of the wrong type is an `EgoExoError` naming takes.json, the take and the field.
    """
    root = Path(root)
    path = root / layout.TAKES_JSON
    name = record["take_name"]

    def bad(message: str) -> EgoExoError:
        return EgoExoError(path, f"take {name}: {message}")

    def obj(value, field: str) -> dict:
        # A missing or null object field reads as empty, as `or {}` always did.
        if value is not None and not isinstance(value, dict):
            raise bad(f"field {field!r} must be an object, got {_json_type(value)}")
        return value or {}

    def text(value, field: str) -> str:
        if not isinstance(value, str):
            raise bad(f"field {field!r} must be a string, got {_json_type(value)}")
        return value

    def index(field: str) -> int:
        if field not in record:
            raise bad(f"no field {field!r}")
        value = record[field]
        try:
            whole = not isinstance(value, bool) and int(value) == float(value)
        except (TypeError, ValueError, OverflowError):
            whole = False
        if not whole:
            raise bad(f"field {field!r} must be an integer, got {value!r}")
        return int(value)

    # The take's folder is named after it: a name that is not a plain folder name
    # would put its scene elsewhere.
    if name in (".", "..") or "/" in name or "\\" in name:
        raise bad("field 'take_name' must be a folder name (no '/', not '.' or '..')")
    capture = obj(record.get("capture"), "capture")
    cameras = capture.get("cameras", [])
    if not isinstance(cameras, list) or not all(isinstance(c, dict) for c in cameras):
        raise bad("field 'capture.cameras' must be a list of objects")
    aria = [
        c["cam_id"]
        for c in cameras
        if c.get("is_ego") and str(c.get("cam_id", "")).startswith("aria")
    ]
    videos = obj(record.get("frame_aligned_videos"), "frame_aligned_videos")
    # Several ego cameras are not expected; prefer one with an RGB video.
    aria.sort(key=lambda a: not (isinstance(videos.get(a), dict) and "rgb" in videos[a]))
    if not aria:
        raise bad("capture.cameras lists no ego Aria camera")
    aria_id = aria[0]
    field = f"frame_aligned_videos.{aria_id}"
    rgb = obj(obj(videos.get(aria_id), field).get("rgb"), f"{field}.rgb")
    video = rgb.get("relative_path") or f"frame_aligned_videos/{aria_id}_{layout.RGB_STREAM_ID}.mp4"
    capture_root = capture.get("root_dir") or f"captures/{layout.capture_name_of(name)}"
    university = record.get("university_name") or capture.get("university_name")
    if university is None:
        raise bad("no field 'university_name' (nor 'capture.university_name')")
    return Take(
        take_name=name,
        take_uid=str(record["take_uid"]),
        take_dir=root / text(record.get("root_dir", f"takes/{name}"), "root_dir"),
        capture_dir=root / text(capture_root, "capture.root_dir"),
        university_name=str(university),
        physical_setting_uid=str(
            record.get("physical_setting_uid", capture.get("physical_setting_uid"))
        ),
        task_name=str(record.get("task_name") or ""),
        parent_task_name=str(record.get("parent_task_name") or ""),
        is_dropped=bool(record.get("is_dropped", False)),
        timesync_start_idx=index("timesync_start_idx"),
        timesync_end_idx=index("timesync_end_idx"),
        aria_id=aria_id,
        video_relpath=text(video, f"{field}.rgb.relative_path"),
    )


# ---------------------------------------------------------------------------
# Keystep annotations
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class KeystepSegment:
    start_time: float  # seconds from the take's first video frame
    end_time: float
    step_unique_id: int
    step_name: str
    step_description: str


@dataclasses.dataclass
class KeystepRecord:
    take_uid: str
    take_name: str
    scenario: str
    segments: list[dict]  # raw; `parse_segments` validates them
    path: Path  # the annotation file it came from


def read_keysteps(path) -> dict[str, KeystepRecord]:
    """take_uid -> record of one keystep file (`annotations`/`taxonomy`/`vocabulary`)."""
    path = Path(path)
    doc = _read_json(path)
    annotations = doc.get("annotations") if isinstance(doc, dict) else None
    if not isinstance(annotations, dict):
        raise EgoExoError(path, "expected a JSON object with an 'annotations' dict")
    out = {}
    for uid, rec in annotations.items():
        if not isinstance(rec, dict):
            raise EgoExoError(path, f"annotation {uid!r} is not an object")
        segments = rec.get("segments") or []
        if not isinstance(segments, list):
            raise EgoExoError(
                path,
                f"annotation {uid!r}: field 'segments' must be a list, got {_json_type(segments)}",
            )
        out[str(rec.get("take_uid", uid))] = KeystepRecord(
            take_uid=str(rec.get("take_uid", uid)),
            take_name=str(rec.get("take_name", "")),
            scenario=str(rec.get("scenario", "")),
            segments=list(segments),
            path=path,
        )
    return out


def parse_segments(record: KeystepRecord) -> list[KeystepSegment]:
    """Validated segments of a keystep record (finite times, end >= start).

    A bad segment is an `EgoExoError` naming the file, the take, the segment and its field.
    """
    out = []
    for k, s in enumerate(record.segments):
        where = f"take {record.take_name}: segment {k}"
        if not isinstance(s, dict):
            raise EgoExoError(record.path, f"{where} must be an object, got {_json_type(s)}")
        fields = {"start_time": float, "end_time": float, "step_unique_id": int, "step_name": str}
        kinds = {float: "number", int: "integer", str: "string"}
        values = {}
        for field, kind in fields.items():
            if field not in s:
                raise EgoExoError(record.path, f"{where} has no {field!r}")
            try:
                values[field] = kind(s[field])
            except (TypeError, ValueError, OverflowError) as e:
                raise EgoExoError(
                    record.path, f"{where}: field {field!r} is not a {kinds[kind]}: {s[field]!r}"
                ) from e
        seg = KeystepSegment(**values, step_description=str(s.get("step_description") or ""))
        if not (np.isfinite(seg.start_time) and np.isfinite(seg.end_time)):
            raise EgoExoError(
                record.path,
                f"{where}: start_time and end_time must be finite, got "
                f"{seg.start_time}, {seg.end_time}",
            )
        if seg.end_time < seg.start_time:
            raise EgoExoError(
                record.path,
                f"{where}: end_time {seg.end_time:g} is before start_time {seg.start_time:g}",
            )
        out.append(seg)
    return out


# ---------------------------------------------------------------------------
# Timesync
# ---------------------------------------------------------------------------


def timesync_column(aria_id: str) -> str:
    """The timesync.csv column of the Aria RGB stream's device time (ns)."""
    return f"{aria_id}_{layout.RGB_STREAM_ID}_capture_timestamp_ns"


def read_frame_device_times(path, aria_id: str, start_idx: int, end_idx: int) -> np.ndarray:
    """Device time (ns, float64, NaN where missing) of each take frame.

    Frame i is row `start_idx + 1 + i` for the rows `range(start_idx + 1,
    end_idx)` (the official tutorials' loop). A file shorter than that gives
    the rows it has; one with none of them is an error. An empty or "nan" cell
    is a missing time (no pose for that frame); any other text that is not a
    finite number, or a row without the column, is an error naming the row
    (0-based, as the take's indices count), its line and the column.
    """
    path = Path(path)
    column = timesync_column(aria_id)
    first, stop = start_idx + 1, end_idx
    if stop <= first:
        raise EgoExoError(path, f"empty timesync range [{start_idx}, {end_idx}]")
    values, bad = [], []  # bad: (row, line, cell or None for a short row)
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            if column not in header:
                raise EgoExoError(path, f"no column {column!r}")
            col = header.index(column)
            for r, row in enumerate(reader):
                if r >= stop:
                    break
                if r >= first:
                    cell = row[col] if col < len(row) else None
                    value = _parse_time(cell)
                    if value is None:
                        bad.append((r, reader.line_num, cell))
                    values.append(value)
    except FileNotFoundError as e:
        raise EgoExoError(path, "file not found") from e
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise EgoExoError(path, f"unreadable ({e})") from e
    if bad:
        r, line, cell = bad[0]
        what = "is missing (short row)" if cell is None else f"{cell!r} is not a time in ns"
        more = f" ({len(bad) - 1} more such rows in the take)" if len(bad) > 1 else ""
        raise EgoExoError(path, f"row {r} (line {line}), column {column!r}: {what}{more}")
    if not values:
        raise EgoExoError(path, f"has no rows {first}..{stop - 1} (take timesync range)")
    return np.asarray(values, np.float64)


def _parse_time(text: str | None) -> float | None:
    """A timesync cell as float ns: NaN for an empty or "nan" cell, None if unparseable."""
    if text is None:
        return None
    text = text.strip()
    if not text:
        return float("nan")
    try:
        return float(int(text))
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        return None
    # NaN is how pandas-style writers mark a missing value; inf is never a time.
    return value if np.isfinite(value) or np.isnan(value) else None


# ---------------------------------------------------------------------------
# MPS closed-loop trajectory
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class Trajectory:
    """Closed-loop poses on the device clock, sorted by time."""

    time_us: np.ndarray  # int64 [M]
    T_world_device: np.ndarray  # float64 [M, 4, 4]
    velocity_device: np.ndarray  # float64 [M, 3], m/s in the device frame
    path: Path

    def nearest(self, time_us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(index [N], |time gap| in s [N]) of the nearest sample; gap inf for NaN times."""
        t = np.asarray(time_us, np.float64)
        finite = np.isfinite(t)
        tq = np.where(finite, t, 0.0)
        ts = self.time_us.astype(np.float64)
        if len(ts) == 1:
            pick = np.zeros(t.shape, np.int64)
        else:
            hi = np.clip(np.searchsorted(ts, tq), 1, len(ts) - 1)
            lo = hi - 1
            pick = np.where(np.abs(ts[hi] - tq) < np.abs(ts[lo] - tq), hi, lo)
        gap = np.where(finite, np.abs(ts[pick] - tq) * 1e-6, np.inf)
        return pick, gap

    def max_gap_s(self) -> float:
        """The pose-matching tolerance: MAX_POSE_GAP_S or the median sample interval."""
        if len(self.time_us) < 2:
            return MAX_POSE_GAP_S
        return max(MAX_POSE_GAP_S, float(np.median(np.diff(self.time_us))) * 1e-6)


_POSE_COLUMNS = (
    "tracking_timestamp_us",
    "tx_world_device", "ty_world_device", "tz_world_device",
    "qx_world_device", "qy_world_device", "qz_world_device", "qw_world_device",
    "device_linear_velocity_x_device", "device_linear_velocity_y_device",
    "device_linear_velocity_z_device",
)  # fmt: skip


def read_closed_loop_trajectory(path) -> Trajectory:
    """Reads closed_loop_trajectory.csv (columns by name; extra columns ignored).

    Rows with NaN in a timestamp, pose or velocity are an error: the reader
    does not invent poses.
    """
    path = Path(path)
    try:
        with open(path) as f:
            header = [h.strip() for h in f.readline().strip().split(",")]
        missing = [c for c in _POSE_COLUMNS if c not in header]
        if missing:
            raise EgoExoError(path, f"missing columns {missing}")
        cols = [header.index(c) for c in _POSE_COLUMNS]
        with warnings.catch_warnings():  # an empty file is reported below, not warned
            warnings.simplefilter("ignore", UserWarning)
            data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=cols, ndmin=2)
    except FileNotFoundError as e:
        raise EgoExoError(path, "file not found") from e
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise EgoExoError(path, f"unreadable ({e})") from e
    if len(data) == 0:
        raise EgoExoError(path, "has no poses")
    bad = ~np.all(np.isfinite(data), axis=1)
    if bad.any():
        raise EgoExoError(
            path,
            f"{int(bad.sum())} of {len(data)} rows have NaN/inf poses "
            f"(first at data row {int(np.argmax(bad)) + 1})",
        )
    quat = data[:, 4:8]
    if np.any(np.linalg.norm(quat, axis=1) < 1e-6):
        raise EgoExoError(path, "has zero quaternions")
    order = np.argsort(data[:, 0], kind="stable")
    data = data[order]
    return Trajectory(
        time_us=np.rint(data[:, 0]).astype(np.int64),
        T_world_device=geometry.pose_from_mps(data[:, 1:4], data[:, 4:8]),
        velocity_device=data[:, 8:11],
        path=path,
    )


# ---------------------------------------------------------------------------
# Online calibration
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RgbCalibration:
    T_device_rgb: np.ndarray  # [4, 4], upright MP4 camera (x right, y down, z forward)
    time_offset_ns: int  # TimeOffsetSec_Device_Camera, in ns
    path: Path


def read_rgb_calibration(path) -> RgbCalibration | None:
    """The upright RGB camera's extrinsics from online_calibration.jsonl; None if absent.

    Reads both the current records and the pre-June-2023 ones, whose
    `CameraCalibrations` is a Python-repr string (projectaria_tools tells
    them apart by `tracking_timestamp_us` being a string). MPS copies the RGB
    extrinsics from the factory calibration, so they are the same in every
    record; the first record with a "camera-rgb" entry is used.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise EgoExoError(path, f"unreadable ({e})") from e
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            cameras = record["CameraCalibrations"]
            if isinstance(cameras, str):
                cameras = _parse_stringified(cameras)
            rgb = [c for c in cameras if c.get("Label") == layout.RGB_LABEL]
            if not rgb:
                continue
            T_raw = _se3_from_json(rgb[0]["T_Device_Camera"])
            offset = float(rgb[0].get("TimeOffsetSec_Device_Camera", 0.0))
        except (ValueError, KeyError, TypeError, AttributeError, SyntaxError) as e:
            raise EgoExoError(path, f"line {n} is not a calibration record ({e!r})") from e
        if not (np.all(np.isfinite(T_raw)) and np.isfinite(offset)):
            raise EgoExoError(path, f"line {n}: non-finite camera-rgb extrinsics")
        T = T_raw.copy()
        T[:3, :3] = T_raw[:3, :3] @ layout.R_RAW_UPRIGHT
        return RgbCalibration(T, int(round(offset * 1e9)), path)
    raise EgoExoError(path, f"no {layout.RGB_LABEL!r} calibration in any record")


def _parse_stringified(text: str):
    # projectaria_tools fixes True/False/quotes and parses JSON; a Python
    # literal parse is the same thing done robustly.
    try:
        return json.loads(text.replace("True", "true").replace("False", "false").replace("'", '"'))
    except ValueError:
        return ast.literal_eval(text)


def _se3_from_json(doc) -> np.ndarray:
    t = [float(v) for v in doc["Translation"]]
    w, (x, y, z) = doc["UnitQuaternion"]
    q = np.array([x, y, z, w], np.float64)
    if len(t) != 3 or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-6:
        raise ValueError(f"bad transform {doc}")
    return geometry.pose_from_mps(t, q)


# ---------------------------------------------------------------------------
# Video
# ---------------------------------------------------------------------------


class RgbVideo:
    """An MP4 opened with PyAV: `with RgbVideo(path) as v: v.fps; v.frames()`.

    `fps` is the container's average rate. `frames()` decodes every frame in
    order, yielding (index, av.VideoFrame); decoding all of them is also what
    counts them (container frame counts are not always filled in). FFmpeg
    errors, on opening or mid-stream, become `EgoExoError`s, and so does a file
    whose boxes run past its end (cut short, it may end without an FFmpeg error).
    """

    def __init__(self, path):
        self.path = Path(path)
        self._container = None

    def __enter__(self) -> RgbVideo:
        if not self.path.exists():
            raise EgoExoError(self.path, "file not found")
        try:
            self._container = av.open(str(self.path))
            if not self._container.streams.video:
                raise EgoExoError(self.path, "has no video stream")
            self._stream = self._container.streams.video[0]
            self._stream.thread_type = "AUTO"
            rate = self._stream.average_rate or self._stream.guessed_rate
        except av.FFmpegError as e:
            self.__exit__()
            raise EgoExoError(self.path, f"corrupt or unreadable video ({e})") from e
        except EgoExoError:
            self.__exit__()
            raise
        if not rate or float(rate) <= 0:
            self.__exit__()
            raise EgoExoError(self.path, "has no frame rate")
        self._fps = float(rate)
        return self

    def __exit__(self, *exc) -> None:
        if self._container is not None:
            self._container.close()
            self._container = None

    @property
    def fps(self) -> float:
        return self._fps

    def frames(self) -> Iterator[tuple[int, av.VideoFrame]]:
        count = 0
        try:
            for frame in self._container.decode(self._stream):
                yield count, frame
                count += 1
        except av.FFmpegError as e:
            raise EgoExoError(
                self.path, f"corrupt video: decoding failed after {count} frames ({e})"
            ) from e
        if count == 0:
            raise EgoExoError(self.path, "corrupt video: no decodable frames")
        missing = _bytes_cut_off(self.path)
        if missing:  # a file cut after its index (faststart) may end without an FFmpeg error
            raise EgoExoError(
                self.path,
                f"corrupt video: decoding failed after {count} frames (the file ends "
                f"{missing} bytes before its last box does: cut short)",
            )


def frame_image(frame: av.VideoFrame) -> Image.Image:
    """A decoded frame as an 8-bit RGB image, by the project's one rule (`slapjax.images`).

    8-bit video is FFmpeg's conversion to rgb24, as it always was. Deeper video (10-bit
    HEVC, 16-bit FFV1, ...) is converted to 16-bit RGB and its high byte kept, the rule of a
    16-bit PNG, rather than to rgb24 directly, where swscale's rounding and dithering put
    some pixels one level off the 8-bit original.
    """
    if max(c.bits for c in frame.format.components) <= 8:
        return frame.to_image()
    return Image.fromarray(images.rgb8(frame.to_ndarray(format="rgb48le")))


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def _bytes_cut_off(path: Path) -> int:
    """How many bytes an ISO-BMFF (MP4) file's top-level boxes claim past its end (0: none).

    Each box starts with a 32-bit big-endian size (1: a 64-bit size follows the
    type; 0: the box runs to the end of the file) and a 4-byte type.
    """
    end = path.stat().st_size
    offset = 0
    with open(path, "rb") as f:
        while offset + 8 <= end:
            f.seek(offset)
            size, header = int.from_bytes(f.read(4), "big"), 8
            f.read(4)  # the type
            if size == 1:
                size, header = int.from_bytes(f.read(8), "big"), 16
            if size == 0:
                return 0
            if size < header:  # not a box: not an MP4 we can judge; FFmpeg has had its say
                return 0
            offset += size
    return max(0, offset - end)


def _json_type(value) -> str:
    """The JSON name of a parsed value's type, for messages."""
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}
    if value is None:
        return "null"
    return names.get(type(value), "a number" if isinstance(value, (int, float)) else "?")


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise EgoExoError(path, "file not found") from e
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise EgoExoError(path, f"unreadable JSON ({e})") from e

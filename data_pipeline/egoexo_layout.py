"""The Ego-Exo4D on-disk layout: file names, trajectory columns, camera rotations.

The constants that the reader (`data_pipeline.egoexo`) and the writer
(`data_pipeline.egoexo_writer`) share, so that the tests and the synthetic
kitchens write what the real reader reads. The layout itself (which file
holds what, clocks, calibration conventions) is described in
docs/egoexo4d-format.md.
"""

from __future__ import annotations

import re

import numpy as np

# ---------------------------------------------------------------------------
# Format constants shared by the reader and the writer.
# ---------------------------------------------------------------------------

TAKES_JSON = "takes.json"
KEYSTEP_FILES = {"train": "annotations/keystep_train.json", "val": "annotations/keystep_val.json"}
TIMESYNC_CSV = "timesync.csv"
TRAJECTORY_CSV = "trajectory/closed_loop_trajectory.csv"
ONLINE_CALIBRATION = "trajectory/online_calibration.jsonl"
REPHRASINGS_JSON = "rephrasings.json"
RGB_STREAM_ID = "214-1"
RGB_LABEL = "camera-rgb"

# The closed-loop trajectory columns, in projectaria_tools' order.
CLOSED_LOOP_COLUMNS = (
    "graph_uid",
    "tracking_timestamp_us",
    "utc_timestamp_ns",
    "tx_world_device",
    "ty_world_device",
    "tz_world_device",
    "qx_world_device",
    "qy_world_device",
    "qz_world_device",
    "qw_world_device",
    "device_linear_velocity_x_device",
    "device_linear_velocity_y_device",
    "device_linear_velocity_z_device",
    "angular_velocity_x_device",
    "angular_velocity_y_device",
    "angular_velocity_z_device",
    "gravity_x_world",
    "gravity_y_world",
    "gravity_z_world",
    "quality_score",
)

# R_raw_upright: the upright MP4 camera axes (x right, y down) expressed in the
# raw VRS RGB camera axes (x ~ wearer-down, y ~ wearer-left); both have z on
# the optical axis. It is rotZ(-90 deg), the transform projectaria_tools'
# `rotate_camera_calib_cw90deg` applies: T_device_upright = T_device_raw @ R.
R_RAW_UPRIGHT = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

# Rows of timesync.csv before a capture's first take, so that no take starts at
# row 0 (real takes start deep into their capture).
TIMESYNC_LEAD_IN_ROWS = 5
# A non-ego camera listed (first) in every capture, as real captures list
# their GoPros: a reader must pick the ego camera by `is_ego`.
EXO_CAM_ID = "cam01"


def upright_rgb_in_device() -> np.ndarray:
    """T_device_rgb of an upright RGB camera at the device origin, looking along device z."""
    T = np.eye(4)
    T[:3, :3] = R_RAW_UPRIGHT
    return T


def capture_name_of(take_name: str) -> str:
    return re.sub(r"_\d+$", "", take_name)

"""Rigid transforms and the gravity-aligned egocentric frame.

Conventions (docs/conventions.md, "Frames"): the world frame is metric,
right-handed and +z up. `T_a_b` is a 4x4 homogeneous matrix mapping points
from frame b into frame a, so `T_a_c = T_a_b @ T_b_c`.

The egocentric frame of an image has its origin at the camera centre, +z the
world up, +x the camera's viewing direction projected onto the ground plane and
+y = z x x (the viewer's left). Pitch and roll are dropped, yaw is kept, so
`p_ego = Rz(yaw)^T (p_world - c)`.

All functions are NumPy and vectorised over leading batch dimensions; scipy is imported
only by the two quaternion functions, so `slapjax.fusion` (which the PyTorch predictor
uses) needs NumPy alone.
"""

from __future__ import annotations

import numpy as np

# Below this horizontal length the optical axis counts as vertical and the yaw
# is taken from the image's "up" direction instead (see `camera_yaw`).
_VERTICAL_EPS = 1e-6


def pose_from_mps(translation, quat_xyzw) -> np.ndarray:
    """[..., 4, 4] transforms from translations [..., 3] and Hamilton quaternions.

    The quaternion is in MPS file order (x, y, z, w), which is also scipy's
    scalar-last convention. Quaternions are normalised by scipy.
    """
    from scipy.spatial.transform import Rotation  # here: the rest of the module is NumPy only

    translation = np.asarray(translation, np.float64)
    quat = np.asarray(quat_xyzw, np.float64)
    batch = np.broadcast_shapes(translation.shape[:-1], quat.shape[:-1])
    rot = Rotation.from_quat(np.broadcast_to(quat, batch + (4,)).reshape(-1, 4))
    out = np.zeros(batch + (4, 4))
    out[..., :3, :3] = rot.as_matrix().reshape(batch + (3, 3))
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def quat_xyzw(T) -> np.ndarray:
    """Hamilton quaternion (x, y, z, w) of the rotation part of [..., 4, 4]."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, np.float64)
    return (
        Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3))
        .as_quat()
        .reshape(T.shape[:-2] + (4,))
    )


def compose(T_ab, T_bc) -> np.ndarray:
    """T_a_c = T_a_b @ T_b_c, broadcast over batches."""
    return np.matmul(np.asarray(T_ab, np.float64), np.asarray(T_bc, np.float64))


def invert(T) -> np.ndarray:
    """Inverse of rigid transforms [..., 4, 4] (uses R^T rather than a general inverse)."""
    T = np.asarray(T, np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T, points) -> np.ndarray:
    """Applies T [..., 4, 4] to points [..., 3]."""
    T = np.asarray(T, np.float64)
    points = np.asarray(points, np.float64)
    return np.einsum("...ij,...j->...i", T[..., :3, :3], points) + T[..., :3, 3]


def yaw_matrix(yaw) -> np.ndarray:
    """Rz(yaw) [..., 3, 3]: rotation about world +z by `yaw` radians."""
    yaw = np.asarray(yaw, np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack(
        [np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2
    )


def camera_yaw(R_world_cam, image_up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """Yaw [...] of cameras whose optical axis is the camera frame's +z.

    The yaw is the heading of the optical axis projected onto the ground plane,
    measured from world +x towards world +y. When the camera looks (almost)
    straight up or down that projection vanishes; the heading then comes from
    `image_up`, the camera-frame direction of the image's top edge (OpenCV-style
    upright images: (0, -1, 0); raw Aria RGB, which is rotated 90 degrees:
    (-1, 0, 0)). Looking down, the image top points where the viewer faces;
    looking up, it points behind, so its sign is flipped. Both rules agree in
    the limit, so the yaw is continuous as the pitch passes through vertical.
    """
    R = np.asarray(R_world_cam, np.float64)
    forward = R[..., :, 2]
    up = np.einsum("...ij,j->...i", R, np.asarray(image_up, np.float64))
    horizontal = np.linalg.norm(forward[..., :2], axis=-1)
    # forward.z < 0 (looking down): the image top leans the way the viewer faces.
    fallback = np.where((forward[..., 2] < 0)[..., None], up, -up)
    heading = np.where((horizontal < _VERTICAL_EPS)[..., None], fallback, forward)
    return np.arctan2(heading[..., 1], heading[..., 0])


def ego_frame(T_world_cam, image_up=(0.0, -1.0, 0.0)):
    """(origin [..., 3], yaw [...]) of the egocentric frames of camera poses."""
    T = np.asarray(T_world_cam, np.float64)
    return T[..., :3, 3].copy(), camera_yaw(T[..., :3, :3], image_up)


def T_world_ego(origin, yaw) -> np.ndarray:
    """[..., 4, 4] transform from an egocentric frame to the world."""
    origin = np.asarray(origin, np.float64)
    yaw = np.asarray(yaw, np.float64)
    batch = np.broadcast_shapes(origin.shape[:-1], yaw.shape)
    out = np.zeros(batch + (4, 4))
    out[..., :3, :3] = yaw_matrix(yaw)
    out[..., :3, 3] = origin
    out[..., 3, 3] = 1.0
    return out


def world_to_ego(points, origin, yaw) -> np.ndarray:
    """p_ego = Rz(yaw)^T (p_world - origin); broadcasts points against frames."""
    d = np.asarray(points, np.float64) - np.asarray(origin, np.float64)
    return np.einsum("...ji,...j->...i", yaw_matrix(yaw), d)


def ego_to_world(points, origin, yaw) -> np.ndarray:
    """Inverse of `world_to_ego`."""
    p = np.asarray(points, np.float64)
    return np.einsum("...ij,...j->...i", yaw_matrix(yaw), p) + np.asarray(origin, np.float64)


def wrap_angle(a) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi

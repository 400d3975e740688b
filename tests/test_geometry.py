"""Rigid transforms and the gravity-aligned egocentric frame."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slapjax import geometry


def camera_pose(yaw, pitch, roll, position):
    """World-from-camera pose for an upright OpenCV camera (x right, y down, z forward).

    The camera first looks along world +x (level), then is yawed about world z,
    pitched down by `pitch` and rolled about its optical axis by `roll`.
    """
    # Level camera looking along +x: z_cam = +x, x_cam = -y (right), y_cam = -z (down).
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R = (
        Rotation.from_euler("z", yaw)
        * Rotation.from_matrix(level)
        * Rotation.from_euler("x", -pitch)
        * Rotation.from_euler("z", roll)
    ).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return T


def test_pose_from_mps_uses_xyzw_order_and_composes():
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()  # scipy: x, y, z, w
    T = geometry.pose_from_mps([1.0, 2.0, 3.0], q)
    np.testing.assert_allclose(
        geometry.transform_points(T, [1.0, 0.0, 0.0]), [1.0, 3.0, 3.0], atol=1e-12
    )
    np.testing.assert_allclose(geometry.quat_xyzw(T), q, atol=1e-12)
    T2 = geometry.pose_from_mps(np.zeros((4, 3)), np.tile(q, (4, 1)))
    assert T2.shape == (4, 4, 4)
    both = geometry.compose(T, geometry.invert(T))
    np.testing.assert_allclose(both, np.eye(4), atol=1e-12)


def test_world_ego_round_trip_batched():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(10, 6, 3))
    origin, yaw = rng.normal(size=(10, 1, 3)), rng.uniform(-np.pi, np.pi, size=(10, 1))
    back = geometry.ego_to_world(geometry.world_to_ego(p, origin, yaw), origin, yaw)
    np.testing.assert_allclose(back, p, atol=1e-12)
    T = geometry.T_world_ego(origin[:, 0], yaw[:, 0])
    np.testing.assert_allclose(
        geometry.transform_points(T[:, None], geometry.world_to_ego(p, origin, yaw)), p, atol=1e-12
    )


def test_known_yaw_and_ego_axes():
    T = camera_pose(np.pi / 2, 0.0, 0.0, [1.0, 1.0, 1.6])  # looking along world +y
    origin, yaw = geometry.ego_frame(T)
    assert yaw == pytest.approx(np.pi / 2)
    # A point 2 m in front of the viewer and 1 m to its left.
    p_world = np.array([1.0 - 1.0, 1.0 + 2.0, 0.0])
    np.testing.assert_allclose(
        geometry.world_to_ego(p_world, origin, yaw), [2.0, 1.0, -1.6], atol=1e-12
    )


@pytest.mark.parametrize("yaw", [-2.5, 0.0, 0.7, 3.0])
def test_pitch_and_roll_do_not_change_the_ego_frame(yaw):
    ref = geometry.ego_frame(camera_pose(yaw, 0.0, 0.0, [0.5, -0.2, 1.7]))
    for pitch, roll in [(0.6, 0.0), (0.9, 0.25), (-0.3, -0.2), (1.4, 0.1)]:
        origin, y = geometry.ego_frame(camera_pose(yaw, pitch, roll, [0.5, -0.2, 1.7]))
        np.testing.assert_allclose(origin, ref[0])
        assert geometry.wrap_angle(y - ref[1]) == pytest.approx(0.0, abs=1e-9)


def test_looking_straight_down_keeps_the_heading():
    # At exactly -90 degrees pitch the optical axis has no horizontal part; the
    # image's top edge still points the way the viewer faces.
    for yaw in [0.3, -1.2]:
        straight = geometry.ego_frame(camera_pose(yaw, np.pi / 2, 0.0, [0, 0, 1.5]))[1]
        nearly = geometry.ego_frame(camera_pose(yaw, np.pi / 2 - 1e-3, 0.0, [0, 0, 1.5]))[1]
        assert geometry.wrap_angle(straight - yaw) == pytest.approx(0.0, abs=1e-9)
        assert geometry.wrap_angle(nearly - yaw) == pytest.approx(0.0, abs=1e-6)

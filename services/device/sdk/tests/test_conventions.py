"""ARKit / ARCore conventions to arcoord's: viewing direction, image axes, handedness, round trips, IMU signs."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.geometry import invert_transform, make_transform, so3_exp
from arcoord.device.sdk import conventions as cv


def random_gl_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(so3_exp(rng.normal(0, 1.5, 3)), rng.normal(0, 2, 3))


def in_camera(T_local_cam: np.ndarray, p_local) -> np.ndarray:
    return (invert_transform(T_local_cam) @ np.append(p_local, 1.0))[:3]


@pytest.mark.parametrize("convert", [cv.from_arkit, cv.from_arcore])
def test_identity_pose_looks_along_minus_z_with_image_y_down(convert):
    # ARKit/ARCore: the camera at the origin looks along world -z, its y (up) is world +y
    T = convert(np.eye(4))
    R = T[:3, :3]
    assert np.allclose(R[:, 2], [0, 0, -1])  # arcoord's z (forward) is the viewing direction
    assert np.allclose(R[:, 1], [0, -1, 0])  # y down: against the platform's world up
    assert np.allclose(R[:, 0], [1, 0, 0])  # x right stays
    # a point 2 m ahead is in front (z > 0); a point above it is in the upper image half (y < 0)
    assert np.allclose(in_camera(T, [0, 0, -2]), [0, 0, 2])
    assert in_camera(T, [0, 0.5, -2])[1] < 0
    assert in_camera(T, [0.5, 0, -2])[0] > 0


@pytest.mark.parametrize("seed", range(5))
def test_rotations_stay_right_handed_and_the_view_direction_is_kept(seed):
    T_gl = random_gl_pose(seed)
    T = cv.from_arkit(T_gl)
    R = T[:3, :3]
    assert np.isclose(np.linalg.det(R), 1.0) and np.allclose(R.T @ R, np.eye(3))
    assert np.allclose(np.cross(R[:, 0], R[:, 1]), R[:, 2])  # x cross y = z: right-handed
    assert np.allclose(R[:, 2], -T_gl[:3, 2])  # forward = the GL camera's -z
    assert np.allclose(T[:3, 3], T_gl[:3, 3])  # same camera centre
    assert np.allclose(cv.to_arkit(T), T_gl)
    assert np.allclose(cv.to_arcore(cv.from_arcore(T_gl, "z_up"), "z_up"), T_gl)


def test_z_up_world_puts_gravity_along_minus_z():
    T = cv.from_arkit(np.eye(4), world="z_up")
    R = T[:3, :3]
    assert np.allclose(R[:, 1], [0, 0, -1])  # image down = world down
    assert np.allclose(R[:, 2], [0, 1, 0])  # ARKit's initial viewing direction -z becomes +y
    assert np.isclose(np.linalg.det(cv.T_ZUP_YUP[:3, :3]), 1.0)
    with pytest.raises(Exception, match="world"):
        cv.from_arkit(np.eye(4), world="x_up")


def test_arcore_pose_quaternion_is_xyzw_and_matrices_are_column_major():
    # a quarter turn to the left about world y: the camera then looks along world -x
    s = np.sqrt(0.5)
    T_gl = cv.arcore_pose([1.0, 2.0, 3.0], [0.0, s, 0.0, s])
    T = cv.from_arcore(T_gl)
    assert np.allclose(T[:3, 2], [-1, 0, 0]) and np.allclose(T[:3, 3], [1, 2, 3])
    columns = T_gl.T.reshape(-1)  # what ARCore's Pose.toMatrix and ARKit's simd_float4x4 give
    assert np.allclose(cv.from_columns(columns), T_gl)
    assert np.allclose(cv.from_columns(columns)[:3, 3], [1, 2, 3])
    with pytest.raises(Exception, match="16"):
        cv.from_columns(np.zeros(12))


def test_core_motion_acceleration_becomes_specific_force():
    # lying face up: Core Motion reports (0, 0, -1) g; Android and arcoord (specific force) +9.81 on z
    assert np.allclose(cv.accel_from_core_motion([0.0, 0.0, -1.0]), [0, 0, cv.STANDARD_GRAVITY_M_S2])

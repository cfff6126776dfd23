"""From ARKit's and ARCore's conventions to arcoord's, and back.

ARKit and ARCore use the OpenGL camera: x right, y up, z backward (the camera looks along -z); their
world has y up (against gravity), and both are right-handed. arcoord's camera is the computer-vision
one: x right, y down, z forward (right-handed). The two cameras differ by a half turn about x:
``T_glcam_cam = diag(1, -1, -1, 1)``.

A device's local frame may stay the platform's world (``world="y_up"``, default) or be turned so
gravity is along -z (``world="z_up"``, as EuRoC and most SLAM engines' metric frames), x unchanged.

Raw platform transforms: ARKit's ``simd_float4x4`` and ARCore's ``Pose.toMatrix`` are column-major
(``from_columns``); ARCore also gives translation + quaternion (x, y, z, w) (``arcore_pose``).

IMU: both platforms' sensor frames are x right, y up, z out of the screen (portrait). Android's
``TYPE_ACCELEROMETER`` is the specific force in m/s^2 (+9.81 on z lying face up), as arcoord's IMU
samples; Core Motion's raw accelerometer reports the opposite sign in g (-1 on z lying face up):
``accel_from_core_motion``. Gyroscopes are rad/s, right-handed, on both.
"""

from __future__ import annotations

import numpy as np

from arcoord.common.errors import ArcoordError
from arcoord.common.geometry import invert_transform, make_transform, rotation_from_quat_wxyz

STANDARD_GRAVITY_M_S2 = 9.80665

# arcoord's camera (x right, y down, z forward) in the OpenGL camera of ARKit/ARCore: a half turn about x.
T_GLCAM_CAM = np.diag([1.0, -1.0, -1.0, 1.0])
# A y-up world (ARKit/ARCore) seen from a z-up one: x stays, up (y) becomes z, backward (z) becomes -y.
T_ZUP_YUP = make_transform(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), np.zeros(3))

_WORLDS = {"y_up": np.eye(4), "z_up": T_ZUP_YUP}


def _T_local_world(world: str) -> np.ndarray:
    try:
        return _WORLDS[world]
    except KeyError:
        raise ArcoordError(f"world {world!r} must be one of {sorted(_WORLDS)}") from None


def from_columns(values) -> np.ndarray:
    """A 4x4 transform from 16 numbers in column-major order (ARKit simd_float4x4, ARCore Pose.toMatrix)."""
    T = np.asarray(values, dtype=float).reshape(-1)
    if T.size != 16:
        raise ArcoordError(f"a column-major 4x4 transform needs 16 numbers, got {T.size}")
    return T.reshape(4, 4).T.copy()


def arcore_pose(translation_m, quat_xyzw) -> np.ndarray:
    """The 4x4 transform of an ARCore ``Pose`` (``getTranslation``, ``getRotationQuaternion`` x, y, z, w)."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float)
    return make_transform(rotation_from_quat_wxyz(np.array([w, x, y, z])), np.asarray(translation_m, dtype=float))


def from_arkit(T_world_glcam: np.ndarray, world: str = "y_up") -> np.ndarray:
    """arcoord's T_local_cam from ARKit's camera transform (``ARCamera.transform``, T_world_glcam)."""
    return _T_local_world(world) @ np.asarray(T_world_glcam, dtype=float) @ T_GLCAM_CAM


def to_arkit(T_local_cam: np.ndarray, world: str = "y_up") -> np.ndarray:
    """The inverse of ``from_arkit``: a pose (or anchor) back in ARKit's world and camera convention."""
    return invert_transform(_T_local_world(world)) @ np.asarray(T_local_cam, dtype=float) @ T_GLCAM_CAM


def from_arcore(T_world_glcam: np.ndarray, world: str = "y_up") -> np.ndarray:
    """arcoord's T_local_cam from ARCore's camera pose (``Camera.getPose()``): the same conventions as ARKit.

    Use the camera's pose (OpenGL camera), not ``getDisplayOrientedPose`` (turned with the screen).
    """
    return from_arkit(T_world_glcam, world)


def to_arcore(T_local_cam: np.ndarray, world: str = "y_up") -> np.ndarray:
    return to_arkit(T_local_cam, world)


def accel_from_core_motion(accel_g) -> np.ndarray:
    """Specific force in m/s^2 (arcoord, Android) from Core Motion's raw accelerometer, in g with gravity's sign."""
    return -STANDARD_GRAVITY_M_S2 * np.asarray(accel_g, dtype=float)

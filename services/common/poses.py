"""Bus ``Pose`` messages (position + quaternion wxyz) to and from 4x4 transforms."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import make_transform, quat_wxyz_from_rotation, rotation_from_quat_wxyz


def pose_matrix(pose) -> np.ndarray:
    """The 4x4 transform of a ``bus_pb2.Pose``."""
    q = np.array([pose.qw, pose.qx, pose.qy, pose.qz], dtype=float)
    p = np.array([pose.position_m.x, pose.position_m.y, pose.position_m.z], dtype=float)
    return make_transform(rotation_from_quat_wxyz(q), p)


def set_pose(pose, T: np.ndarray) -> None:
    """Write the 4x4 transform ``T`` into a ``bus_pb2.Pose``."""
    T = np.asarray(T, dtype=float)
    pose.position_m.x, pose.position_m.y, pose.position_m.z = (float(v) for v in T[:3, 3])
    pose.qw, pose.qx, pose.qy, pose.qz = (float(v) for v in quat_wxyz_from_rotation(T[:3, :3]))

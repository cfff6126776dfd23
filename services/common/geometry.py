"""Rigid-body helpers on numpy arrays: rotations, quaternions (w, x, y, z) and 4x4 transforms.

Conventions used across arcoord: ``T_a_b`` maps points from frame ``b`` into frame ``a``
(``p_a = T_a_b @ p_b``); quaternions are Hamilton, scalar first (``quat_wxyz``);
every function accepts a single item or a stack along the first axis.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _rotation_entries(w, x, y, z) -> list:
    """The nine entries (row-major) of the rotation of a unit quaternion, for scalars or arrays alike."""
    return [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip


def rotation_from_quat_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices (…, 3, 3) from unit quaternions (…, 4) in w, x, y, z order (normalised first)."""
    # written out: scipy's Rotation costs about 100 us for one quaternion, and the bus converts one per pose
    q = np.asarray(quat_wxyz, dtype=float)
    if q.shape == (4,):  # one quaternion: Python floats beat numpy's per-call overhead
        w, x, y, z = q.tolist()
        norm2 = w * w + x * x + y * y + z * z
        if not norm2 > 0.0:
            raise ValueError(f"not a rotation quaternion: {q.tolist()}")
        n = norm2**-0.5
        return np.array(_rotation_entries(w * n, x * n, y * n, z * n)).reshape(3, 3)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(norm > 0.0):
        raise ValueError("not rotation quaternions: a zero norm")
    q = q / norm
    R = np.stack(_rotation_entries(*np.moveaxis(q, -1, 0)), axis=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def quat_wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (…, 4), w first and w >= 0, from rotation matrices (…, 3, 3)."""
    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat(scalar_first=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transforms (…, 4, 4) from rotations (…, 3, 3) and translations (…, 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (…, 4, 4), using the rotation's transpose."""
    T = np.asarray(T, dtype=float)
    R_inv = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(R_inv, -np.einsum("...ij,...j->...i", R_inv, T[..., :3, 3]))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one transform (4, 4) to points (N, 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices (…, 3, 3) such that ``skew(a) @ b == cross(a, b)``."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def so3_exp(omega_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (axis * angle, radians)."""
    return Rotation.from_rotvec(np.asarray(omega_rad, dtype=float)).as_matrix()


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, radians) from rotation matrices."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_rotvec()


def rotation_angle_rad(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices in radians, robust near 0 and pi."""
    return np.linalg.norm(so3_log(R), axis=-1)


def rotation_fitting(cov_yx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation R that best maps centred points x onto centred y, from their cross-covariance mean(y x^T)
    (Kabsch's step of Umeyama's alignment), and the singular values of ``cov_yx`` with the sign of a reflection
    folded into the smallest (their sum is then tr(R^T cov_yx))."""
    u, d, vt = np.linalg.svd(cov_yx)
    signs = np.array([1.0, 1.0, 1.0 if np.linalg.det(u) * np.linalg.det(vt) >= 0.0 else -1.0])
    return (u * signs) @ vt, d * signs

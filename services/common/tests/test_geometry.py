"""Quaternions to rotations, written out, against scipy's reference (one quaternion and many)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from arcoord.common.geometry import quat_wxyz_from_rotation, rotation_from_quat_wxyz


def test_rotations_from_quaternions_match_scipy_normalised_for_one_and_many():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4)) * rng.uniform(0.5, 2.0, size=(50, 1))  # not unit: normalised first
    expected = Rotation.from_quat(q, scalar_first=True).as_matrix()
    assert np.abs(rotation_from_quat_wxyz(q) - expected).max() < 1e-12
    assert np.abs(rotation_from_quat_wxyz(q.reshape(5, 10, 4)) - expected.reshape(5, 10, 3, 3)).max() < 1e-12
    for one, R in zip(q[:5], expected[:5]):
        assert rotation_from_quat_wxyz(one).shape == (3, 3)
        assert np.abs(rotation_from_quat_wxyz(list(one)) - R).max() < 1e-12
    unit = quat_wxyz_from_rotation(expected)
    assert np.abs(rotation_from_quat_wxyz(unit) - expected).max() < 1e-12
    for zero in (np.zeros(4), np.zeros((2, 4))):
        with pytest.raises(ValueError):
            rotation_from_quat_wxyz(zero)

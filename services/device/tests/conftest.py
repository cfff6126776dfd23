"""Fixtures of the device tests: the shared real data (skipped when absent) and fake motions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from arcoord.common.geometry import quat_wxyz_from_rotation, so3_exp
from arcoord.device.synth.motion import BodyMotion


@pytest.fixture(scope="session")
def make_constant_rate_motion() -> Callable[..., BodyMotion]:
    """Factory of a motion rotating at a constant body rate from a tilted start, moving on a parabola."""

    def make(
        omega_body_rad_s=(0.3, -0.5, 0.8),
        seconds: float = 6.0,
        rate_hz: float = 200.0,
        accel_world_m_s2=(0.2, -0.1, 0.05),
    ) -> BodyMotion:
        t = np.linspace(0.0, seconds, int(seconds * rate_hz) + 1)
        R0 = so3_exp(np.array([0.4, -0.2, 1.0]))
        R = R0 @ so3_exp(np.outer(t, omega_body_rad_s))
        p = np.array([1.0, 2.0, 1.5]) + np.outer(t, [0.3, 0.0, -0.1]) + 0.5 * np.outer(t**2, accel_world_m_s2)
        return BodyMotion.from_samples(t, p, quat_wxyz_from_rotation(R), knot_spacing_s=0.1)

    return make


@pytest.fixture(scope="session")
def make_static_motion() -> Callable[..., BodyMotion]:
    """Factory of a body at rest with a given R_world_body."""

    def make(R_world_body: np.ndarray, seconds: float = 2.0) -> BodyMotion:
        t = np.linspace(0.0, seconds, 101)
        q = np.repeat(quat_wxyz_from_rotation(R_world_body)[None], len(t), axis=0)
        return BodyMotion.from_samples(t, np.tile([0.5, -1.0, 1.2], (len(t), 1)), q, knot_spacing_s=0.2)

    return make

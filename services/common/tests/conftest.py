"""Shared fixtures of arcoord.common's tests: real data folders and fake trajectories."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pytest

from arcoord.common.geometry import make_transform, quat_wxyz_from_rotation, so3_exp
from arcoord.common.trajectory import Trajectory

# A realistic Unix-epoch start (EuRoC V1_01), so float-second round-off is exercised too.
T0_NS = 1_403_715_273_262_140_000


# ----------------------------------------------------------------------------------------------
# Fake trajectories


def smooth_handheld_trajectory(
    n: int = 1500, rate_hz: float = 100.0, seed: int = 0, pause: tuple[int, int] | None = None
) -> Trajectory:
    """Handheld-like motion: metre-scale sinusoids in position, mostly yaw, small roll and pitch.

    ``pause`` = (first, last) pose indices during which the body stands exactly still.
    """
    rng = np.random.default_rng(seed)
    time_s = np.arange(n) / rate_hz
    t = time_s.copy()  # motion parameter: stops during the pause
    if pause is not None:
        a, b = pause
        t[a : b + 1] = t[a]
        t[b + 1 :] -= t[b + 1] - t[a] - 1.0 / rate_hz
    freq = rng.uniform(0.05, 0.3, (3, 3))
    amp = rng.uniform(0.3, 1.5, (3, 3)) * np.array([[1.0], [1.0], [0.3]])
    phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
    waves = amp[:, :, None] * np.sin(2 * np.pi * freq[:, :, None] * t + phase[:, :, None])
    positions = waves.sum(axis=1).T + np.array([0.5, -0.3, 1.4])
    yaw = 1.5 * np.sin(2 * np.pi * 0.07 * t + phase[0, 0])
    roll_pitch = 0.15 * np.sin(2 * np.pi * np.outer(t, freq[:2, 0]) + phase[1, :2])
    rotvec = np.column_stack([roll_pitch, yaw])
    stamps = T0_NS + np.round(time_s * 1e9).astype(np.int64)
    return Trajectory(stamps, positions, quat_wxyz_from_rotation(so3_exp(rotvec)))


def noisy_estimate(
    gt: Trajectory,
    seed: int = 1,
    T_est_gt: np.ndarray | None = None,
    scale: float = 1.0,
    pos_noise_m: float = 0.01,
    rot_noise_rad: float = 0.005,
    drift_m_per_step: float = 0.0005,
    jitter_s: float = 0.002,
    drop_share: float = 0.1,
    gap: tuple[int, int] | None = (400, 480),
) -> Trajectory:
    """An estimate of ``gt``: white noise plus random-walk drift, expressed in another frame.

    The estimate's positions are ``scale`` x those of ``gt`` mapped by ``T_est_gt`` (so a Sim(3)
    fit finds scale 1 / ``scale``); stamps jitter by up to ``jitter_s``; a random share of poses
    and the index range ``gap`` (tracking lost) are missing.
    """
    rng = np.random.default_rng(seed)
    keep = rng.random(len(gt)) >= drop_share
    if gap is not None:
        keep[gap[0] : gap[1]] = False
    g = gt.select(keep)
    drift = np.cumsum(rng.normal(0.0, drift_m_per_step, (len(g), 3)), axis=0)
    positions = g.positions_m + drift + rng.normal(0.0, pos_noise_m, (len(g), 3))
    rotations = g.rotations @ so3_exp(rng.normal(0.0, rot_noise_rad, (len(g), 3)))
    T = np.eye(4) if T_est_gt is None else np.asarray(T_est_gt)
    positions = scale * (positions @ T[:3, :3].T + T[:3, 3])
    rotations = T[:3, :3] @ rotations
    stamps = g.stamps_ns + np.round(rng.uniform(-jitter_s, jitter_s, len(g)) * 1e9).astype(np.int64)
    order = np.argsort(stamps, kind="stable")
    stamps, positions, rotations = stamps[order], positions[order], rotations[order]
    unique = np.concatenate([[True], np.diff(stamps) > 0])
    return Trajectory(stamps[unique], positions[unique], quat_wxyz_from_rotation(rotations[unique]))


@pytest.fixture
def make_smooth_trajectory() -> Callable[..., Trajectory]:
    """Factory: ``make_smooth_trajectory(n=1500, rate_hz=100, seed=0, pause=None)``."""
    return smooth_handheld_trajectory


@pytest.fixture
def make_noisy_estimate() -> Callable[..., Trajectory]:
    """Factory: ``make_noisy_estimate(gt, seed=1, T_est_gt=None, scale=1.0, ...)``."""
    return noisy_estimate


@pytest.fixture
def known_offset() -> np.ndarray:
    """A generic rigid transform T_est_gt (rotation about a tilted axis, metre translation)."""
    return make_transform(so3_exp(np.array([0.3, -0.2, 1.1])), np.array([1.0, -2.0, 0.5]))

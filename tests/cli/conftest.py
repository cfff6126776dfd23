"""Fixtures of the CLI tests: small TUM files written to tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arcoord.common.geometry import make_transform, quat_wxyz_from_rotation, so3_exp
from arcoord.common.trajectory import Trajectory, write_tum


def figure_eight_trajectory(n: int = 600, rate_hz: float = 30.0) -> Trajectory:
    """A body walking a 2 m figure eight at 1.5 m height, looking along its path."""
    t = np.arange(n) / rate_hz
    w = 2 * np.pi / (n / rate_hz)
    positions = np.column_stack([2.0 * np.sin(w * t), 1.0 * np.sin(2 * w * t), 1.5 + 0.05 * np.sin(3 * w * t)])
    yaw = np.unwrap(np.arctan2(np.gradient(positions[:, 1]), np.gradient(positions[:, 0])))
    rotvec = np.column_stack([np.zeros(n), np.zeros(n), yaw])
    stamps = 1_662_915_732_374_960_000 + np.round(t * 1e9).astype(np.int64)
    return Trajectory(stamps, positions, quat_wxyz_from_rotation(so3_exp(rotvec)))


@pytest.fixture
def tum_pair(tmp_path: Path) -> tuple[Path, Path]:
    """(ground truth, estimate) TUM files; the estimate is noisy, in another frame, at 0.9 scale."""
    gt = figure_eight_trajectory()
    rng = np.random.default_rng(0)
    T_est_gt = make_transform(so3_exp(np.array([0.0, 0.0, 0.8])), np.array([0.5, 1.0, -0.2]))
    noisy = Trajectory(gt.stamps_ns, gt.positions_m + rng.normal(0, 0.01, gt.positions_m.shape), gt.quats_wxyz)
    est = noisy.transformed(T_est_gt, scale=0.9).select(np.arange(5, len(gt) - 3))
    gt_path, est_path = tmp_path / "gt.txt", tmp_path / "est.txt"
    write_tum(gt_path, gt)
    write_tum(est_path, est)
    return gt_path, est_path


@pytest.fixture(scope="session")
def euroc_excerpt_and_tum(euroc_excerpt: Path, trajectory_path) -> tuple[Path, Path]:
    """The real EuRoC V1_01 excerpt folder and the same sequence's TUM ground truth (shared data)."""
    return euroc_excerpt, trajectory_path("V1_01_easy.txt")

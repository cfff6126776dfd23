"""The selector's features and targets: IMU statistics, engine blocks, the schema check, future RPE."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.geometry import make_transform
from arcoord.common.trajectory import Trajectory
from arcoord.selector.features import (
    ENGINE_FEATURES,
    FRAME_FEATURES,
    EngineSample,
    FeatureBuilder,
    FeatureSchema,
    FeatureSchemaError,
    future_rpe_m,
    imu_statistics,
)


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_imu_statistics_of_a_known_signal():
    t_ns = np.arange(100, dtype=np.int64) * 5_000_000  # 200 Hz
    gyro = np.tile([0.0, 0.0, 0.3], (100, 1))  # constant turn
    accel = np.column_stack([np.zeros(100), np.zeros(100), 9.81 + 2.0 * t_ns * 1e-9])  # jerk 2 m/s^3
    stats = imu_statistics(t_ns, gyro, accel)
    assert stats[0] == pytest.approx(0.3) and stats[1] == pytest.approx(0.0, abs=1e-12)
    assert stats[2] == pytest.approx(9.81 + 2.0 * t_ns.mean() * 1e-9)
    assert stats[3] == pytest.approx(2.0 * (t_ns * 1e-9).std())
    assert stats[4] == pytest.approx(2.0)
    np.testing.assert_array_equal(imu_statistics(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3))), 0.0)


def test_the_builders_running_imu_statistics_are_the_windows():
    """Frame by frame, IMU in slices (one repeated stamp, one slice out of order): the row's IMU statistics, kept
    per sample as the IMU arrives, are ``imu_statistics`` of the window's samples in arrival order."""
    rng = np.random.default_rng(3)
    schema = FeatureSchema(("a",), imu_window_s=0.25)
    builder = FeatureBuilder(schema)
    stamps, gyro, accel = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    imu_at = slice(len(FRAME_FEATURES) - 5, len(FRAME_FEATURES))
    for frame in range(60):
        t_ns = np.int64(frame) * 33_333_333 + np.arange(-6, 0) * 5_000_000
        if frame == 20:
            t_ns[3] = t_ns[2]  # no time between two samples: no jerk between them
        if frame == 40:
            t_ns = t_ns - 200_000_000  # a late slice, older than the last one
        g, a = rng.normal(0, 1, (6, 3)), rng.normal(0, 1, (6, 3)) + [0, 0, 9.81]
        builder.add_imu(t_ns, g, a)
        stamps, gyro, accel = np.concatenate([stamps, t_ns]), np.vstack([gyro, g]), np.vstack([accel, a])
        frame_ns = int(frame * 33_333_333)
        kept = stamps >= frame_ns - int(0.25e9)
        stamps, gyro, accel = stamps[kept], gyro[kept], accel[kept]
        window = stamps <= frame_ns
        expected = imu_statistics(stamps[window], gyro[window], accel[window])
        np.testing.assert_allclose(builder.row(frame_ns, 100.0, {})[imu_at], expected, rtol=1e-9, atol=1e-12)


def sample(state="TRACKING", epoch=0, tracked=200, inliers=150) -> EngineSample:
    return EngineSample(state, True, epoch, tracked, inliers, 0.8, 6.0)


def test_rows_follow_the_schema_and_the_imu_window():
    schema = FeatureSchema(("a", "b"), imu_window_s=0.5)
    builder = FeatureBuilder(schema)
    assert len(schema.names) == schema.size == len(FRAME_FEATURES) + 2 * len(ENGINE_FEATURES)
    # one second of a fast turn, then one of rest: the window sees only the last half second
    t_ns = np.arange(400, dtype=np.int64) * 5_000_000
    gyro = np.where(t_ns[:, None] < 1_000_000_000, [0.0, 0.0, 2.0], [0.0, 0.0, 0.0])
    builder.add_imu(t_ns, gyro, np.tile([0.0, 0.0, 9.81], (400, 1)))
    row = builder.row(int(t_ns[-1]), 150.0, {"a": sample(), "b": None})
    assert row.shape == (schema.size,)
    named = dict(zip(schema.names, row))
    assert named["gyro_norm_mean_rad_s"] == 0.0  # the turn is older than the window
    assert named["log_blur"] == pytest.approx(np.log1p(150.0))
    assert named["a.present"] == 1.0 and named["a.tracking"] == 1.0 and named["a.lost"] == 0.0
    assert named["a.inlier_ratio"] == pytest.approx(0.75)
    assert all(named[f"b.{n}"] == 0.0 for n in ENGINE_FEATURES)  # absent engine


def test_time_since_tracking_restarts_with_a_new_epoch_and_after_lost():
    builder = FeatureBuilder(FeatureSchema(("a",)))
    second = 1_000_000_000

    def since(stamp_ns, s):
        return dict(zip(builder.schema.names, builder.row(stamp_ns, 100.0, {"a": s})))["a.log_since_tracking_s"]

    assert since(0, sample()) == 0.0
    assert since(2 * second, sample()) == pytest.approx(np.log1p(2.0))
    assert since(3 * second, sample(epoch=1)) == 0.0  # a new local frame: tracking begins again
    assert since(4 * second, sample(epoch=1)) == pytest.approx(np.log1p(1.0))
    assert since(5 * second, sample("LOST", epoch=1)) == 0.0
    assert since(6 * second, sample(epoch=1)) == 0.0


def test_a_model_of_another_schema_is_refused():
    schema = FeatureSchema(("vio", "direct"))
    stored = schema.to_json()
    assert FeatureSchema.from_json(stored) == schema
    with pytest.raises(FeatureSchemaError, match="names differ"):
        FeatureSchema(("direct", "vio")).check(stored)
    with pytest.raises(FeatureSchemaError, match="version"):
        schema.check({**stored, "version": 0})


def walk(n: int = 60):
    """Ground truth on a turning path at 30 FPS, body poses (N, 4, 4)."""
    stamps = 1_000_000_000 + np.arange(n, dtype=np.int64) * 33_333_333
    T = np.array([make_transform(rot_z(0.02 * i), np.array([0.05 * i, 0.01 * i**1.5, 0.0])) for i in range(n)])
    return Trajectory.from_poses(stamps, T), stamps, T


def test_future_rpe_is_the_error_of_the_motion_over_the_horizon():
    gt, stamps, T = walk()
    n = len(stamps)
    est = T.copy()
    est[:, :3, 3] *= 1.1  # 10 % too long everywhere
    est = np.einsum("ij,njk->nik", make_transform(rot_z(0.7), np.array([3.0, -1.0, 0.5])), est)  # another frame
    ones, zeros = np.ones(n, bool), np.zeros(n, np.int64)
    rpe = future_rpe_m(gt, stamps, est, ones, ones, zeros, horizon=10)
    expected = [np.linalg.norm(0.1 * (np.linalg.inv(T[i]) @ T[i + 10])[:3, 3]) for i in range(n - 10)]
    np.testing.assert_allclose(rpe[: n - 10], expected, rtol=1e-9)
    assert np.isnan(rpe[n - 10 :]).all()
    exact = future_rpe_m(gt, stamps, T, ones, ones, zeros, horizon=10)
    np.testing.assert_allclose(exact[: n - 10], 0.0, atol=1e-12)


def test_future_rpe_is_not_scored_across_epochs_or_without_metric_poses():
    gt, stamps, T = walk()
    n = len(stamps)
    epochs = np.where(np.arange(n) < 30, 0, 1)
    valid = np.ones(n, bool)
    metric = np.ones(n, bool)
    metric[5] = False
    valid[40] = False
    rpe = future_rpe_m(gt, stamps, T, valid, metric, epochs, horizon=10)
    scored = np.isfinite(rpe)
    assert not scored[20:30].any()  # i + 10 lies in the next epoch
    assert not scored[5] and not scored[30] and not scored[40]  # i + 10 = 40 is invalid, 5 not metric
    assert scored[:5].all() and scored[6:20].all() and scored[31:40].all()
    far = future_rpe_m(gt, stamps + 50_000_000, T, valid, metric, epochs, horizon=10)  # no ground truth nearby
    assert np.isnan(far[: n - 10 - 2]).all()

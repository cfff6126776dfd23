"""IMU preintegration on real data: EuRoC V1_01's 145 s of IMU against its ground truth, and gravity at rest."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.datasets.euroc import ImuCalibration, read_euroc, read_groundtruth
from arcoord.common.errors import EngineError
from arcoord.common.geometry import make_transform, rotation_from_quat_wxyz
from arcoord.engines.vio.imu import bias_of, nav_state, preintegrate, preintegration_params


def _rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_preintegration_predicts_real_euroc_ground_truth_over_one_second(euroc_excerpt):
    """Every 0.5 s of V1_01 (drone flight, 145 s), predict 1 s ahead from the ground-truth state and biases.

    Bounds: position p95 under 5 cm and max under 8 cm, rotation p95 under 0.3 deg and max under 0.5 deg
    (measured with the trapezoid and mid-step force: 2.3 / 3.4 / 4.4 cm and 0.10 / 0.22 / 0.31 deg for p50 / p95 /
    max; with each sample held until the next: 2.3 / 3.3 / 4.1 cm, 0.09 / 0.20 / 0.31 deg); they hold the real IMU's
    noise and vibration and the 20 Hz ground truth's own error, and fail for a wrong gravity, frame or sign
    (measured: gravity 9.71 instead of 9.81, position p95 6.8 cm; accelerometer x and y swapped, 6.7 m;
    gyroscope sign flipped, 64 deg).
    """
    sequence = read_euroc(euroc_excerpt)
    gt = read_groundtruth(euroc_excerpt / "groundtruth_V1_01_20hz.csv")
    imu = sequence.imu
    params = preintegration_params(sequence.imu_calibration)
    R = rotation_from_quat_wxyz(gt.quats_wxyz)
    position_errors, rotation_errors = [], []
    window = 20  # 1 s at 20 Hz
    for a in range(0, len(gt.stamps_ns) - window, 10):
        b = a + window
        bias = bias_of(gt.gyro_bias_rad_s[a], gt.accel_bias_m_s2[a])
        pim = preintegrate(
            params, bias, imu.stamps_ns, imu.gyro_rad_s, imu.accel_m_s2, int(gt.stamps_ns[a]), int(gt.stamps_ns[b])
        )
        predicted = pim.predict(nav_state(make_transform(R[a], gt.positions_m[a]), gt.velocities_m_s[a]), bias)
        position_errors.append(np.linalg.norm(predicted.position() - gt.positions_m[b]))
        rotation_errors.append(_rotation_error_deg(predicted.attitude().matrix(), R[b]))
    assert len(position_errors) > 250  # the whole flight, not just the excerpt's resting start
    assert np.percentile(position_errors, 95) < 0.05 and max(position_errors) < 0.08
    assert np.percentile(rotation_errors, 95) < 0.3 and max(rotation_errors) < 0.5


def test_an_imu_at_rest_measures_gravity_and_stays_put():
    """Specific force +g along z with no rotation: gravity cancels, the body neither moves nor turns."""
    stamps = np.arange(0, 2_000_000_001, 5_000_000, dtype=np.int64)  # 2 s at 200 Hz
    gyro = np.zeros((stamps.size, 3))
    accel = np.tile([0.0, 0.0, 9.81], (stamps.size, 1))
    params = preintegration_params(ImuCalibration())
    bias = bias_of(np.zeros(3), np.zeros(3))
    pim = preintegrate(params, bias, stamps, gyro, accel, 0, 2_000_000_000)
    predicted = pim.predict(nav_state(np.eye(4), np.zeros(3)), bias)
    assert np.allclose(predicted.position(), 0.0, atol=1e-9) and np.allclose(predicted.velocity(), 0.0, atol=1e-9)
    assert pim.deltaTij() == pytest.approx(2.0)
    free_fall = preintegrate(params, bias, stamps, gyro, np.zeros_like(accel), 0, 2_000_000_000)
    fallen = free_fall.predict(nav_state(np.eye(4), np.zeros(3)), bias)
    assert fallen.position()[2] == pytest.approx(-0.5 * 9.81 * 4.0, rel=1e-6)  # no specific force: it falls


def test_intervals_without_samples_are_refused():
    params = preintegration_params(ImuCalibration())
    bias = bias_of(np.zeros(3), np.zeros(3))
    stamps = np.array([10, 20, 30], dtype=np.int64)
    zeros = np.zeros((3, 3))
    with pytest.raises(EngineError, match="no IMU sample at or before"):
        preintegrate(params, bias, stamps, zeros, zeros, 5, 25)
    with pytest.raises(EngineError, match="empty"):
        preintegrate(params, bias, stamps, zeros, zeros, 20, 20)
    with pytest.raises(EngineError, match="strictly increasing"):
        preintegrate(params, bias, np.array([10, 10, 30]), zeros, zeros, 10, 25)


def test_readings_linear_in_time_are_integrated_exactly_between_any_two_stamps():
    """Rates ramping linearly, interval ends between samples: the trapezoid is exact where holding each sample lags.

    Yaw rate 2 t rad/s and (no gravity) x acceleration 3 t m/s^2 from 1.0012 s to 2.0033 s at 200 Hz: holding
    each sample until the next would miss 5 mrad of yaw and 7.5 mm/s of velocity (half a period of lag).
    """
    stamps = np.arange(0, 3_000_000_001, 5_000_000, dtype=np.int64)
    t = stamps * 1e-9
    gyro = np.column_stack([np.zeros_like(t), np.zeros_like(t), 2.0 * t])
    accel = np.column_stack([3.0 * t, np.zeros_like(t), np.zeros_like(t)])
    params = preintegration_params(ImuCalibration(), gravity_m_s2=0.0)
    bias = bias_of(np.zeros(3), np.zeros(3))
    t0, t1 = 1_001_200_000, 2_003_300_000
    pim = preintegrate(params, bias, stamps, gyro, accel, t0, t1)
    a, b = t0 * 1e-9, t1 * 1e-9
    yaw = float(pim.deltaRij().rpy()[2])
    assert yaw == pytest.approx(b * b - a * a, abs=1e-6)
    # the body turns while accelerating along its own x: integrate the turning force in the start frame
    s = np.linspace(a, b, 200001)
    heading = s * s - a * a
    force = 3.0 * s * np.array([np.cos(heading), np.sin(heading)])
    velocity = np.trapezoid(force, s, axis=1)
    assert np.allclose(pim.deltaVij()[:2], velocity, atol=2e-4)

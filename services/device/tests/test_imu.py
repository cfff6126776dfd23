"""Synthetic IMU: specific force, dead reckoning against the ground truth, noise and bias statistics."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import rotation_angle_rad, rotation_from_quat_wxyz, so3_exp
from arcoord.device.synth.imu import (
    DEFAULT_BASE_STAMP_NS,
    ImuNoise,
    integrate_imu,
    stamps_ns_from_t_s,
    synthesize_imu,
)
from arcoord.device.synth.motion import BodyMotion
from arcoord.device.synth.trajectories import TRAJECTORIES


def _dead_reckoning_errors(imu, gyro, accel):
    """(max position error m, max rotation error deg) of integrating readings from the true initial state."""
    R_true = rotation_from_quat_wxyz(imu.quats_wxyz)
    R, p, _ = integrate_imu(
        R_true[0], imu.positions_m[0], imu.velocities_m_s[0], imu.t_s, gyro, accel, imu.gravity_m_s2
    )
    rotation_deg = np.degrees(rotation_angle_rad(np.swapaxes(R, 1, 2) @ R_true))
    return np.linalg.norm(p - imu.positions_m, axis=1).max(), rotation_deg.max()


def test_specific_force_at_rest_is_gravity_up_in_the_body(make_static_motion):
    R_world_body = so3_exp(np.array([0.7, -0.3, 2.0]))
    imu = synthesize_imu(make_static_motion(R_world_body), noise=ImuNoise.none())
    up_in_body = R_world_body.T @ np.array([0.0, 0.0, 9.81])
    assert np.abs(imu.true_accel_m_s2 - up_in_body).max() < 1e-9
    assert np.abs(imu.true_gyro_rad_s).max() < 1e-9
    assert np.array_equal(imu.accel_m_s2, imu.true_accel_m_s2) and np.array_equal(imu.gyro_rad_s, imu.true_gyro_rad_s)
    assert np.abs(imu.velocities_m_s).max() < 1e-9


@pytest.mark.parametrize("name", ["walk", "house"])
def test_noise_free_imu_dead_reckons_the_built_in_paths(name):
    motion, _ = TRAJECTORIES[name](seconds=10.0)
    imu = synthesize_imu(motion, rate_hz=200.0, noise=ImuNoise.none())
    position_error_m, rotation_error_deg = _dead_reckoning_errors(imu, imu.gyro_rad_s, imu.accel_m_s2)
    assert position_error_m < 1e-3, position_error_m  # brief: < 1 cm over 10 s; measured ~1e-5 m
    assert rotation_error_deg < 5e-3, rotation_error_deg  # brief: < 0.05 deg


def test_noise_free_imu_dead_reckons_a_real_handheld_trajectory(trajectory_path):
    motion = BodyMotion.from_tum(trajectory_path("dataset-room1_512_16.txt"), start_s=10.0, seconds=10.0)
    imu = synthesize_imu(motion, rate_hz=200.0, noise=ImuNoise.none())
    position_error_m, rotation_error_deg = _dead_reckoning_errors(imu, imu.gyro_rad_s, imu.accel_m_s2)
    assert position_error_m < 1e-2 and rotation_error_deg < 0.05
    assert position_error_m < 1e-3  # the integrator is fourth order: ~1e-5 m measured


def test_an_accelerometer_bias_drifts_as_b_t2_over_2(make_static_motion):
    R_world_body = so3_exp(np.array([0.2, 0.9, -0.4]))
    imu = synthesize_imu(make_static_motion(R_world_body, seconds=4.0), noise=ImuNoise.none())
    bias = np.array([0.02, -0.01, 0.03])
    _, p, v = integrate_imu(
        R_world_body, imu.positions_m[0], np.zeros(3), imu.t_s, imu.gyro_rad_s, imu.accel_m_s2 + bias
    )
    T = imu.t_s[-1] - imu.t_s[0]
    assert p[-1] - imu.positions_m[0] == pytest.approx(R_world_body @ bias * T**2 / 2, abs=1e-9)
    assert v[-1] == pytest.approx(R_world_body @ bias * T, abs=1e-9)


def test_white_noise_std_is_density_times_sqrt_rate(make_constant_rate_motion):
    noise = ImuNoise(gyroscope_noise_density=2e-3, gyroscope_random_walk=0.0, accelerometer_noise_density=2e-2,
                     accelerometer_random_walk=0.0, gyroscope_initial_bias_std=0.0, accelerometer_initial_bias_std=0.0)
    rate_hz = 400.0
    imu = synthesize_imu(make_constant_rate_motion(seconds=10.0), rate_hz=rate_hz, noise=noise, seed=3)
    gyro_std = (imu.gyro_rad_s - imu.true_gyro_rad_s).std(axis=0)
    accel_std = (imu.accel_m_s2 - imu.true_accel_m_s2).std(axis=0)
    assert gyro_std == pytest.approx(np.full(3, 2e-3 * np.sqrt(rate_hz)), rel=0.05)
    assert accel_std == pytest.approx(np.full(3, 2e-2 * np.sqrt(rate_hz)), rel=0.05)
    assert np.abs(imu.gyro_bias_rad_s).max() == 0.0 and np.abs(imu.accel_bias_m_s2).max() == 0.0


def test_bias_random_walk_statistics_over_seeds(make_static_motion):
    motion = make_static_motion(np.eye(3), seconds=4.0)
    noise = ImuNoise()
    ends_g, ends_a, starts_g, starts_a = [], [], [], []
    for seed in range(300):
        imu = synthesize_imu(motion, rate_hz=100.0, noise=noise, seed=seed)
        starts_g.append(imu.gyro_bias_rad_s[0])
        starts_a.append(imu.accel_bias_m_s2[0])
        ends_g.append(imu.gyro_bias_rad_s[-1] - imu.gyro_bias_rad_s[0])
        ends_a.append(imu.accel_bias_m_s2[-1] - imu.accel_bias_m_s2[0])
    T = motion.duration_s
    assert np.std(ends_g) == pytest.approx(noise.gyroscope_random_walk * np.sqrt(T), rel=0.08)
    assert np.std(ends_a) == pytest.approx(noise.accelerometer_random_walk * np.sqrt(T), rel=0.08)
    assert np.std(starts_g) == pytest.approx(noise.gyroscope_initial_bias_std, rel=0.08)
    assert np.std(starts_a) == pytest.approx(noise.accelerometer_initial_bias_std, rel=0.08)
    # The measurement is truth + bias + white noise, with the documented white noise level.
    white = imu.gyro_rad_s - imu.true_gyro_rad_s - imu.gyro_bias_rad_s
    assert white.std() == pytest.approx(noise.gyroscope_noise_density * 10.0, rel=0.1)


def test_deterministic_per_seed_and_stamped_on_a_grid(make_constant_rate_motion):
    motion = make_constant_rate_motion(seconds=3.0).shifted(1.5)
    a = synthesize_imu(motion, seed=7, base_stamp_ns=1_000_000_000_000)
    b = synthesize_imu(motion, seed=7, base_stamp_ns=1_000_000_000_000)
    c = synthesize_imu(motion, seed=8, base_stamp_ns=1_000_000_000_000)
    assert np.array_equal(a.gyro_rad_s, b.gyro_rad_s) and np.array_equal(a.accel_m_s2, b.accel_m_s2)
    assert not np.allclose(a.gyro_rad_s, c.gyro_rad_s)
    assert a.stamps_ns.dtype == np.int64 and len(a.stamps_ns) == 601
    assert a.stamps_ns[0] == 1_000_000_000_000 + 1_500_000_000
    assert np.all(np.diff(a.stamps_ns) == 5_000_000)
    assert a.t_s[0] == 1.5 and a.t_s[-1] == pytest.approx(4.5)
    assert np.array_equal(stamps_ns_from_t_s(a.t_s, 1_000_000_000_000), a.stamps_ns)
    assert synthesize_imu(motion).stamps_ns[0] == DEFAULT_BASE_STAMP_NS + 1_500_000_000
    R, p = motion.pose(a.t_s)
    assert np.allclose(rotation_from_quat_wxyz(a.quats_wxyz), R) and np.allclose(a.positions_m, p)


def test_bad_inputs_raise(make_constant_rate_motion):
    motion = make_constant_rate_motion(seconds=1.0)
    with pytest.raises(SynthesisError, match="rate"):
        synthesize_imu(motion, rate_hz=0.0)
    with pytest.raises(SynthesisError, match=">= 0"):
        ImuNoise(gyroscope_noise_density=-1.0)
    with pytest.raises(SynthesisError, match="strictly increasing"):
        t_s = np.array([0.0, 0.0, 1.0])
        integrate_imu(np.eye(3), np.zeros(3), np.zeros(3), t_s, np.zeros((3, 3)), np.zeros((3, 3)))


def test_preintegration_agrees_with_gtsam():
    import gtsam
    motion, _ = TRAJECTORIES["walk"](seconds=8.0)
    imu = synthesize_imu(motion.restricted(4.0, 5.0), rate_hz=200.0, noise=ImuNoise.none())
    params = gtsam.PreintegrationParams.MakeSharedU(imu.gravity_m_s2)
    params.setAccelerometerCovariance(np.eye(3) * 1e-6)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(len(imu.t_s) - 1):  # gtsam holds each reading over the next interval
        mid_accel = (imu.accel_m_s2[k] + imu.accel_m_s2[k + 1]) / 2
        mid_gyro = (imu.gyro_rad_s[k] + imu.gyro_rad_s[k + 1]) / 2
        pim.integrateMeasurement(mid_accel, mid_gyro, imu.t_s[k + 1] - imu.t_s[k])
    R0 = rotation_from_quat_wxyz(imu.quats_wxyz[0])
    start = gtsam.NavState(gtsam.Rot3(R0), imu.positions_m[0], imu.velocities_m_s[0])
    end = pim.predict(start, gtsam.imuBias.ConstantBias())
    R, p, v = integrate_imu(R0, imu.positions_m[0], imu.velocities_m_s[0], imu.t_s, imu.gyro_rad_s, imu.accel_m_s2)
    # gtsam integrates each interval with one constant reading (second order): ~0.3 mm over 1 s here.
    assert np.linalg.norm(end.position() - imu.positions_m[-1]) < 1e-3
    assert np.linalg.norm(end.position() - p[-1]) < 1e-3
    assert np.linalg.norm(end.velocity() - v[-1]) < 2e-3
    assert np.degrees(rotation_angle_rad(end.attitude().matrix().T @ R[-1])) < 0.01

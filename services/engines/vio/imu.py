"""IMU preintegration on gtsam for the vio engine: parameters from a calibration, one call per interval.

Pure geometry (numpy, gtsam): no bus, no threads. Conventions: the navigation frame has z up and
gravity ``-gravity_m_s2`` along z (gtsam's ``MakeSharedU``); samples are the IMU's angular velocity
(rad/s) and specific force (m/s^2, gravity included) in the IMU frame; a NavState is the body's pose
T_nav_body and its velocity in the navigation frame; ``T_body_imu`` of the calibration is applied by
gtsam (``body_P_sensor``). Noise densities are continuous-time (Kalibr/EuRoC units), as gtsam expects.
"""

from __future__ import annotations

import gtsam
import numpy as np

from arcoord.common.datasets.euroc import ImuCalibration
from arcoord.common.errors import EngineError

GRAVITY_M_S2 = 9.81
INTEGRATION_SIGMA = 1e-4  # velocity-to-position integration noise (m/s/sqrt(Hz)), the usual small value
# Floors of the noise densities: a calibration of a perfect (simulated) IMU says 0, which makes the
# preintegrated covariance singular; these are ~1/100 of a consumer IMU's.
MIN_GYRO_NOISE, MIN_GYRO_WALK = 1e-5, 1e-6
MIN_ACCEL_NOISE, MIN_ACCEL_WALK = 1e-4, 1e-5


def preintegration_params(
    calibration: ImuCalibration, gravity_m_s2: float = GRAVITY_M_S2
) -> gtsam.PreintegrationCombinedParams:
    """gtsam's combined (bias random walk included) preintegration parameters for ``calibration``."""
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_m_s2)
    eye = np.eye(3)
    params.setGyroscopeCovariance(eye * max(calibration.gyroscope_noise_density, MIN_GYRO_NOISE) ** 2)
    params.setAccelerometerCovariance(eye * max(calibration.accelerometer_noise_density, MIN_ACCEL_NOISE) ** 2)
    params.setIntegrationCovariance(eye * INTEGRATION_SIGMA**2)
    params.setBiasOmegaCovariance(eye * max(calibration.gyroscope_random_walk, MIN_GYRO_WALK) ** 2)
    params.setBiasAccCovariance(eye * max(calibration.accelerometer_random_walk, MIN_ACCEL_WALK) ** 2)
    if not np.allclose(calibration.T_body_imu, np.eye(4)):
        params.setBodyPSensor(gtsam.Pose3(np.asarray(calibration.T_body_imu, dtype=float)))
    return params


def bias_of(gyro_bias_rad_s, accel_bias_m_s2) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias(np.asarray(accel_bias_m_s2, float), np.asarray(gyro_bias_rad_s, float))


def preintegrate(
    params: gtsam.PreintegrationCombinedParams,
    bias: gtsam.imuBias.ConstantBias,
    stamps_ns: np.ndarray,
    gyro_rad_s: np.ndarray,
    accel_m_s2: np.ndarray,
    t_start_ns: int,
    t_end_ns: int,
) -> gtsam.PreintegratedCombinedMeasurements:
    """The samples' motion from ``t_start_ns`` to ``t_end_ns`` (zero-order hold: each sample holds until the next).

    The first sample at or before ``t_start_ns`` covers the start of the interval; samples must be in stamp order.
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if t_end_ns <= t_start_ns:
        raise EngineError(f"IMU interval [{t_start_ns}, {t_end_ns}] ns is empty")
    if stamps_ns.size == 0 or stamps_ns[0] > t_start_ns:
        raise EngineError(f"no IMU sample at or before the interval's start {t_start_ns} ns")
    if np.any(np.diff(stamps_ns) <= 0):
        raise EngineError("IMU stamps must be strictly increasing")
    first = int(np.searchsorted(stamps_ns, t_start_ns, side="right")) - 1
    last = int(np.searchsorted(stamps_ns, t_end_ns, side="left"))  # samples before the end
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for i in range(first, last):
        begin = max(int(stamps_ns[i]), t_start_ns)
        end = min(int(stamps_ns[i + 1]) if i + 1 < stamps_ns.size else t_end_ns, t_end_ns)
        if end > begin:
            pim.integrateMeasurement(np.asarray(accel_m_s2[i], float), np.asarray(gyro_rad_s[i], float),
                                     (end - begin) * 1e-9)
    return pim


def nav_state(T_nav_body: np.ndarray, velocity_m_s) -> gtsam.NavState:
    T = np.asarray(T_nav_body, dtype=float)
    return gtsam.NavState(gtsam.Rot3(T[:3, :3]), gtsam.Point3(T[:3, 3]), np.asarray(velocity_m_s, float))

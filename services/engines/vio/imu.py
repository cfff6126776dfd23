"""IMU preintegration on gtsam for the vio engine (and the direct engine's scale): parameters from a calibration.

Pure geometry (numpy, gtsam): no bus, no threads. Conventions: the navigation frame has z up and
gravity ``-gravity_m_s2`` along z (gtsam's ``MakeSharedU``); samples are the IMU's angular velocity
(rad/s) and specific force (m/s^2, gravity included) in the IMU frame; a NavState is the body's pose
T_nav_body and its velocity in the navigation frame; ``T_body_imu`` of the calibration is applied by
gtsam (``body_P_sensor``). Noise densities are continuous-time (Kalibr/EuRoC units), as gtsam expects.
Readings are taken as linear between samples (``preintegrate``): holding each sample until the next
delays the IMU by half a period, which was the vio engine's 2-4 % scale error and 20+ cm drift on
room-scale walks with fast turns.
"""

from __future__ import annotations

import gtsam
import numpy as np

from arcoord.common.datasets.euroc import ImuCalibration, ImuSamples
from arcoord.common.errors import EngineError
from arcoord.common.geometry import so3_exp

GRAVITY_M_S2 = 9.81
IMU_KEEP_S = 3.0  # IMU history an engine keeps by default (vio: its initialisation window, stillness check)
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
    """The samples' motion from ``t_start_ns`` to ``t_end_ns``, the readings taken as linear between samples.

    gtsam integrates each measurement as constant over its dt, so each piece between breakpoints (the
    interval's ends and the samples inside it) gets the mean of the linearly interpolated readings at its
    ends: the trapezoid rule, exact for readings linear in time. A zero-order hold instead (each sample until
    the next) lags the IMU by half a sample period (2.5 ms at 200 Hz) against the camera.
    gtsam also rotates each piece's specific force by the attitude at the piece's start, so the force is first
    turned by half the piece's rotation (to its middle); without it the force lags by half a piece too.
    Past the last sample the line of the last two is extrapolated by up to one sample period (a frame a few ms
    after the newest sample), then held.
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
    upto = min(last + 1, stamps_ns.size)  # the first sample at or after the end, if any
    t = stamps_ns[first:upto]
    readings = np.hstack([np.asarray(gyro_rad_s[first:upto], float), np.asarray(accel_m_s2[first:upto], float)])
    inside = t[(t > t_start_ns) & (t < t_end_ns)]
    breaks = np.concatenate([[t_start_ns], inside, [t_end_ns]]).astype(np.int64)
    values = _linear(t, readings, breaks)
    means = 0.5 * (values[1:] + values[:-1])
    dts = np.diff(breaks) * 1e-9
    # gtsam rotates a step's specific force by the attitude at the step's start; the mean force belongs to its
    # middle: turn it by half the step's rotation (else the force, gravity included, lags by half a step)
    half_turns = so3_exp(0.5 * dts[:, None] * (means[:, :3] - np.asarray(bias.gyroscope(), float)))
    forces = np.einsum("nij,nj->ni", half_turns.reshape(-1, 3, 3), means[:, 3:])
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for w, f, dt in zip(means[:, :3], forces, dts.tolist()):
        pim.integrateMeasurement(f, w, dt)
    return pim


def _linear(t_ns: np.ndarray, readings: np.ndarray, at_ns: np.ndarray) -> np.ndarray:
    """``readings`` (n, d) at stamps ``t_ns``, read at ``at_ns``: piecewise linear, extended one period at the end."""
    if t_ns.size == 1:
        return np.repeat(readings, at_ns.size, axis=0)
    i = np.clip(np.searchsorted(t_ns, at_ns, side="right") - 1, 0, t_ns.size - 2)
    u = np.minimum((at_ns - t_ns[i]) / (t_ns[i + 1] - t_ns[i]).astype(float), 2.0)[:, None]
    return readings[i] + u * (readings[i + 1] - readings[i])


def nav_state(T_nav_body: np.ndarray, velocity_m_s) -> gtsam.NavState:
    T = np.asarray(T_nav_body, dtype=float)
    return gtsam.NavState(gtsam.Rot3(T[:3, :3]), gtsam.Point3(T[:3, 3]), np.asarray(velocity_m_s, float))


def camera_rotation_of(pim, R_body_cam: np.ndarray) -> np.ndarray:
    """R_cur_prev of the camera over a preintegration's interval."""
    return (R_body_cam.T @ pim.deltaRij().matrix() @ R_body_cam).T


class ImuBuffer:
    """The recent IMU samples (IMU frame, IMU clock), appended per frame and trimmed to ``keep_s``."""

    def __init__(self, keep_s: float = IMU_KEEP_S):
        self.keep_ns = int(keep_s * 1e9)
        self.stamps_ns = np.empty(0, np.int64)
        self.gyro_rad_s = np.empty((0, 3))
        self.accel_m_s2 = np.empty((0, 3))

    def append(self, imu: ImuSamples) -> None:
        if len(imu) == 0:
            return
        new = imu.stamps_ns > (self.stamps_ns[-1] if self.stamps_ns.size else np.iinfo(np.int64).min)
        self.stamps_ns = np.concatenate([self.stamps_ns, imu.stamps_ns[new]])
        self.gyro_rad_s = np.concatenate([self.gyro_rad_s, imu.gyro_rad_s[new]])
        self.accel_m_s2 = np.concatenate([self.accel_m_s2, imu.accel_m_s2[new]])
        cut = int(np.searchsorted(self.stamps_ns, self.stamps_ns[-1] - self.keep_ns)) - 1
        if cut > 0:
            self.stamps_ns, self.gyro_rad_s, self.accel_m_s2 = (
                self.stamps_ns[cut:], self.gyro_rad_s[cut:], self.accel_m_s2[cut:])  # fmt: skip

    def window(self, t0_ns: int, t1_ns: int) -> ImuSamples:
        i0 = int(np.searchsorted(self.stamps_ns, t0_ns, side="left"))
        i1 = int(np.searchsorted(self.stamps_ns, t1_ns, side="right"))
        return ImuSamples(self.stamps_ns[i0:i1], self.gyro_rad_s[i0:i1], self.accel_m_s2[i0:i1])

    def preintegrate(self, params, bias, t0_ns: int, t1_ns: int) -> gtsam.PreintegratedCombinedMeasurements:
        return preintegrate(params, bias, self.stamps_ns, self.gyro_rad_s, self.accel_m_s2, t0_ns, t1_ns)

    def camera_rotation(self, params, bias, t0_ns: int, t1_ns: int, R_body_cam: np.ndarray) -> np.ndarray | None:
        """R_cur_prev of the camera from the gyroscope between two frames (None without IMU there)."""
        try:
            pim = self.preintegrate(params, bias, t0_ns, t1_ns)
        except EngineError:
            return None
        return camera_rotation_of(pim, R_body_cam)

"""Synthetic IMU readings (gyroscope, accelerometer) with ground truth, and a dead-reckoning integrator.

Frames: body B = IMU frame (EuRoC convention, imu0 T_BS = identity); world W is z-up with gravity
(0, 0, -g). The gyroscope reads omega_body; the accelerometer reads the specific force
f_body = R_world_body^T (a_world - g_world), so a device at rest reads +g along world up.

Noise model (Kalibr / EuRoC ``imu.yaml``): measured = true + bias + white noise, where the white noise
of a sample has sigma = noise_density * sqrt(rate_hz) and the bias is a random walk whose steps have
sigma = random_walk * sqrt(dt).

Camera-IMU time offset: not applied here; every IMU sample is at its true time. Kalibr's convention is
t_imu = t_cam + timeshift_cam_imu: the renderer gives the image stamped t_cam the pose at IMU time
t_cam + timeshift_cam_imu.

Stamps: ``stamps_ns = base_stamp_ns + round(t_s * 1e9)``; renderers stamp frames the same way from the
same ``base_stamp_ns`` (``stamps_ns_from_t_s``) so camera and IMU share one clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import rotation_from_quat_wxyz, so3_exp
from arcoord.device.synth.motion import BodyMotion

# A plausible Unix-epoch origin (2023-11-14T22:13:20Z) so tools that expect absolute stamps work.
DEFAULT_BASE_STAMP_NS = 1_700_000_000_000_000_000
STANDARD_GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise parameters; defaults are EuRoC's ADIS16448 ``imu0/sensor.yaml``.

    Initial (turn-on) bias std is not in EuRoC's yaml. 5e-2 m/s^2 is the order of the accelerometer
    biases the EuRoC V1_01 ground truth estimates (-0.02, 0.07-0.15, 0.03-0.07 m/s^2); 5e-3 rad/s is a
    gyroscope after the usual at-rest calibration of a phone OS. That ground truth estimates a raw
    ADIS16448 gyro bias up to 0.08 rad/s on one axis: set gyroscope_initial_bias_std=5e-2 to match it.
    """

    gyroscope_noise_density: float = 1.6968e-4  # rad/s/sqrt(Hz)
    gyroscope_random_walk: float = 1.9393e-5  # rad/s^2/sqrt(Hz)
    accelerometer_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)
    gyroscope_initial_bias_std: float = 5.0e-3  # rad/s
    accelerometer_initial_bias_std: float = 5.0e-2  # m/s^2

    @classmethod
    def none(cls) -> ImuNoise:
        """Perfect readings: no white noise, no bias."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (np.isfinite(value) and value >= 0):
                raise SynthesisError(f"IMU noise parameter {name} must be finite and >= 0, got {value}")


@dataclass(frozen=True)
class ImuSynthesis:
    """IMU samples with the exact ground truth at each stamp (arrays share the first axis N)."""

    stamps_ns: np.ndarray  # (N,) int64
    t_s: np.ndarray  # (N,) the motion's time axis
    gyro_rad_s: np.ndarray  # (N, 3) measured
    accel_m_s2: np.ndarray  # (N, 3) measured
    true_gyro_rad_s: np.ndarray  # (N, 3)
    true_accel_m_s2: np.ndarray  # (N, 3) specific force in the body frame
    gyro_bias_rad_s: np.ndarray  # (N, 3)
    accel_bias_m_s2: np.ndarray  # (N, 3)
    positions_m: np.ndarray  # (N, 3) T_world_body translation
    quats_wxyz: np.ndarray  # (N, 4) T_world_body rotation
    velocities_m_s: np.ndarray  # (N, 3) world frame
    rate_hz: float
    gravity_m_s2: float
    noise: ImuNoise


def stamps_ns_from_t_s(t_s: np.ndarray, base_stamp_ns: int = DEFAULT_BASE_STAMP_NS) -> np.ndarray:
    """Integer nanosecond stamps of motion times: base_stamp_ns + round(t_s * 1e9)."""
    return np.int64(base_stamp_ns) + np.round(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


def synthesize_imu(
    motion: BodyMotion,
    rate_hz: float = 200.0,
    noise: ImuNoise | None = None,
    seed: int = 0,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
    base_stamp_ns: int = DEFAULT_BASE_STAMP_NS,
) -> ImuSynthesis:
    """IMU samples every 1/rate_hz from the motion's start to its end, with noise and biases drawn from ``seed``.

    The random draws do not depend on the noise magnitudes, so one seed gives the same (scaled)
    noise for any ``ImuNoise``; ``noise=None`` means the EuRoC defaults.
    """
    noise = ImuNoise() if noise is None else noise
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise SynthesisError(f"IMU rate must be positive, got {rate_hz} Hz")
    n = int(np.floor(motion.duration_s * rate_hz + 1e-9)) + 1
    if n < 2:
        raise SynthesisError(f"motion of {motion.duration_s:.4f} s is too short for one IMU period at {rate_hz} Hz")
    t0_ns = int(round(motion.t_start_s * 1e9))
    offsets_ns = np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    stamps_ns = np.int64(base_stamp_ns) + t0_ns + offsets_ns
    t_s = (t0_ns + offsets_ns) / 1e9
    t_s = np.clip(t_s, motion.t_start_s, motion.t_end_s)

    quats_wxyz = motion.quats_wxyz(t_s)
    R_world_body = rotation_from_quat_wxyz(quats_wxyz).reshape(-1, 3, 3)
    true_gyro = motion.angular_velocity_body_rad_s(t_s)
    f_world = motion.acceleration_m_s2(t_s) + np.array([0.0, 0.0, gravity_m_s2])  # a_world - g_world
    true_accel = np.einsum("nji,nj->ni", R_world_body, f_world)

    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    gyro_bias = _random_walk(rng, n, noise.gyroscope_initial_bias_std, noise.gyroscope_random_walk * np.sqrt(dt))
    accel_bias = _random_walk(
        rng, n, noise.accelerometer_initial_bias_std, noise.accelerometer_random_walk * np.sqrt(dt)
    )
    gyro_white = rng.standard_normal((n, 3)) * (noise.gyroscope_noise_density * np.sqrt(rate_hz))
    accel_white = rng.standard_normal((n, 3)) * (noise.accelerometer_noise_density * np.sqrt(rate_hz))

    return ImuSynthesis(
        stamps_ns=stamps_ns,
        t_s=t_s,
        gyro_rad_s=true_gyro + gyro_bias + gyro_white,
        accel_m_s2=true_accel + accel_bias + accel_white,
        true_gyro_rad_s=true_gyro,
        true_accel_m_s2=true_accel,
        gyro_bias_rad_s=gyro_bias,
        accel_bias_m_s2=accel_bias,
        positions_m=motion.positions_m(t_s),
        quats_wxyz=quats_wxyz,
        velocities_m_s=motion.velocity_m_s(t_s),
        rate_hz=float(rate_hz),
        gravity_m_s2=float(gravity_m_s2),
        noise=noise,
    )


def _random_walk(rng: np.random.Generator, n: int, initial_std: float, step_std: float) -> np.ndarray:
    """(n, 3) random walk starting from N(0, initial_std^2) with N(0, step_std^2) steps."""
    start = rng.standard_normal(3) * initial_std
    steps = rng.standard_normal((n - 1, 3)) * step_std
    return start + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])


def integrate_imu(
    R0: np.ndarray,
    p0: np.ndarray,
    v0: np.ndarray,
    t_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    accel_m_s2: np.ndarray,
    gravity_m_s2: float | np.ndarray = STANDARD_GRAVITY_M_S2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dead-reckon R_world_body (N, 3, 3), p_m (N, 3), v_m_s (N, 3) at every stamp from the state at ``t_s[0]``.

    Readings between samples come from the cubic through the four nearest samples. Rotation: the
    fourth-order Magnus step per interval, exp(h/2 (wa + wb) + sqrt(3)/12 h^2 wa x wb) with wa, wb at the
    Gauss points. Velocity and position: RK4 (Simpson's rule) with the rotation and specific force at
    mid-interval. Rates taken as linear in time (second order) would tilt gravity enough to drift ~6 mm
    over 10 s of handheld motion at 200 Hz. ``gravity_m_s2`` is the magnitude along world -z, or
    the world gravity vector.
    """
    t = np.asarray(t_s, dtype=float)
    w = np.asarray(gyro_rad_s, dtype=float)
    f = np.asarray(accel_m_s2, dtype=float)
    n = len(t)
    if w.shape != (n, 3) or f.shape != (n, 3):
        raise SynthesisError(f"need t (N,), gyro (N, 3), accel (N, 3); got {t.shape}, {w.shape}, {f.shape}")
    if n > 1 and np.any(np.diff(t) <= 0):
        raise SynthesisError("IMU stamps must be strictly increasing")
    g = np.asarray(gravity_m_s2, dtype=float)
    g_world = np.array([0.0, 0.0, -float(g)]) if g.ndim == 0 else g.reshape(3)

    h = np.diff(t)[:, None]
    # Fourth-order Magnus steps from the rate at the two Gauss points of each interval and of its first half.
    c = np.sqrt(3.0) / 6.0
    wa, wb = _interpolate(t, w, 0.5 - c), _interpolate(t, w, 0.5 + c)
    step = so3_exp(h * (wa + wb) / 2 + np.sqrt(3.0) / 12 * h**2 * np.cross(wa, wb)).reshape(-1, 3, 3)
    wa, wb = _interpolate(t, w, 0.25 - c / 2), _interpolate(t, w, 0.25 + c / 2)
    half = so3_exp(h * (wa + wb) / 4 + np.sqrt(3.0) / 48 * h**2 * np.cross(wa, wb)).reshape(-1, 3, 3)

    R = np.empty((n, 3, 3))
    R[0] = np.asarray(R0, dtype=float)
    for k in range(n - 1):
        R[k + 1] = R[k] @ step[k]

    a0 = np.einsum("nij,nj->ni", R[:-1], f[:-1]) + g_world
    a_mid = np.einsum("nij,nj->ni", R[:-1] @ half, _interpolate(t, f, 0.5)) + g_world
    a1 = np.einsum("nij,nj->ni", R[1:], f[1:]) + g_world
    dv = h / 6 * (a0 + 4 * a_mid + a1)
    v = np.asarray(v0, dtype=float) + np.concatenate([np.zeros((1, 3)), np.cumsum(dv, axis=0)])
    dp = h * v[:-1] + h**2 / 6 * (a0 + 2 * a_mid)
    p = np.asarray(p0, dtype=float) + np.concatenate([np.zeros((1, 3)), np.cumsum(dp, axis=0)])
    return R, p, v


def _interpolate(t: np.ndarray, x: np.ndarray, u: float) -> np.ndarray:
    """x (N, D) at t_k + u (t_k+1 - t_k) for every interval k (N-1, D): the cubic through the 4 nearest samples."""
    n = len(t)
    k = np.arange(n - 1)
    tau = t[:-1] + u * np.diff(t)
    if n < 4:
        return x[:-1] + u * (x[1:] - x[:-1])
    base = np.clip(k - 1, 0, n - 4)
    nodes = base[:, None] + np.arange(4)  # (N-1, 4) sample indices
    tn = t[nodes]
    out = np.zeros((n - 1, x.shape[1]))
    for j in range(4):
        weight = np.ones(n - 1)
        for m in range(4):
            if m != j:
                weight *= (tau - tn[:, m]) / (tn[:, j] - tn[:, m])
        out += weight[:, None] * x[nodes[:, j]]
    return out

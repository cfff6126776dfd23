"""Metric scale from the IMU: the up-to-scale camera path of a window aligned with preintegrated IMU motion.

Pure numpy + gtsam preintegration. For consecutive samples i, j of the window (camera centres ``c`` and
rotations ``R_map_cam`` from vision, in the map's scale), the body moves as the IMU says:

    s (c_j - c_i) - v_i dt - g dt^2 / 2 - R_i J_p ba = R_i dP_ij - (R_cam_j - R_cam_i) l
    v_j - v_i - g dt - R_i J_v ba                   = R_i dV_ij

with ``l`` the body origin in the camera frame, ``R_i`` the body rotation, ``dP, dV`` the preintegrated
deltas and ``J`` their derivatives by the accelerometer bias ``ba`` (by finite differences of gtsam's
first-order bias correction): linear in the scale ``s``, gravity ``g`` (map frame), ``ba`` and the
velocities (the visual-inertial initialisation of VINS-Mono and ORB-SLAM3, in closed form). The
rotations are the engine's, which follow the gyroscope closely, so a correction of the gyroscope bias
is fitted with them, from the positions it tilts (see ``_solve``). The first alignment leaves |g|
free and must find about 9.81 m/s^2 (the check that vision and IMU agree); later ones, and the
refinement, hold |g| and fit its direction (two tangent parameters, twice relinearised).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from threadpoolctl import ThreadpoolController

from arcoord.common.errors import EngineError
from arcoord.common.geometry import skew
from arcoord.engines.vio.imu import GRAVITY_M_S2, bias_of

SIGMA_POSITION_M = 0.01  # per sample pair: the visual path's noise (after scaling) and preintegration's
SIGMA_VELOCITY_M_S = 0.02
SIGMA_ACCEL_BIAS_M_S2 = 0.1  # prior on the accelerometer bias (a turn-on bias is ~0.05 m/s^2)
SIGMA_GYRO_BIAS_RAD_S = 0.003  # prior on the correction of the gyroscope bias (per window)
EPS_BIAS = 1e-3
# One BLAS thread for the solve (a few hundred unknowns): beside the engine's numba threads, OpenBLAS's own made
# each Cholesky take 24 ms instead of 0.2 (cProfile, direct on room1: 4.1 s of 174 solves -> 0.03 s, the mean
# per frame 15.4 -> 13.2 ms). Made after scipy.linalg is loaded, so that its OpenBLAS is among those it limits.
_BLAS = ThreadpoolController()


@dataclass(frozen=True)
class ScaleSample:
    """One frame of the window: IMU-clock stamp, camera rotation and centre in the map frame (map scale)."""

    stamp_ns: int
    R_map_cam: np.ndarray
    c_map: np.ndarray


@dataclass(frozen=True)
class ScaleEstimate:
    scale: float  # metres per map unit
    sigma: float  # its standard deviation
    gravity_map: np.ndarray  # m/s^2, map frame
    gravity_norm_free: float  # |g| before it was held at 9.81 (the first alignment's check)
    accel_bias_m_s2: np.ndarray
    gyro_bias_rad_s: np.ndarray
    rms_accel_m_s2: float  # of the fitted velocities: how much the window excites the scale
    velocity_m_s: np.ndarray | None = None  # the body's at the window's last sample (map frame, metric)
    fit_rms: float = 0.0  # whitened residual of the fit (1: vision and IMU agree as well as their noise allows)


def imu_deltas(pim, bias: gtsam.imuBias.ConstantBias):
    """(dR, dP, dV) of ``pim`` under ``bias`` (first-order corrected), gravity taken out."""
    state = pim.predict(gtsam.NavState(), bias)
    g = np.array([0.0, 0.0, -GRAVITY_M_S2])  # gtsam navigation frame of preintegration_params (z up)
    dt = pim.deltaTij()
    return state.attitude().matrix(), state.position() - 0.5 * g * dt**2, state.velocity() - g * dt


def align_scale(samples: list[ScaleSample], pims: list, T_body_cam: np.ndarray, gravity_map: np.ndarray | None = None,
                gyro_bias: np.ndarray | None = None) -> ScaleEstimate:  # fmt: skip
    """The window's scale, gravity and biases; ``pims[k]`` preintegrates samples k to k+1 (zero bias).

    ``gravity_map``: the gravity found before (its direction is refined, its norm held); None: a first
    alignment. ``EngineError`` if the programme is degenerate or the result is not physical.
    """
    n = len(samples)
    if n < 4 or len(pims) != n - 1:
        raise EngineError(f"scale alignment needs >= 4 samples and one preintegration between each ({n}, {len(pims)})")
    R_cam_body = T_body_cam[:3, :3].T
    l_cam = -R_cam_body @ T_body_cam[:3, 3]  # body origin in the camera frame
    R_body = [smp.R_map_cam @ R_cam_body for smp in samples]
    bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, float)
    b0 = bias_of(bg, np.zeros(3))
    rows_deltas = []
    for pim in pims:
        dR, dP, dV = imu_deltas(pim, b0)
        Jp, Jv = np.zeros((3, 3)), np.zeros((3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = EPS_BIAS
            _, p_k, v_k = imu_deltas(pim, bias_of(bg, e))
            Jp[:, k], Jv[:, k] = (p_k - dP) / EPS_BIAS, (v_k - dV) / EPS_BIAS
        rows_deltas.append((dP, dV, Jp, Jv, pim.deltaTij()))
    if gravity_map is None:
        x, var_scale, rms, fit = _solve(samples, R_body, rows_deltas, l_cam, None, None)
        g_free = x[1:4]
        g_norm = float(np.linalg.norm(g_free))
        gravity = g_free / max(g_norm, 1e-9) * GRAVITY_M_S2
    else:
        g_norm = float("nan")
        gravity = np.asarray(gravity_map, float) / np.linalg.norm(gravity_map) * GRAVITY_M_S2
    for _ in range(2):  # hold |g|, refine its direction
        tangent = _tangent_basis(gravity)
        x, var_scale, rms, fit = _solve(samples, R_body, rows_deltas, l_cam, gravity, tangent)
        gravity = gravity + tangent @ x[1:3]
        gravity = gravity / np.linalg.norm(gravity) * GRAVITY_M_S2
    scale = float(x[0])
    ba, dbg = x[3:6], x[6:9]  # (gravity held: 2 tangent parameters before them)
    velocity = x[9:].reshape(n, 3)[-1].copy()  # after [s, dtheta (2), ba (3), dbg (3)]
    return ScaleEstimate(scale, float(np.sqrt(max(var_scale, 0.0))), gravity, g_norm, ba, bg + dbg, rms, velocity, fit)


@_BLAS.wrap(limits=1, user_api="blas")
def _solve(samples, R_body, deltas, l_cam, gravity, tangent):
    """Weighted least squares; unknowns [s, g (3) or dtheta (2), ba (3), dbg (3), v_0..v_{n-1}].

    ``dbg`` corrects the gyroscope bias the attitudes were integrated with: attitude i turns by
    ``J_i dbg`` (body frame; ``J_{i+1} = R_{i,i+1}^T J_i - dt I``), which tilts every preintegrated
    step, so a wrong bias shows in the positions (gravity leaking into the horizontal) long before
    vision's own rotations would show it.
    """
    n = len(samples)
    ng = 3 if gravity is None else 2
    ib = 1 + ng  # accelerometer bias columns, then the gyroscope's
    nv0 = ib + 6
    A = np.zeros((6 * (n - 1) + 6, nv0 + 3 * n))
    y = np.zeros(A.shape[0])
    G = np.eye(3) if gravity is None else tangent
    J_att = np.zeros((3, 3))
    wp, wv = 1.0 / SIGMA_POSITION_M, 1.0 / SIGMA_VELOCITY_M_S
    for i, (dP, dV, Jp, Jv, dt) in enumerate(deltas):
        j = i + 1
        r = 6 * i
        Ri = R_body[i]
        # position
        A[r : r + 3, 0] = (samples[j].c_map - samples[i].c_map) * wp
        A[r : r + 3, 1 : 1 + ng] = -0.5 * dt**2 * G * wp
        A[r : r + 3, ib : ib + 3] = -Ri @ Jp * wp
        A[r : r + 3, ib + 3 : ib + 6] = Ri @ skew(dP) @ J_att * wp
        A[r : r + 3, nv0 + 3 * i : nv0 + 3 * i + 3] = -dt * np.eye(3) * wp
        lever = (samples[j].R_map_cam - samples[i].R_map_cam) @ l_cam
        y[r : r + 3] = (Ri @ dP - lever + (0.5 * dt**2 * gravity if gravity is not None else 0.0)) * wp
        # velocity
        A[r + 3 : r + 6, 1 : 1 + ng] = -dt * G * wv
        A[r + 3 : r + 6, ib : ib + 3] = -Ri @ Jv * wv
        A[r + 3 : r + 6, ib + 3 : ib + 6] = Ri @ skew(dV) @ J_att * wv
        A[r + 3 : r + 6, nv0 + 3 * i : nv0 + 3 * i + 3] = -np.eye(3) * wv
        A[r + 3 : r + 6, nv0 + 3 * j : nv0 + 3 * j + 3] = np.eye(3) * wv
        y[r + 3 : r + 6] = (Ri @ dV + (dt * gravity if gravity is not None else 0.0)) * wv
        J_att = (Ri.T @ R_body[j]).T @ J_att - dt * np.eye(3)
    A[-6:-3, ib : ib + 3] = np.eye(3) / SIGMA_ACCEL_BIAS_M_S2  # priors: ba ~ 0, dbg ~ 0
    A[-3:, ib + 3 : ib + 6] = np.eye(3) / SIGMA_GYRO_BIAS_RAD_S
    try:
        factor = cho_factor(A.T @ A)
    except np.linalg.LinAlgError as exc:
        raise EngineError(f"scale alignment is degenerate: {exc}") from exc
    x = cho_solve(factor, A.T @ y)
    unit = np.zeros(A.shape[1])
    unit[0] = 1.0
    chi2 = float(np.sum((A @ x - y) ** 2))
    dof = max(A.shape[0] - A.shape[1], 1)
    var_scale = float(cho_solve(factor, unit)[0]) * max(chi2 / dof, 1.0)  # only the scale's variance is needed
    v = x[nv0:].reshape(n, 3)
    dts = np.array([d[4] for d in deltas])
    accel = np.diff(v, axis=0) / dts[:, None]
    return x, var_scale, float(np.sqrt(np.mean(np.sum(accel**2, axis=1)))), float(np.sqrt(chi2 / dof))


def _tangent_basis(g: np.ndarray) -> np.ndarray:
    """Two unit vectors orthogonal to ``g`` (3x2)."""
    a = g / np.linalg.norm(g)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, helper)
    b1 /= np.linalg.norm(b1)
    return np.column_stack([b1, np.cross(a, b1)])

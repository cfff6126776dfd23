"""Online initialisation of the vio engine: gravity, velocity, biases and metric scale from the first keyframes.

Two starts:

* static (``detect_stillness`` then ``static_start``): the device rests, so the accelerometer mean is
  gravity (up to the accelerometer bias, which stays unobservable until it moves) and the gyroscope mean
  is its bias; velocity is zero.
* moving (``moving_start``): with the keyframes' rotations from the gyroscope, IMU preintegration and
  the bearing of each tracked corner are all *linear* in the keyframe positions, velocities, gravity
  (in the first body frame) and the landmark positions (Martinelli's closed form), so one least-squares
  solve gives a metric start without a visual-only structure from motion. Gravity's norm is then fixed to
  its known value, the result rotated so gravity is -z, and a gtsam batch (CombinedImuFactor, Huber
  projection factors, bias priors) refines everything including the biases. The start is refused when
  the linear gravity norm is off (too little excitation) or the refined residual is large.

Frames: ``b0`` is the first keyframe's body frame, ``nav`` the gravity-aligned frame of the map (z up).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.geometry import skew
from arcoord.engines.vio import smoother as sm
from arcoord.engines.vio.imu import GRAVITY_M_S2, bias_of
from arcoord.engines.vio.settings import VioSettings

log = logging.getLogger(__name__)


@dataclass
class InitKeyframe:
    """A keyframe gathered before initialisation: IMU-clock stamp, motion since the previous one, its tracks."""

    stamp_ns: int
    pim: gtsam.PreintegratedCombinedMeasurements | None  # from the previous init keyframe; None for the first
    ids: np.ndarray  # (N,) int64
    undistorted_px: np.ndarray  # (N, 2)


@dataclass
class InitResult:
    """A solved start: keyframe states (nav frame), the bias, landmarks and how well it fits."""

    T_nav_body: list[np.ndarray]
    velocities_m_s: list[np.ndarray]
    bias: gtsam.imuBias.ConstantBias
    landmarks_nav_m: dict[int, np.ndarray]
    residual_px: float
    gravity_norm_m_s2: float  # of the linear solve, before its norm was fixed (nan for a static start)


def gravity_aligned_rotation(up_body: np.ndarray) -> np.ndarray:
    """R_nav_body taking the body direction ``up_body`` (the specific force at rest) onto +z, with the least turn."""
    a = np.asarray(up_body, float) / np.linalg.norm(up_body)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(a, z)
    c = float(a @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    V = skew(v)
    return np.eye(3) + V + V @ V * (1.0 / (1.0 + c))


def detect_stillness(imu: ImuSamples, flow_px: float, settings: VioSettings) -> bool:
    """Whether the device rested over ``imu`` (which should span ``still_window_s``) with image flow ``flow_px``.

    The IMU test is on 0.1 s means, not raw samples: a resting drone's spinning rotors shake its IMU
    (EuRoC V1_01: raw gyro std 0.08 rad/s, accel std 1.1 m/s^2) while those means stay put.
    """
    if len(imu) < 12:
        return False
    span_s = (imu.stamps_ns[-1] - imu.stamps_ns[0]) * 1e-9
    if span_s < 0.9 * settings.still_window_s:
        return False
    chunk = (imu.stamps_ns - imu.stamps_ns[0]) // 100_000_000
    values, counts = np.unique(chunk, return_counts=True)
    chunks = [chunk == c for c, n in zip(values, counts) if n >= 0.8 * counts.max()]  # no stub at the end
    gyro = np.array([imu.gyro_rad_s[m].mean(axis=0) for m in chunks])
    accel = np.array([imu.accel_m_s2[m].mean(axis=0) for m in chunks])
    return bool(
        np.all(np.std(gyro, axis=0) < settings.still_gyro_rad_s)
        and np.all(np.std(accel, axis=0) < settings.still_accel_m_s2)
        and abs(np.linalg.norm(accel.mean(axis=0)) / GRAVITY_M_S2 - 1.0) < 0.05
        and flow_px < settings.still_flow_px
    )


def static_start(imu: ImuSamples, T_body_imu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_nav_body, gyroscope bias in the IMU frame, rad/s) of a device at rest over ``imu``."""
    R_body_imu = np.asarray(T_body_imu, float)[:3, :3]
    up_body = R_body_imu @ np.mean(imu.accel_m_s2, axis=0)
    return gravity_aligned_rotation(up_body), np.mean(imu.gyro_rad_s, axis=0)


def _landmark_tracks(keyframes: list[InitKeyframe], min_observations: int, max_landmarks: int):
    """{id: [(keyframe index, undistorted px)]} of ids seen in at least ``min_observations`` keyframes."""
    tracks: dict[int, list] = {}
    for k, kf in enumerate(keyframes):
        for i, px in zip(kf.ids.tolist(), kf.undistorted_px):
            tracks.setdefault(i, []).append((k, px))
    good = {i: obs for i, obs in tracks.items() if len(obs) >= min_observations}
    if len(good) > max_landmarks:
        keep = sorted(good, key=lambda i: -len(good[i]))[:max_landmarks]
        good = {i: good[i] for i in keep}
    return good


def _linear_solve(keyframes, rotations, tracks, K_inv, T_body_cam, gravity=None, depth_guess_m=3.0):
    """Least squares for positions (p_0 = 0), velocities, gravity (unless given) and landmarks, in b0.

    The landmarks are eliminated (Schur complement of their 3x3 blocks), so the dense solve is only over
    the 6N+3 keyframe unknowns; landmarks are then back-substituted.
    """
    n = len(keyframes)
    n_p, n_v = 3 * (n - 1), 3 * n
    n_g = 0 if gravity is not None else 3
    col_v, col_g = n_p, n_p + n_v
    n_s = n_p + n_v + n_g
    R_bc, t_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    w_p, w_v = 1.0 / 0.01, 1.0 / 0.02
    w_f = 1.0 / (depth_guess_m * K_inv[0, 0])  # a pixel of bearing error at the guessed depth, in metres
    H = np.zeros((n_s, n_s))
    r = np.zeros(n_s)

    def p_cols(k):
        return slice(3 * (k - 1), 3 * k)

    for k in range(n - 1):
        pim = keyframes[k + 1].pim
        dt = pim.deltaTij()
        Rk = rotations[k]
        # p_{k+1} - p_k - v_k dt - 0.5 g dt^2 = R_k dp ;  v_{k+1} - v_k - g dt = R_k dv
        A = np.zeros((6, n_s))
        b = np.concatenate([Rk @ pim.deltaPij(), Rk @ pim.deltaVij()])
        A[0:3, p_cols(k + 1)] = np.eye(3)
        if k > 0:
            A[0:3, p_cols(k)] = -np.eye(3)
        A[0:3, col_v + 3 * k : col_v + 3 * k + 3] = -dt * np.eye(3)
        A[3:6, col_v + 3 * (k + 1) : col_v + 3 * (k + 1) + 3] = np.eye(3)
        A[3:6, col_v + 3 * k : col_v + 3 * k + 3] = -np.eye(3)
        if gravity is None:
            A[0:3, col_g : col_g + 3] = -0.5 * dt * dt * np.eye(3)
            A[3:6, col_g : col_g + 3] = -dt * np.eye(3)
        else:
            b[0:3] += 0.5 * dt * dt * gravity
            b[3:6] += dt * gravity
        A[0:3] *= w_p
        b[0:3] *= w_p
        A[3:6] *= w_v
        b[3:6] *= w_v
        H += A.T @ A
        r += A.T @ b
    R_c_b0 = [(rotations[k] @ R_bc).T for k in range(n)]
    c_b0 = [rotations[k] @ t_bc for k in range(n)]  # camera centre minus body position, in b0
    blocks = []
    for lid, obs in tracks.items():
        # [f]x R_c_b0 (X - p_k - R_k t_bc) = 0, per observation: rows A_s (on p_k) and A_l (on X)
        H_ll = np.zeros((3, 3))
        b_l = np.zeros(3)
        H_sl = np.zeros((n_s, 3))
        for k, px in obs:
            f = K_inv @ np.array([px[0], px[1], 1.0])
            A3 = skew(f) @ R_c_b0[k] * w_f
            rhs = A3 @ c_b0[k]
            H_ll += A3.T @ A3
            b_l += A3.T @ rhs
            if k > 0:
                cols = p_cols(k)
                H[cols, cols] += A3.T @ A3
                r[cols] -= A3.T @ rhs
                H_sl[cols] -= A3.T @ A3
        H_ll += 1e-9 * np.trace(H_ll) * np.eye(3)
        H_ll_inv = np.linalg.inv(H_ll)
        H -= H_sl @ H_ll_inv @ H_sl.T
        r -= H_sl @ H_ll_inv @ b_l
        blocks.append((lid, H_ll_inv, H_sl, b_l))
    x = np.linalg.lstsq(H, r, rcond=None)[0]
    positions = [np.zeros(3)] + [x[3 * (k - 1) : 3 * k] for k in range(1, n)]
    velocities = [x[col_v + 3 * k : col_v + 3 * k + 3] for k in range(n)]
    g = gravity if gravity is not None else x[col_g : col_g + 3]
    landmarks = {lid: H_ll_inv @ (b_l - H_sl.T @ x) for lid, H_ll_inv, H_sl, b_l in blocks}
    return positions, velocities, g, landmarks


def moving_start(
    keyframes: list[InitKeyframe],
    camera_K: np.ndarray,
    T_body_cam: np.ndarray,
    settings: VioSettings,
    bias_guess: gtsam.imuBias.ConstantBias | None = None,
) -> InitResult | None:
    """A metric start from keyframes of a moving device, or None (logged why) when it is not observable yet."""
    if len(keyframes) < settings.init_min_keyframes:
        return None
    rotations = [np.eye(3)]
    for kf in keyframes[1:]:
        rotations.append(rotations[-1] @ kf.pim.deltaRij().matrix())
    tracks = _landmark_tracks(keyframes, settings.landmark_min_observations, 120)
    if len(tracks) < 15:
        log.debug("moving start: only %d corners tracked over 3 keyframes", len(tracks))
        return None
    K_inv = np.linalg.inv(camera_K)
    T_body_cam = np.asarray(T_body_cam, float)
    _, _, g, _ = _linear_solve(keyframes, rotations, tracks, K_inv, T_body_cam)
    g_norm = float(np.linalg.norm(g))
    if abs(g_norm / GRAVITY_M_S2 - 1.0) > settings.init_gravity_tolerance:
        log.debug("moving start: linear gravity norm %.2f m/s^2, not yet observable", g_norm)
        return None
    g = g / g_norm * GRAVITY_M_S2
    positions, velocities, _, landmarks = _linear_solve(keyframes, rotations, tracks, K_inv, T_body_cam, gravity=g)
    path_m = float(sum(np.linalg.norm(b - a) for a, b in zip(positions[:-1], positions[1:])))
    if path_m < settings.init_min_path_m:
        log.debug("moving start: path %.3f m too short", path_m)
        return None
    R_nav_b0 = gravity_aligned_rotation(-g)
    T_nav = [np.block([[R_nav_b0 @ R, (R_nav_b0 @ p)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
             for R, p in zip(rotations, positions)]  # fmt: skip
    v_nav = [R_nav_b0 @ v for v in velocities]
    l_nav = {i: R_nav_b0 @ x for i, x in landmarks.items()}
    return refine(keyframes, T_nav, v_nav, l_nav, tracks, camera_K, T_body_cam, settings, g_norm, bias_guess)


def refine(keyframes, T_nav, v_nav, l_nav, tracks, camera_K, T_body_cam, settings, g_norm, bias_guess=None):
    """The gtsam batch over the start's keyframes; None when its residual says the start is wrong."""
    calibration = gtsam.Cal3_S2(camera_K[0, 0], camera_K[1, 1], 0.0, camera_K[0, 2], camera_K[1, 2])
    body_P_cam = gtsam.Pose3(T_body_cam)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    bias0 = bias_guess if bias_guess is not None else bias_of(np.zeros(3), np.zeros(3))
    n = len(keyframes)
    for k in range(n):
        values.insert(sm.X(k), gtsam.Pose3(T_nav[k]))
        values.insert(sm.V(k), np.asarray(v_nav[k], float))
        values.insert(sm.B(k), bias0)
        if k > 0:
            graph.add(gtsam.CombinedImuFactor(sm.X(k - 1), sm.V(k - 1), sm.X(k), sm.V(k), sm.B(k - 1), sm.B(k),
                                              keyframes[k].pim))  # fmt: skip
    graph.add(gtsam.PriorFactorPose3(sm.X(0), gtsam.Pose3(T_nav[0]), sm.pose_prior_noise(0.1, 1e-3)))
    graph.add(gtsam.PriorFactorConstantBias(sm.B(0), bias0, sm.bias_prior_noise(settings)))
    noise = sm.pixel_noise(settings)
    for lid, obs in tracks.items():
        X = l_nav[lid]
        # keep landmarks in front of every camera of the linear solution
        ok = True
        for k, _ in obs:
            T_nav_cam = T_nav[k] @ T_body_cam
            if (T_nav_cam[:3, :3].T @ (X - T_nav_cam[:3, 3]))[2] < settings.landmark_min_depth_m:
                ok = False
                break
        if not ok:
            continue
        values.insert(sm.L(lid), gtsam.Point3(X))
        for k, px in obs:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(np.asarray(px, float), noise, sm.X(k), sm.L(lid),
                                                           calibration, body_P_cam))  # fmt: skip
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(15)
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as exc:
        log.debug("moving start: batch refinement failed: %s", exc)
        return None
    landmarks = {lid: result.atPoint3(sm.L(lid)) for lid in tracks if result.exists(sm.L(lid))}
    poses = [result.atPose3(sm.X(k)) for k in range(n)]
    errors = []
    for lid, X in landmarks.items():
        for k, px in tracks[lid]:
            cam = gtsam.PinholeCameraCal3_S2(poses[k].compose(body_P_cam), calibration)
            try:
                errors.append(float(np.linalg.norm(cam.project(X) - np.asarray(px, float))))
            except RuntimeError:
                errors.append(1e3)
    residual = float(np.median(errors)) if errors else np.inf
    if len(landmarks) < 15 or residual > settings.init_max_residual_px:
        log.debug("moving start: refined residual %.2f px over %d landmarks", residual, len(landmarks))
        return None
    bias = result.atConstantBias(sm.B(n - 1))
    return InitResult(
        T_nav_body=[p.matrix() for p in poses],
        velocities_m_s=[np.asarray(result.atVector(sm.V(k))) for k in range(n)],
        bias=bias,
        landmarks_nav_m=landmarks,
        residual_px=residual,
        gravity_norm_m_s2=g_norm,
    )

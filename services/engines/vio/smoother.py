"""The vio back end: gtsam's iSAM2 fixed-lag smoother over keyframes, IMU factors and landmark projections.

Per keyframe k: pose ``X(k)`` (T_nav_body), velocity ``V(k)`` (nav frame, m/s) and bias ``B(k)``, joined to
k-1 by a CombinedImuFactor; landmarks ``L(id)`` (nav frame, m; ``id`` the front end's track id) with
Huber-robust projection factors (undistorted pixels, the camera at ``T_body_cam``). Keys older than the lag
are marginalised by ``IncrementalFixedLagSmoother``; a landmark's timestamp is its latest observation's, so
it lives as long as it is seen. A track becomes a landmark once seen in ``landmark_min_observations``
keyframes of the window with enough parallax and a consistent triangulation; each landmark carries a weak
prior, so rejecting its observations later never leaves it unconstrained. Outliers: an observation whose
IMU-predicted reprojection is far off is not added and its track is dropped ("dead"); after the update,
landmarks whose residual in the newest keyframe is large get no more observations.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from arcoord.common.datasets.euroc import CameraCalibration
from arcoord.common.errors import EngineError
from arcoord.engines.vio.settings import VioSettings

log = logging.getLogger(__name__)


def X(k: int) -> int:
    return gtsam.symbol("x", k)


def V(k: int) -> int:
    return gtsam.symbol("v", k)


def B(k: int) -> int:
    return gtsam.symbol("b", k)


def L(landmark_id: int) -> int:
    return gtsam.symbol("l", landmark_id)


def pose_prior_noise(rotation_rad: float, translation_m: float):
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([rotation_rad] * 3 + [translation_m] * 3))


def bias_prior_noise(settings: VioSettings, accel_m_s2: float | None = None, gyro_rad_s: float | None = None):
    a = settings.bias_prior_accel_m_s2 if accel_m_s2 is None else accel_m_s2
    g = settings.bias_prior_gyro_rad_s if gyro_rad_s is None else gyro_rad_s
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([a] * 3 + [g] * 3))


def pixel_noise(settings: VioSettings):
    base = gtsam.noiseModel.Isotropic.Sigma(2, settings.pixel_sigma_px)
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(settings.huber_k), base)


class SmootherFailure(EngineError):
    """The smoother cannot go on (a singular system, a diverged state): the engine starts a new map."""


def triangulate(T_nav_cams: list[np.ndarray], rays: np.ndarray) -> np.ndarray | None:
    """DLT triangulation of one point from cameras T_nav_cam and its normalised rays (n, 2); None if degenerate."""
    A = np.empty((2 * len(T_nav_cams), 4))
    for i, (T, f) in enumerate(zip(T_nav_cams, rays)):
        R_cw = T[:3, :3].T
        P = np.hstack([R_cw, (-R_cw @ T[:3, 3])[:, None]])
        A[2 * i] = f[0] * P[2] - P[0]
        A[2 * i + 1] = f[1] * P[2] - P[1]
    _, s, vt = np.linalg.svd(A)
    h = vt[-1]
    if abs(h[3]) < 1e-9:
        return None
    return h[:3] / h[3]


@dataclass
class KeyframeUpdate:
    """What one keyframe did to the smoother."""

    keyframe: int
    observations: int  # landmark observations added in this keyframe
    new_landmarks: int
    rejected: int  # observations refused by the prediction check
    residual_px: float  # mean reprojection residual of this keyframe's observations after the update


class Smoother:
    """One map: the fixed-lag smoother and its bookkeeping of keyframes and landmarks."""

    def __init__(self, camera: CameraCalibration, T_body_cam: np.ndarray, settings: VioSettings, origin_ns: int):
        self.settings = settings
        self.K = camera.K
        self.K_inv = np.linalg.inv(self.K)
        self.calibration = gtsam.Cal3_S2(camera.fu, camera.fv, 0.0, camera.cu, camera.cv)
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.body_P_cam = gtsam.Pose3(self.T_body_cam)
        self.origin_ns = int(origin_ns)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(settings.relinearize_threshold)
        params.relinearizeSkip = 1
        self._smoother = gtsam.IncrementalFixedLagSmoother(settings.smoother_lag_s, params)
        self._noise = pixel_noise(settings)
        self._landmark_prior = gtsam.noiseModel.Isotropic.Sigma(3, settings.landmark_prior_sigma_m)
        self.keyframe_stamps_ns: dict[int, int] = {}  # alive keyframes
        self.track_observations: dict[int, dict[int, np.ndarray]] = {}  # id -> {keyframe: undistorted px}
        self.landmarks: set[int] = set()  # ids with a variable in the smoother
        self.dead: set[int] = set()
        self.estimate = gtsam.Values()
        self.latest = -1
        self.pending_iterations = 0
        self.skipped_iterations = 0  # extra updates found unneeded (nothing to relinearise)

    # ------------------------------------------------------------------ state

    def _t(self, stamp_ns: int) -> float:
        return (int(stamp_ns) - self.origin_ns) * 1e-9

    def pose(self, k: int | None = None) -> np.ndarray:
        return self.estimate.atPose3(X(self.latest if k is None else k)).matrix()

    def velocity(self, k: int | None = None) -> np.ndarray:
        return np.asarray(self.estimate.atVector(V(self.latest if k is None else k)), float)

    def bias(self, k: int | None = None) -> gtsam.imuBias.ConstantBias:
        return self.estimate.atConstantBias(B(self.latest if k is None else k))

    def nav_state(self) -> gtsam.NavState:
        return gtsam.NavState(self.estimate.atPose3(X(self.latest)), self.velocity())

    @property
    def window_keyframes(self) -> int:
        return len(self.keyframe_stamps_ns)

    def landmark_positions(self, ids: np.ndarray) -> dict[int, np.ndarray]:
        """{id: position_nav_m} of those ``ids`` that are landmarks of the smoother."""
        out = {}
        for i in ids.tolist():
            if i in self.landmarks and i not in self.dead:
                out[i] = np.asarray(self.estimate.atPoint3(L(i)), float)
        return out

    # ------------------------------------------------------------------ starts

    def start_static(self, stamp_ns: int, T_nav_body: np.ndarray, bias: gtsam.imuBias.ConstantBias,
                     ids: np.ndarray, undistorted_px: np.ndarray) -> None:  # fmt: skip
        """A map from one keyframe at rest: priors on its pose, zero velocity and the bias measured at rest."""
        self._start_one(stamp_ns, gtsam.Pose3(T_nav_body), np.zeros(3), 0.01, bias,
                        bias_prior_noise(self.settings, gyro_rad_s=0.002), ids, undistorted_px)  # fmt: skip

    def start_seeded(self, stamp_ns: int, state: gtsam.NavState, bias: gtsam.imuBias.ConstantBias,
                     velocity_sigma_m_s: float, ids: np.ndarray, undistorted_px: np.ndarray) -> None:  # fmt: skip
        """A map from one keyframe whose state the IMU carried over from a previous map (after a blackout).

        Priors: the pose (its position and yaw are the new map's gauge; roll and pitch are the propagated
        gravity direction), the propagated velocity with ``velocity_sigma_m_s`` (it sets the scale while the
        device moves at constant speed, which a moving start cannot observe) and the previous map's bias.
        """
        prior = bias_prior_noise(self.settings, accel_m_s2=0.03, gyro_rad_s=0.002)
        velocity = np.asarray(state.velocity(), float)
        self._start_one(stamp_ns, state.pose(), velocity, velocity_sigma_m_s, bias, prior, ids, undistorted_px)

    def _start_one(
        self, stamp_ns: int, pose: gtsam.Pose3, velocity_m_s: np.ndarray, velocity_sigma_m_s: float,
        bias: gtsam.imuBias.ConstantBias, bias_noise, ids: np.ndarray, undistorted_px: np.ndarray,
    ) -> None:  # fmt: skip
        """A map of one keyframe: priors on its pose (1 cm, 1 mrad), velocity and bias; its tracks' first views."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        k = 0
        values.insert(X(k), pose)
        values.insert(V(k), velocity_m_s)
        values.insert(B(k), bias)
        graph.add(gtsam.PriorFactorPose3(X(k), pose, pose_prior_noise(0.01, 1e-3)))
        graph.add(gtsam.PriorFactorVector(V(k), velocity_m_s, gtsam.noiseModel.Isotropic.Sigma(3, velocity_sigma_m_s)))
        graph.add(gtsam.PriorFactorConstantBias(B(k), bias, bias_noise))
        t = self._t(stamp_ns)
        self._update(graph, values, {X(k): t, V(k): t, B(k): t})
        self.keyframe_stamps_ns[k] = int(stamp_ns)
        self.latest = k
        for i, px in zip(ids.tolist(), undistorted_px):
            self.track_observations.setdefault(i, {})[k] = np.asarray(px, float)

    def start_moving(self, stamps_ns: list[int], pims: list, observations: list[tuple[np.ndarray, np.ndarray]],
                     result) -> None:  # fmt: skip
        """A map from the keyframes and solution of a moving start (``initialise.InitResult``)."""
        s = self.settings
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        n = len(stamps_ns)
        for k in range(n):
            values.insert(X(k), gtsam.Pose3(result.T_nav_body[k]))
            values.insert(V(k), np.asarray(result.velocities_m_s[k], float))
            values.insert(B(k), result.bias)
            t = self._t(stamps_ns[k])
            stamps.update({X(k): t, V(k): t, B(k): t})
            if k > 0:
                graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pims[k]))
            self.keyframe_stamps_ns[k] = int(stamps_ns[k])
            ids, pxs = observations[k]
            for i, px in zip(ids.tolist(), pxs):
                self.track_observations.setdefault(i, {})[k] = np.asarray(px, float)
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(result.T_nav_body[0]),
                                         pose_prior_noise(s.first_pose_prior_rad, 1e-3)))
        graph.add(gtsam.PriorFactorConstantBias(B(0), result.bias, bias_prior_noise(s)))
        for lid, position in result.landmarks_nav_m.items():
            obs = self.track_observations.get(lid, {})
            values.insert(L(lid), gtsam.Point3(np.asarray(position, float)))
            graph.add(gtsam.PriorFactorPoint3(L(lid), gtsam.Point3(np.asarray(position, float)), self._landmark_prior))
            for k, px in obs.items():
                graph.add(self._projection(k, lid, px))
            stamps[L(lid)] = self._t(stamps_ns[max(obs)]) if obs else self._t(stamps_ns[-1])
            self.landmarks.add(lid)
        self.latest = n - 1
        self._update(graph, values, stamps)

    # ------------------------------------------------------------------ keyframes

    def _projection(self, k: int, lid: int, px) -> gtsam.GenericProjectionFactorCal3_S2:
        return gtsam.GenericProjectionFactorCal3_S2(np.asarray(px, float), self._noise, X(k), L(lid),
                                                    self.calibration, self.body_P_cam)  # fmt: skip

    def _project_many(self, T_nav_body: np.ndarray, points_nav: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(undistorted px (N, 2), inf behind the camera; depths (N,)) of nav-frame points seen from ``T_nav_body``."""
        T_nav_cam = T_nav_body @ self.T_body_cam
        p = (np.asarray(points_nav, float).reshape(-1, 3) - T_nav_cam[:3, 3]) @ T_nav_cam[:3, :3]
        depth = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p[:, :2] / depth[:, None]) * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        uv[depth <= 1e-6] = np.inf
        return uv, depth

    def _points(self, ids) -> np.ndarray:
        at = self.estimate.atPoint3
        return np.array([at(L(i)) for i in ids], float).reshape(-1, 3)

    def add_keyframe(self, stamp_ns: int, pim: gtsam.PreintegratedCombinedMeasurements, ids: np.ndarray,
                     undistorted_px: np.ndarray, still: bool = False) -> KeyframeUpdate:  # fmt: skip
        """Add keyframe ``latest + 1`` at ``stamp_ns`` (IMU clock) with the IMU since the last and its tracks.

        ``still``: the device rests (zero-velocity update: velocity zero, pose unchanged since the last
        keyframe), which stops the IMU-only drift while nothing has parallax.
        """
        s = self.settings
        prev = self.latest
        k = prev + 1
        predicted = pim.predict(self.nav_state(), self.bias())
        T_pred = predicted.pose().matrix()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(X(k), predicted.pose())
        values.insert(V(k), np.asarray(predicted.velocity(), float))
        values.insert(B(k), self.bias())
        graph.add(gtsam.CombinedImuFactor(X(prev), V(prev), X(k), V(k), B(prev), B(k), pim))
        if still:
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.005)))
            graph.add(gtsam.BetweenFactorPose3(X(prev), X(k), gtsam.Pose3(), pose_prior_noise(1e-3, 1e-3)))
        t = self._t(stamp_ns)
        stamps = {X(k): t, V(k): t, B(k): t}
        self.keyframe_stamps_ns[k] = int(stamp_ns)
        observed, rejected, new_landmarks = [], 0, 0
        candidates = []
        undistorted_px = np.asarray(undistorted_px, float)
        seen = [(i, px) for i, px in zip(ids.tolist(), undistorted_px) if i in self.landmarks and i not in self.dead]
        if seen:
            uv, depth = self._project_many(T_pred, self._points([i for i, _ in seen]))
            with np.errstate(invalid="ignore"):
                far = np.linalg.norm(uv - np.array([px for _, px in seen]), axis=1)
            bad = (depth < s.landmark_min_depth_m) | ~(far <= s.max_landmark_observation_error_px)
            for (i, px), b in zip(seen, bad.tolist()):
                if b:
                    self.dead.add(i)
                    rejected += 1
                    continue
                graph.add(self._projection(k, i, px))
                stamps[L(i)] = t
                observed.append((i, px))
        for i, px in zip(ids.tolist(), undistorted_px):
            if i in self.dead or i in self.landmarks:
                continue
            else:
                obs = self.track_observations.setdefault(i, {})
                obs[k] = px
                if len(obs) >= s.landmark_min_observations:
                    candidates.append(i)
        poses = {j: self.pose(j) for j in self.keyframe_stamps_ns if j != k and self.estimate.exists(X(j))}
        poses[k] = T_pred
        for i in candidates:
            obs = {j: px for j, px in self.track_observations[i].items() if j in poses}
            point = self._triangulate_checked(obs, poses)
            if point is None:
                continue
            values.insert(L(i), gtsam.Point3(point))
            graph.add(gtsam.PriorFactorPoint3(L(i), gtsam.Point3(point), self._landmark_prior))
            for j, px in obs.items():
                graph.add(self._projection(j, i, px))
            stamps[L(i)] = t
            self.landmarks.add(i)
            del self.track_observations[i]
            observed.append((i, obs[k]))
            new_landmarks += 1
        self.latest = k
        self._update(graph, values, stamps)
        self.pending_iterations = s.extra_iterations
        if not s.defer_extra_iterations:
            self.iterate()
        # residuals of this keyframe with the updated estimate; inconsistent landmarks get no more observations
        errors = np.empty(0)
        if observed:
            uv, depth = self._project_many(self.pose(k), self._points([i for i, _ in observed]))
            with np.errstate(invalid="ignore"):
                e = np.where(depth > 0, np.linalg.norm(uv - np.array([px for _, px in observed]), axis=1), np.inf)
            for (i, _), bad in zip(observed, (~(e <= 2.0 * s.landmark_max_reprojection_px)).tolist()):
                if bad:
                    self.dead.add(i)
            errors = np.minimum(e[np.isfinite(e)], 50.0)
        self._forget_marginalised()
        return KeyframeUpdate(k, len(observed), new_landmarks, rejected, float(errors.mean()) if errors.size else 0.0)

    def _triangulate_checked(self, obs: dict[int, np.ndarray], poses: dict[int, np.ndarray]) -> np.ndarray | None:
        """A landmark position from ``obs`` if parallax, depth and reprojection all pass."""
        s = self.settings
        if len(obs) < s.landmark_min_observations:
            return None
        T_cams = np.array([poses[j] @ self.T_body_cam for j in obs])
        pxs = np.array(list(obs.values()))
        rays = np.column_stack([pxs, np.ones(len(pxs))]) @ self.K_inv.T  # (n, 3), z = 1
        bearings_nav = np.einsum("nij,nj->ni", T_cams[:, :3, :3], rays)
        bearings_nav /= np.linalg.norm(bearings_nav, axis=1)[:, None]
        cos = np.clip(bearings_nav @ bearings_nav.T, -1.0, 1.0)
        if np.degrees(np.arccos(cos.min())) < s.landmark_min_parallax_deg:
            return None
        point = triangulate(list(T_cams), rays[:, :2])
        if point is None or not np.all(np.isfinite(point)):
            return None
        p = np.einsum("nji,nj->ni", T_cams[:, :3, :3], point - T_cams[:, :3, 3])  # in each camera
        depth = p[:, 2]
        if not np.all((s.landmark_min_depth_m < depth) & (depth < s.landmark_max_depth_m)):
            return None
        uv = p[:, :2] / depth[:, None] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        if np.any(np.linalg.norm(uv - pxs, axis=1) > s.landmark_max_reprojection_px):
            return None
        return point

    def iterate(self) -> int:
        """Run the extra iSAM2 updates still owed by the last keyframe (relinearisation); returns how many ran.

        The engine calls it on the frame after a keyframe (``defer_extra_iterations``), which spreads a
        keyframe's two ~12 ms updates over two frames; the estimate is then the same one frame later.
        """
        n, self.pending_iterations = self.pending_iterations, 0
        done = 0
        for _ in range(n):
            if not self._needs_relinearisation():
                break
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {})
            done += 1
        self.skipped_iterations += n - done
        return done

    def _needs_relinearisation(self) -> bool:
        """Whether an update would relinearise anything: some variable's last step beyond the threshold.

        iSAM2 relinearises at the start of an update a variable whose step exceeds ``relinearize_threshold``
        in any component; with none, an update without new factors changes nothing and is skipped.
        """
        delta = self._smoother.getDelta().vector()
        return bool(delta.size and np.max(np.abs(delta)) > self.settings.relinearize_threshold)

    def _update(self, graph, values, stamps: dict[int, float]) -> None:
        try:
            self._smoother.update(graph, values, stamps)
            self.estimate = self._smoother.calculateEstimate()
        except RuntimeError as exc:  # gtsam's IndeterminantLinearSystemException and friends
            raise SmootherFailure(f"smoother update failed: {exc}") from exc

    def _forget_marginalised(self) -> None:
        alive = self._smoother.timestamps()
        removed = [k for k in self.keyframe_stamps_ns if X(k) not in alive]
        for k in removed:
            del self.keyframe_stamps_ns[k]
        gone = [i for i in self.landmarks if L(i) not in alive]
        for i in gone:
            self.landmarks.discard(i)
            self.dead.add(i)  # a track whose landmark was marginalised is not started again
        if removed:
            for i in list(self.track_observations):
                obs = self.track_observations[i]
                for j in removed:
                    obs.pop(j, None)
                if not obs:
                    del self.track_observations[i]
        if len(self.dead) > 20000:
            self.dead = {i for i in self.dead if i in self.landmarks}

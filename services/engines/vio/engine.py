"""The vio engine: KLT front end + IMU preintegration + an iSAM2 fixed-lag smoother, one frame at a time.

Every frame: the gyroscope predicts the rotation since the last frame (seeding KLT), KLT follows the
tracks and RANSAC prunes them, and the pose is the last keyframe's smoothed state propagated by the
IMU. Every few frames (or when the tracks thin out) a keyframe goes to the smoother, which updates the
state, biases and landmarks; new corners are detected only then. Before the first pose, keyframes are
gathered until ``initialise`` finds a static or a moving start (both metric: the IMU sets the scale).

Failure handling: a frame with too few RANSAC inliers has no vision; the pose is then the IMU's
prediction and the state LOST. Vision missing longer than ``max_imu_only_s``, a smoother failure, or a
diverged state (speed, biases) drops the map: the next map starts with ``map_epoch + 1``. After vision
was lost, the next map starts from the old one's state carried over by the IMU (``Seed``): a moving
start could not observe the scale at the constant speed a blackout usually ends in. Keyframes carry
ORB descriptors oriented by the intensity centroid, as ORB's own detector would orient them.
Times inside are on the IMU clock (frame stamp + ``timeshift_cam_imu_s``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import gtsam
import numpy as np
from scipy.spatial import cKDTree

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.errors import EngineError
from arcoord.common.geometry import make_transform
from arcoord.engines import keyframes as keyframe_features
from arcoord.engines.base import Engine, EngineHealth, EngineInput, EngineKeyframe, EngineOutput, check_frame
from arcoord.engines.vio.frontend import KltFrontend, TrackedFeatures, intensity_centroid_angles_deg
from arcoord.engines.vio.imu import IMU_KEEP_S, ImuBuffer, bias_of, preintegration_params
from arcoord.engines.vio.initialise import InitKeyframe, detect_stillness, moving_start, static_start
from arcoord.engines.vio.settings import VioSettings
from arcoord.engines.vio.smoother import Smoother, SmootherFailure

log = logging.getLogger(__name__)


@dataclass
class Seed:
    """The last map's state carried over a blackout by the IMU: a new map starts from it (``start_seeded``).

    ``lost_ns``: when vision went missing; the velocity's uncertainty grows with the time since.
    """

    stamp_ns: int
    state: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias
    lost_ns: int


class VisionLost(SmootherFailure):
    """Vision missing too long: the map is dropped, its IMU-propagated state seeds the next one."""

    def __init__(self, message: str, seed: Seed):
        super().__init__(message)
        self.seed = seed


class VioEngine(Engine):
    """Visual-inertial odometry on gtsam; ``options`` override ``VioSettings`` fields."""

    def __init__(self, name: str, calibration: DeviceCalibration, **options):
        self.name = name
        self.calibration = calibration
        self.settings = VioSettings().with_options(**options)
        self.camera = calibration.camera
        self.T_body_cam = np.asarray(calibration.camera.T_body_cam, float)
        self.R_body_cam = self.T_body_cam[:3, :3]
        self.params = preintegration_params(calibration.imu)
        self.shift_ns = int(round(calibration.imu.timeshift_cam_imu_s * 1e9))
        self.frontend = KltFrontend(calibration.camera, self.settings)
        self._orb = cv2.ORB_create(nlevels=1, edgeThreshold=15, patchSize=31)
        orb = keyframe_features.OrbFeatures(n_features=self.settings.keyframe_orb_features)
        self._keyframe_orb = orb.make() if self.settings.keyframe_orb_features > 0 else None
        self._keyframe_orb_scale = orb.scale_factor
        self._imu = ImuBuffer(max(IMU_KEEP_S, self.settings.init_max_window_s + 1.0))
        self.map_epoch = 0
        self._had_map = False
        self._prev_t_ns: int | None = None
        self._frames_since_keyframe = 0
        self._keyframe_ids = np.empty(0, np.int64)
        self._keyframe_counter = 0
        self._last_vision_ns: int | None = None
        self._last_residual_px = 0.0
        self._seed: Seed | None = None
        self._reset_map()

    # ------------------------------------------------------------------ map life

    def _reset_map(self) -> None:
        self.smoother: Smoother | None = None
        self._init_keyframes: list[InitKeyframe] = []
        self._recent_raw_px: list[tuple[int, dict[int, np.ndarray]]] = []  # (stamp, {id: raw px}) of keyframes
        self._bias_guess = bias_of(np.zeros(3), np.zeros(3))
        self._published: tuple[int, np.ndarray] | None = None  # (stamp, T_local_cam) of the last one published

    def _drop_map(self, why: str, seed: Seed | None = None) -> None:
        log.warning("%s: dropping map epoch %d: %s", self.name, self.map_epoch, why)
        self._reset_map()
        self.map_epoch += 1
        self._had_map = False
        self._seed = seed

    @property
    def initialised(self) -> bool:
        return self.smoother is not None

    # ------------------------------------------------------------------ per frame

    def track(self, inp: EngineInput) -> EngineOutput:
        t_ns = int(inp.stamp_ns) + self.shift_ns
        check_frame(inp, self.camera.width, self.camera.height, t_ns, self._prev_t_ns)
        self._imu.append(inp.imu)
        bias = self.smoother.bias() if self.initialised else self._bias_guess
        R_cur_prev_cam = self._rotation_prediction(bias, t_ns)
        feats = self.frontend.track(inp.gray, R_cur_prev_cam)
        self._prev_t_ns = t_ns
        self._frames_since_keyframe += 1
        vision = feats.inliers >= self.settings.min_inliers
        if vision or self._last_vision_ns is None:
            self._last_vision_ns = t_ns
        keyframe = self._is_keyframe(feats)
        if not self.initialised:
            return self._initialising(inp, t_ns, feats, keyframe)
        try:
            return self._tracking(inp, t_ns, feats, keyframe, vision)
        except SmootherFailure as exc:
            self._drop_map(str(exc), seed=exc.seed if isinstance(exc, VisionLost) else None)
            return self._initialising_output(feats)

    def _rotation_prediction(self, bias, t_ns: int) -> np.ndarray | None:
        if self._prev_t_ns is None:
            return None
        return self._imu.camera_rotation(self.params, bias, self._prev_t_ns, t_ns, self.R_body_cam)

    def _is_keyframe(self, feats: TrackedFeatures) -> bool:
        s = self.settings
        n = self._frames_since_keyframe
        if self._keyframe_counter == 0 or n >= s.keyframe_interval_frames:
            return True
        if n >= s.keyframe_min_frames and len(self._keyframe_ids):
            kept = np.isin(self._keyframe_ids, feats.ids).mean()
            return bool(kept < s.keyframe_track_ratio)
        return False

    def _made_keyframe(self, t_ns: int) -> None:
        self._recent_raw_px.append((t_ns, dict(zip(self.frontend.ids.tolist(), self.frontend.raw_px.copy()))))
        horizon_ns = int((self.settings.still_window_s + 0.5) * 1e9)
        while self._recent_raw_px and self._recent_raw_px[0][0] < t_ns - horizon_ns:
            self._recent_raw_px.pop(0)
        self._frames_since_keyframe = 0
        self._keyframe_counter += 1
        self._keyframe_ids = self.frontend.ids.copy()

    def _health(self, feats: TrackedFeatures) -> EngineHealth:
        return EngineHealth(
            tracked_features=feats.tracked,
            inliers=feats.inliers,
            residual_px=self._last_residual_px,
            keyframes=self.smoother.window_keyframes if self.smoother is not None else len(self._init_keyframes),
        )

    def _initialising_output(self, feats: TrackedFeatures) -> EngineOutput:
        return EngineOutput(False, None, "INITIALIZING", map_epoch=self.map_epoch, health=self._health(feats))

    # ------------------------------------------------------------------ before the first pose

    def _initialising(self, inp: EngineInput, t_ns: int, feats: TrackedFeatures, keyframe: bool) -> EngineOutput:
        if not keyframe:
            return self._initialising_output(feats)
        self._advance_seed(t_ns)
        s = self.settings
        self.frontend.detect(inp.gray)
        ids, und = self.frontend.ids.copy(), self.frontend.undistorted_px.copy()
        if len(ids) < 2 * s.min_inliers:  # e.g. a dark frame: the start's window begins after it
            self._init_keyframes = []
            self._made_keyframe(t_ns)
            return self._initialising_output(feats)
        pim = None
        if self._init_keyframes:
            try:
                pim = self._imu.preintegrate(self.params, self._bias_guess, self._init_keyframes[-1].stamp_ns, t_ns)
            except EngineError:
                self._init_keyframes = []  # an IMU gap: start the window again
        self._init_keyframes.append(InitKeyframe(t_ns, pim, ids, und))
        self._made_keyframe(t_ns)
        while (t_ns - self._init_keyframes[0].stamp_ns) * 1e-9 > s.init_max_window_s:
            self._init_keyframes.pop(0)
            self._init_keyframes[0].pim = None
        first_ns = self._init_keyframes[0].stamp_ns
        span_s = (t_ns - first_ns) * 1e-9
        imu = self._imu.window(t_ns - int(s.still_window_s * 1e9), t_ns)
        if self._still(t_ns, imu):
            R_nav_body, gyro_bias = static_start(imu, self.calibration.imu.T_body_imu)
            bias = bias_of(gyro_bias, np.zeros(3))
            self.smoother = Smoother(self.camera, self.T_body_cam, s, t_ns)
            self.smoother.start_static(t_ns, make_transform(R_nav_body, np.zeros(3)), bias, ids, und)
            log.info("%s: static start at %.2f s (gyro bias %s rad/s)", self.name, t_ns * 1e-9, np.round(gyro_bias, 4))
            return self._started(inp, t_ns, feats)
        if self._seed is not None:
            seed = self._seed
            age_s = (t_ns - seed.lost_ns) * 1e-9
            sigma = s.seed_velocity_sigma_m_s + s.seed_velocity_sigma_growth_m_s2 * age_s
            smoother = Smoother(self.camera, self.T_body_cam, s, t_ns)
            try:
                smoother.start_seeded(t_ns, seed.state, seed.bias, sigma, ids, und)
            except SmootherFailure as exc:
                log.debug("seeded start refused by the smoother: %s", exc)
                self._seed = None
                return self._initialising_output(feats)
            self.smoother = smoother
            log.info("%s: seeded start at %.2f s, %.2f s after vision was lost (speed %.2f +- %.2f m/s)", self.name,
                     t_ns * 1e-9, age_s, np.linalg.norm(seed.state.velocity()), sigma)  # fmt: skip
            return self._started(inp, t_ns, feats)
        if span_s >= s.init_window_s:
            result = moving_start(self._init_keyframes, self.camera.K, self.T_body_cam, s, self._bias_guess)
            if result is not None:
                smoother = Smoother(self.camera, self.T_body_cam, s, first_ns)
                try:
                    smoother.start_moving(
                        [kf.stamp_ns for kf in self._init_keyframes],
                        [kf.pim for kf in self._init_keyframes],
                        [(kf.ids, kf.undistorted_px) for kf in self._init_keyframes],
                        result,
                    )
                except SmootherFailure as exc:
                    log.debug("moving start refused by the smoother: %s", exc)
                    return self._initialising_output(feats)
                self.smoother = smoother
                log.info("%s: moving start at %.2f s over %d keyframes (|g| %.2f, residual %.2f px, %d landmarks)",
                         self.name, t_ns * 1e-9, len(self._init_keyframes), result.gravity_norm_m_s2,
                         result.residual_px, len(result.landmarks_nav_m))  # fmt: skip
                return self._started(inp, t_ns, feats)
        return self._initialising_output(feats)

    def _advance_seed(self, t_ns: int) -> None:
        """Carry the seed to ``t_ns`` with the IMU; forget it when too old or the IMU has a gap."""
        seed = self._seed
        if seed is None or t_ns <= seed.stamp_ns:
            return
        if (t_ns - seed.lost_ns) * 1e-9 > self.settings.seed_max_age_s:
            log.info("%s: the previous map's state is too old to seed a new map", self.name)
            self._seed = None
            return
        try:
            pim = self._imu.preintegrate(self.params, seed.bias, seed.stamp_ns, t_ns)
        except EngineError:
            self._seed = None
            return
        self._seed = Seed(t_ns, pim.predict(seed.state, seed.bias), seed.bias, seed.lost_ns)

    def _still(self, t_ns: int, imu: ImuSamples) -> bool:
        """Whether the device rested over the last ``still_window_s``: IMU means steady, tracks not moving."""
        t0_ns = t_ns - int(self.settings.still_window_s * 1e9)
        older = [raw for stamp, raw in self._recent_raw_px if stamp <= t0_ns]
        if not older:
            return False
        raw = older[-1]
        now = dict(zip(self.frontend.ids.tolist(), self.frontend.raw_px))
        common = [i for i in raw if i in now]
        if len(common) < 10:
            return False
        flow_px = float(np.median([np.linalg.norm(now[i] - raw[i]) for i in common]))
        return detect_stillness(imu, flow_px, self.settings)

    def _started(self, inp: EngineInput, t_ns: int, feats: TrackedFeatures) -> EngineOutput:
        self._had_map = True
        self._seed = None
        self._init_keyframes = []
        self._last_vision_ns = t_ns
        T = self.smoother.pose()
        return EngineOutput(True, T, "TRACKING", map_epoch=self.map_epoch, metric=True, health=self._health(feats),
                            keyframe=self._keyframe(inp, T), gravity_aligned=True)  # fmt: skip

    # ------------------------------------------------------------------ tracking

    def _tracking(self, inp: EngineInput, t_ns: int, feats: TrackedFeatures, keyframe: bool,
                  vision: bool) -> EngineOutput:  # fmt: skip
        s = self.settings
        sm = self.smoother
        last_kf_ns = sm.keyframe_stamps_ns[sm.latest]
        try:
            pim = self._imu.preintegrate(self.params, sm.bias(), last_kf_ns, t_ns)
        except EngineError as exc:
            raise SmootherFailure(f"no IMU since the last keyframe: {exc}") from exc
        if (t_ns - self._last_vision_ns) * 1e-9 > s.max_imu_only_s:
            seed = Seed(last_kf_ns, sm.nav_state(), sm.bias(), self._last_vision_ns)
            raise VisionLost(f"no vision for {(t_ns - self._last_vision_ns) * 1e-9:.2f} s", seed)
        kf_out = None
        if keyframe:
            still = self._still(t_ns, self._imu.window(t_ns - int(s.still_window_s * 1e9), t_ns))
            self.frontend.detect(inp.gray)
            update = sm.add_keyframe(t_ns, pim, self.frontend.ids, self.frontend.undistorted_px, still=still)
            self.frontend.drop(sm.dead)
            sm.dead.clear()
            self._made_keyframe(t_ns)
            if update.observations:
                self._last_residual_px = update.residual_px
            self._check_divergence()
            T = sm.pose()
            kf_out = self._keyframe(inp, T)
        else:
            if sm.iterate():
                pim = self._imu.preintegrate(self.params, sm.bias(), last_kf_ns, t_ns)  # the bias was refined
                self._check_divergence()
            T = pim.predict(sm.nav_state(), sm.bias()).pose().matrix()
        state = "TRACKING" if vision else "LOST"
        return EngineOutput(True, T, state, map_epoch=self.map_epoch, metric=True, health=self._health(feats),
                            keyframe=kf_out, gravity_aligned=True)  # fmt: skip

    def _check_divergence(self) -> None:
        s = self.settings
        sm = self.smoother
        speed = float(np.linalg.norm(sm.velocity()))
        bias = sm.bias()
        ba = float(np.linalg.norm(bias.accelerometer()))
        bg = float(np.linalg.norm(bias.gyroscope()))
        if speed > s.max_speed_m_s or ba > s.max_accel_bias_m_s2 or bg > s.max_gyro_bias_rad_s:
            raise SmootherFailure(f"state diverged: speed {speed:.2f} m/s, |ba| {ba:.3f} m/s^2, |bg| {bg:.3f} rad/s")

    def _keyframe(self, inp: EngineInput, T_local_body: np.ndarray) -> EngineKeyframe | None:
        """The keyframe for the global map (None when the last one published shows nearly the same view: the
        global map keeps one keyframe per ``keyframe_publish_spacing_*``): the tracks (oriented ORB descriptors at
        their raw pixels, on their landmarks), then, with ``keyframe_orb_features``, multi-scale ORB keypoints of the
        image away from the tracks, on the smoother's landmarks their projection lands on (more of the view to
        recognise it by)."""
        s = self.settings
        T_local_cam = T_local_body @ self.T_body_cam
        if self._published is not None:
            stamp_ns, T_last = self._published
            moved_m = float(np.linalg.norm(T_local_cam[:3, 3] - T_last[:3, 3]))
            cos = np.clip((np.trace(T_last[:3, :3].T @ T_local_cam[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
            if (moved_m < s.keyframe_publish_spacing_m and np.degrees(np.arccos(cos)) < s.keyframe_publish_spacing_deg
                    and (inp.stamp_ns - stamp_ns) * 1e-9 < s.keyframe_publish_interval_s):  # fmt: skip
                return None
        self._published = (inp.stamp_ns, T_local_cam)
        fe = self.frontend
        angles = intensity_centroid_angles_deg(inp.gray, fe.raw_px).tolist()
        keypoints = [cv2.KeyPoint(float(x), float(y), 31.0, a, 0.0, 0, i)
                     for i, ((x, y), a) in enumerate(zip(fe.raw_px.tolist(), angles))]  # fmt: skip
        described, descriptors = self._orb.compute(inp.gray, keypoints)
        if descriptors is None or not described:
            index = np.empty(0, np.int64)
            descriptors = np.empty((0, 32), np.uint8)
        else:
            index = np.array([kp.class_id for kp in described], np.int64)
        ids = fe.ids[index]
        positions = self.smoother.landmark_positions(fe.ids) if self.smoother is not None else {}
        track_px = fe.undistorted_px[index].astype(np.float32).reshape(-1, 2)
        px, octaves = track_px, np.zeros(len(index), np.int64)
        track_angles = np.array([kp.angle for kp in described], np.float32) if len(index) else np.empty(0, np.float32)
        angles_out, descriptors = track_angles, np.asarray(descriptors, np.uint8).reshape(-1, 32)
        landmark_ids = np.array([i if i in positions else -1 for i in ids.tolist()], np.int64)
        if self._keyframe_orb is not None:
            extra = keyframe_features.detect(self._keyframe_orb, inp.gray, self.camera)
            if len(extra.keypoints_px) and len(track_px):
                far = cKDTree(track_px).query(extra.keypoints_px)[0] > s.keyframe_orb_min_gap_px
            else:
                far = np.ones(len(extra.keypoints_px), bool)
            free = sorted(set(positions) - set(landmark_ids[landmark_ids >= 0].tolist()))
            extra_ids = keyframe_features.attach(
                extra.keypoints_px[far], extra.octaves[far], self._keyframe_orb_scale, self.camera.K, T_local_cam,
                np.array(free, np.int64), np.array([positions[i] for i in free], float).reshape(-1, 3),
            )  # fmt: skip
            px = np.concatenate([px, extra.keypoints_px[far]])
            octaves = np.concatenate([octaves, extra.octaves[far]])
            angles_out = np.concatenate([angles_out, extra.angles_deg[far]])
            descriptors = np.concatenate([descriptors, extra.descriptors[far]])
            landmark_ids = np.concatenate([landmark_ids, extra_ids])
        used = sorted(set(landmark_ids[landmark_ids >= 0].tolist()))
        unique = np.array(used, np.int64)
        return EngineKeyframe(
            keyframe_id=self._keyframe_counter,
            T_local_cam=T_local_cam,
            keypoints_px=px,
            octaves=octaves,
            angles_deg=angles_out,
            descriptors=descriptors,
            landmark_ids=landmark_ids,
            landmark_ids_unique=unique,
            landmarks_local_m=np.array([positions[i] for i in used], float).reshape(-1, 3),
            scale_factor=self._keyframe_orb_scale,
        )

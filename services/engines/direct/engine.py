"""The direct engine: photometric odometry against inverse-depth keyframes, made metric by the IMU.

Every frame: the gyroscope predicts the rotation since the last frame (and is a tight prior on it:
direct alignment alone trades rotation for translation), a constant velocity the translation; ``align``
finds the pose and brightness against the current keyframe (coarse to fine); ``update_depths`` refines
the keyframe's inverse depths from the frame (every ``depth_update_every`` frames). A frame seeing too
little of the keyframe, too far from it, or agreeing too little, moves to an older keyframe that sees it
well (``_reuse_keyframe``: the map's drift snaps back) or becomes the next keyframe (``next_keyframe``).
Every few frames the camera's path joins the scale window; ``align_scale`` finds the metric scale,
gravity and bias corrections from it and the preintegrated IMU, and the map is rescaled by it
(``_rescale_map``), so its scale cannot drift far. The gyroscope's bias is also followed frame by frame
from how far the image pulls each tracked rotation off the gyroscope's (``_track_gyro_bias``), which
lets the prior be tight enough to hold the rotation's drift near the gyroscope's own. Once a sure scale
window has solved the body's velocity, the preintegrated accelerometer predicts each frame's translation
too (``_imu_translation``), a weak prior that matters where the keyframe's depths are still guesses
(after a fast turn, when keyframes follow each other with no baseline).

Output: until the scale is found and has settled (``_settle``) the poses are provisional (state
INITIALIZING, not metric; a new epoch when the map is first rescaled to metres); then metric: rotations
are the map's, positions are integrated from its steps (a rescaled map bends the path a little instead of
making it jump, and a reused keyframe's correction is taken at ``snap_rate_m_s``). A frame that fails to
track is LOST with the motion model's prediction; after ``max_lost_frames`` such frames the map is dropped
and a new one starts (new epoch, scale unknown again). Times inside are on the IMU clock (frame stamp +
``timeshift_cam_imu_s``).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from arcoord.common.calibration import DeviceCalibration, undistort_pixels
from arcoord.common.errors import EngineError
from arcoord.common.geometry import invert_transform
from arcoord.engines.base import Engine, EngineHealth, EngineInput, EngineKeyframe, EngineOutput, check_frame
from arcoord.engines.direct import kernels
from arcoord.engines.direct.depth import Keyframe, next_keyframe, refresh_tracking, seeded_keyframe, update_depths
from arcoord.engines.direct.initialise import TwoViewBootstrap
from arcoord.engines.direct.photometric import Alignment, align, level_intrinsics, pyramid, steering_variance
from arcoord.engines.direct.scale import ScaleEstimate, ScaleSample, align_scale, imu_deltas
from arcoord.engines.direct.settings import DirectSettings
from arcoord.engines.vio.imu import ImuBuffer, bias_of, camera_rotation_of, preintegration_params

log = logging.getLogger(__name__)

MAX_GYRO_BIAS_RAD_S = 0.1  # the tracked bias is held below this (a MEMS gyroscope's is ~0.01; a bound, not a model)


class DirectEngine(Engine):
    """Direct monocular odometry with IMU scale; ``options`` override ``DirectSettings`` fields."""

    def __init__(self, name: str, calibration: DeviceCalibration, **options):
        self.name = name
        self.calibration = calibration
        self.settings = s = DirectSettings().with_options(**options)
        kernels.warm_up()  # compiled now, not during the first frames
        cam = calibration.camera
        self.camera = cam
        self.K = cam.K
        self.T_body_cam = np.asarray(cam.T_body_cam, float)
        self.T_cam_body = invert_transform(self.T_body_cam)
        self.params = preintegration_params(calibration.imu)
        self.shift_ns = int(round(calibration.imu.timeshift_cam_imu_s * 1e9))
        self._undistort = None
        if cam.is_distorted:
            self._undistort = cv2.initUndistortRectifyMap(
                self.K, np.array(cam.distortion_coefficients), None, self.K, (cam.width, cam.height), cv2.CV_16SC2
            )
        self._levels = max(s.coarsest_level, s.depth_level) + 1
        self._imu = ImuBuffer(s.scale_window_s + 2.0)
        self._orb = cv2.ORB_create(nfeatures=400, scaleFactor=1.2, nlevels=4, edgeThreshold=19)
        self.map_epoch = 0
        self._point_ids = 0
        self._keyframe_ids = 0
        self._prev_t_ns: int | None = None
        self._gyro_bias = np.zeros(3)
        self._bias_updates = 0
        self._R_imu_cam = np.asarray(calibration.imu.T_body_imu, float)[:3, :3].T @ self.T_body_cam[:3, :3]
        self.reused_keyframes = 0
        self._new_map()

    # ------------------------------------------------------------------ map life

    def _new_map(self) -> None:
        self.keyframe: Keyframe | None = None
        self._keyframes: list[Keyframe] = []  # the map's keyframes (the current one too), oldest first
        self._bootstrap: TwoViewBootstrap | None = None
        self._boot_levels: list[np.ndarray] | None = None
        self._boot_t_ns = 0
        self._T_cur_kf = np.eye(4)  # the last tracked frame's pose, from the keyframe
        self._motion = np.eye(4)  # T_cur_prev of the last step (constant-velocity model)
        self._frames_since_keyframe = 0
        self._keyframes_in_map = 0
        self._lost = 0
        self._frame_count = 0
        self._samples: list[ScaleSample] = []
        self._metric = False  # the output is metric (the map's scale found and settled)
        self._settled = 0  # scale windows in a row that agreed with the map's scale ...
        self._settled_from_ns = 0  # ... since this one
        self._gravity_map: np.ndarray | None = None
        self._v_m_s: np.ndarray | None = None  # body velocity (map frame, metric) at the last frame, from the IMU
        self._accel_bias = np.zeros(3)
        self._m_per_unit = 1.0  # metres per map unit, as the last scale window left the map
        self._first_scales: list[float] = []
        self._since_alignment = 0
        self._p_out: np.ndarray | None = None  # metric output position (local frame) of the last frame
        self._pending_m = np.zeros(3)  # drift corrections (keyframe reuse) the output has still to take
        self._c_at_rescale: np.ndarray | None = None  # camera centre (map frame) at the last scale correction
        self._rescaled_at_id = 0  # the keyframe counter then: older keyframes keep their place (rescale_old_keyframes)
        self._out_t_ns: int | None = None
        self._last_T_map_cam: np.ndarray | None = None
        self._last_alignment: Alignment | None = None
        self._path_map = 0.0  # distance the camera travelled in this map (map units)
        self._path_at: dict[int, float] = {}  # keyframe id -> the path travelled when it was made

    def _drop_map(self, why: str) -> None:
        log.warning("%s: dropping map epoch %d: %s", self.name, self.map_epoch, why)
        self.map_epoch += 1
        self._new_map()

    # ------------------------------------------------------------------ per frame

    def track(self, inp: EngineInput) -> EngineOutput:
        s = self.settings
        t_ns = int(inp.stamp_ns) + self.shift_ns
        check_frame(inp, self.camera.width, self.camera.height, t_ns, self._prev_t_ns)
        self._imu.append(inp.imu)
        gray = inp.gray if self._undistort is None else cv2.remap(inp.gray, *self._undistort, cv2.INTER_LINEAR)
        levels = pyramid(gray, self._levels)
        pim = self._preintegrate_frame(t_ns)
        R_cur_prev = None if pim is None else camera_rotation_of(pim, self.T_body_cam[:3, :3])
        prev_t_ns, self._prev_t_ns = self._prev_t_ns, t_ns
        if self.keyframe is None:
            if not self._start(gray, levels, t_ns, R_cur_prev):
                return EngineOutput(False, None, "INITIALIZING", map_epoch=self.map_epoch)
            return self._output(inp, t_ns, self.keyframe.T_map_cam @ invert_transform(self._T_cur_kf), "INITIALIZING")
        kf = self.keyframe
        # prediction: the gyroscope's rotation, the last step's translation
        step = self._motion.copy()
        if R_cur_prev is not None:
            step[:3, :3] = R_cur_prev
        T_pred = step @ self._T_cur_kf
        R_prior = None if R_cur_prev is None else R_cur_prev @ self._T_cur_kf[:3, :3]
        t_prior = self._imu_translation(pim, prev_t_ns, t_ns, R_cur_prev, kf)
        gain = _exposure(levels, kf)
        s2 = steering_variance(kf.rho, kf.sigma2, s.steer_sigma_ratio, s.min_steering_points)
        result = align(levels, kf.tracking, kf.x_n, kf.rho, s2, self.K, T_pred, gain, R_prior, s, t_prior)
        self._last_alignment = result
        if not self._tracked(result):
            self._lost += 1
            self._T_cur_kf = T_pred
            if self._lost > s.max_lost_frames:
                self._drop_map(f"{self._lost} frames failed to track")
                self._start(gray, levels, t_ns, None)
                return EngineOutput(False, None, "INITIALIZING", map_epoch=self.map_epoch)
            return self._output(inp, t_ns, kf.T_map_cam @ invert_transform(T_pred), "LOST")
        self._lost = 0
        if R_cur_prev is not None and s.gyro_bias_track_gain > 0.0:
            self._track_gyro_bias(R_cur_prev, result.T_cur_kf[:3, :3] @ self._T_cur_kf[:3, :3].T, t_ns - prev_t_ns)
        self._motion = result.T_cur_kf @ invert_transform(self._T_cur_kf)
        self._path_map += float(np.linalg.norm(invert_transform(self._motion)[:3, 3]))
        self._T_cur_kf = result.T_cur_kf
        self._frames_since_keyframe += 1
        self._frame_count += 1
        if self._frame_count % s.depth_update_every == 0 or self._frames_since_keyframe <= 2:
            update_depths(kf, levels, result.T_cur_kf, result.affine, self.K, s)
        T_map_cam = kf.T_map_cam @ invert_transform(result.T_cur_kf)
        made = False
        if self._needs_keyframe(result):
            made = self._switch_keyframe(levels, t_ns)
            snapped = self.keyframe.T_map_cam @ invert_transform(self._T_cur_kf)
            if not made and self._last_T_map_cam is not None:
                self._absorb_snap(T_map_cam, snapped)
            T_map_cam = snapped
        elif self._frame_count % 5 == 0:
            refresh_tracking(kf, s)
        if self._frame_count % s.scale_sample_every == 0:
            self._add_scale_sample(t_ns, T_map_cam)  # may rescale the map
            T_map_cam = self.keyframe.T_map_cam @ invert_transform(self._T_cur_kf)
        state = "TRACKING" if self._metric else "INITIALIZING"
        return self._output(inp, t_ns, T_map_cam, state, keyframe=made)

    def _absorb_snap(self, T_map_cam: np.ndarray, snapped: np.ndarray) -> None:
        """A reused keyframe moved the map's idea of this frame from ``T_map_cam`` to ``snapped`` (its drift).

        The output takes the correction gradually (``snap_rate_m_s``), so it never jumps; the scale window's
        path moves with the frame, or the snap would look like motion to the scale alignment (it did: with
        the window left behind, reuse drove the scale 15-30 % off on room1, room2 and multi3).
        """
        shift = snapped[:3, 3] - T_map_cam[:3, 3]
        T_fix = snapped @ invert_transform(T_map_cam)
        self._samples = [ScaleSample(x.stamp_ns, T_fix[:3, :3] @ x.R_map_cam, T_fix[:3, :3] @ x.c_map + T_fix[:3, 3])
                         for x in self._samples]  # fmt: skip
        self._last_T_map_cam = self._last_T_map_cam.copy()
        self._last_T_map_cam[:3, 3] += shift
        if self._metric:
            self._pending_m = self._pending_m + shift
        if self._c_at_rescale is not None:
            self._c_at_rescale = T_fix[:3, :3] @ self._c_at_rescale + T_fix[:3, 3]

    def _start(self, gray: np.ndarray, levels, t_ns: int, R_cur_prev: np.ndarray | None) -> bool:
        """Advance the two-view start; True once the map's first keyframe exists (this frame tracked against it)."""
        s = self.settings
        boot = self._bootstrap
        if boot is None or not boot.usable or boot.frames > s.init_max_frames:
            self._bootstrap = TwoViewBootstrap(gray, self.K, s)
            self._boot_levels, self._boot_t_ns = levels, t_ns
            return False
        start = boot.add(gray, R_cur_prev)
        if start is None:
            return False
        self.keyframe = kf = seeded_keyframe(self._keyframe_ids, self._boot_t_ns, self._boot_levels, self.K, s,
                                             self._point_ids, start.corners_px, start.inverse_depths)  # fmt: skip
        self._bootstrap = self._boot_levels = None
        self._remember(kf)
        self._keyframe_ids += 1
        self._point_ids += len(kf.u)
        self._keyframes_in_map = 1
        gain = _exposure(levels, kf)
        for _ in range(2):  # refine the seeded depths with this frame, then its pose with them
            update_depths(kf, levels, start.T_cur_first, gain, self.K, s)
        refresh_tracking(kf, s)
        result = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, self.K, start.T_cur_first, gain,
                       start.T_cur_first[:3, :3], s)  # fmt: skip
        self._last_alignment = result
        self._T_cur_kf = result.T_cur_kf
        self._motion = np.eye(4)
        self._motion[:3, 3] = result.T_cur_kf[:3, 3] / max(boot.frames, 1)
        log.info("%s: map epoch %d started over %d frames (parallax %.1f px, %d corners, %d points)", self.name,
                 self.map_epoch, boot.frames, start.parallax_px, start.inliers, len(kf.u))  # fmt: skip
        self._add_scale_sample(self._boot_t_ns, kf.T_map_cam)
        self._add_scale_sample(t_ns, kf.T_map_cam @ invert_transform(self._T_cur_kf))
        return True

    def _tracked(self, result: Alignment) -> bool:
        s = self.settings
        if result.points == 0 or result.visible < s.min_visible_ratio * result.points:
            return False
        return result.inliers >= s.min_inlier_ratio * max(result.visible, 1)

    def _needs_keyframe(self, result: Alignment) -> bool:
        s = self.settings
        if self._frames_since_keyframe < s.keyframe_min_frames:
            return False
        kf = self.keyframe
        alive = kf.alive
        mean_rho = float(np.mean(kf.rho[alive])) if alive.any() else s.initial_inverse_depth
        parallax = float(np.linalg.norm(result.T_cur_kf[:3, 3])) * mean_rho
        visible = result.visible / max(result.points, 1)
        agreeing = result.inliers / max(result.visible, 1)
        return (
            parallax > s.keyframe_flow_ratio or visible < s.keyframe_visible_ratio or agreeing < s.keyframe_inlier_ratio
        )

    def _switch_keyframe(self, levels, t_ns: int) -> bool:
        """Move to a known keyframe that sees this frame well (the map's drift snaps back), else make one.

        True if a new keyframe was made.
        """
        old = self.keyframe
        if self._reuse_keyframe(levels, old):
            return False
        self.keyframe = next_keyframe(old, self._T_cur_kf, self._keyframe_ids, t_ns, levels, self.K, self.settings,
                                      self._point_ids)  # fmt: skip
        self._remember(self.keyframe)
        self._keyframe_ids += 1
        self._point_ids += len(self.keyframe.u)
        self._keyframes_in_map += 1
        self._frames_since_keyframe = 0
        self._T_cur_kf = np.eye(4)
        return True

    def _remember(self, kf: Keyframe) -> None:
        kf.levels[0] = None  # full resolution is never tracked against: 3/4 of a keyframe's memory
        self._keyframes.append(kf)
        self._path_at[kf.keyframe_id] = self._path_map
        if len(self._keyframes) > self.settings.max_keyframes:
            self._path_at.pop(self._keyframes.pop(0).keyframe_id, None)

    def _reuse_keyframe(self, levels, old: Keyframe) -> bool:
        """Track against the nearest older keyframe viewing the same way; True if it agrees well enough."""
        s = self.settings
        T_map_cur = old.T_map_cam @ invert_transform(self._T_cur_kf)
        candidates = []
        for kf in self._keyframes:
            if kf is old or not kf.alive.any():
                continue
            distance = float(np.linalg.norm(kf.T_map_cam[:3, 3] - T_map_cur[:3, 3]))
            cos = float(kf.T_map_cam[:3, 2] @ T_map_cur[:3, 2])
            parallax = distance * float(np.median(kf.rho[kf.alive]))
            if parallax < s.reuse_parallax and cos > np.cos(np.radians(s.reuse_angle_deg)):
                candidates.append((distance, kf))
        for _, kf in sorted(candidates, key=lambda c: c[0])[: s.reuse_tries]:
            T_cur_kf = invert_transform(T_map_cur) @ kf.T_map_cam
            gain = _exposure(levels, kf)
            result = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, self.K, T_cur_kf, gain, None, s)
            visible = result.visible / max(result.points, 1)
            if visible < s.reuse_visible_ratio or result.inliers < s.reuse_inlier_ratio * max(result.visible, 1):
                continue
            # a plausible drift only: what the map travelled since that keyframe bounds the correction
            T_map_new = kf.T_map_cam @ invert_transform(result.T_cur_kf)
            correction = float(np.linalg.norm(T_map_new[:3, 3] - T_map_cur[:3, 3]))
            travelled = self._path_map - self._path_at.get(kf.keyframe_id, self._path_map)
            turn = np.degrees(np.arccos(np.clip((np.trace(T_map_new[:3, :3].T @ T_map_cur[:3, :3]) - 1) / 2, -1, 1)))
            if correction <= s.reuse_max_drift_ratio * travelled and turn <= s.reuse_max_rotation_deg:
                self.keyframe = kf
                self._T_cur_kf = result.T_cur_kf
                self._frames_since_keyframe = 0
                self.reused_keyframes += 1
                return True
        return False

    def _imu_translation(self, pim, prev_t_ns, t_ns: int, R_cur_prev, kf: Keyframe) -> np.ndarray | None:
        """The translation of T_cur_kf the IMU predicts from the last frame (None: off or not known yet).

        The body's velocity comes from the last scale window (which solves it) and is carried from frame to
        frame by the preintegrated accelerometer (``pim``, this frame's; None: no IMU, the velocity is lost);
        positions are in map units (``_m_per_unit``).
        """
        if (self.settings.imu_translation_sigma_m <= 0 or self._v_m_s is None or self._gravity_map is None
                or self._last_T_map_cam is None):  # fmt: skip
            return None
        if pim is None:
            self._v_m_s = None
            return None
        _, dP, dV = imu_deltas(pim, self._imu_bias())
        dt = (t_ns - prev_t_ns) * 1e-9
        T_prev = self._last_T_map_cam
        l_cam = self.T_cam_body[:3, 3]
        R_i = T_prev[:3, :3] @ self.T_cam_body[:3, :3]
        g = self._gravity_map
        step_m = self._v_m_s * dt + 0.5 * g * dt**2 + R_i @ dP
        self._v_m_s = self._v_m_s + g * dt + R_i @ dV
        R_map_cur = T_prev[:3, :3] @ R_cur_prev.T
        p_i = T_prev[:3, 3] + T_prev[:3, :3] @ l_cam
        c_j = p_i + step_m / self._m_per_unit - R_map_cur @ l_cam
        T_map_cur = np.eye(4)
        T_map_cur[:3, :3], T_map_cur[:3, 3] = R_map_cur, c_j
        return (invert_transform(T_map_cur) @ kf.T_map_cam)[:3, 3]

    def _imu_bias(self):
        return bias_of(self._gyro_bias, self._accel_bias)

    def _preintegrate_frame(self, t_ns: int):
        """The IMU since the last frame, preintegrated once for both priors (None: first frame, or no IMU there).

        The rotation does not depend on the accelerometer's bias, so one preintegration with both biases
        serves the gyroscope's rotation and the accelerometer's translation.
        """
        if self._prev_t_ns is None:
            return None
        try:
            return self._imu.preintegrate(self.params, self._imu_bias(), self._prev_t_ns, t_ns)
        except EngineError:
            return None

    def _track_gyro_bias(self, R_cur_prev_gyro: np.ndarray, R_cur_prev_vision: np.ndarray, dt_ns: int) -> None:
        """Move the gyroscope bias toward what the tracked rotation says (the prior's innovation, integrated).

        The tracked step is the gyroscope's pulled part of the way toward the image's; a bias error shows as
        a pull in the same direction frame after frame (first order: the step's residual rotation is
        (b_est - b_true) dt), so each frame takes ``gyro_bias_track_gain`` of it off the bias.
        """
        if dt_ns <= 0:
            return
        e_cam = cv2.Rodrigues(R_cur_prev_gyro @ R_cur_prev_vision.T)[0].reshape(3)
        e_imu = self._R_imu_cam @ e_cam
        bias = self._gyro_bias - self.settings.gyro_bias_track_gain * e_imu / (dt_ns * 1e-9)
        norm = float(np.linalg.norm(bias))
        self._gyro_bias = bias if norm <= MAX_GYRO_BIAS_RAD_S else bias * (MAX_GYRO_BIAS_RAD_S / norm)
        self._bias_updates += 1
        if self._bias_updates % 150 == 0:
            log.debug("%s: gyroscope bias %s rad/s", self.name, np.round(self._gyro_bias, 4))

    # ------------------------------------------------------------------ scale

    def _add_scale_sample(self, t_ns: int, T_map_cam: np.ndarray) -> None:
        s = self.settings
        self._samples.append(ScaleSample(t_ns, T_map_cam[:3, :3].copy(), T_map_cam[:3, 3].copy()))
        while (t_ns - self._samples[0].stamp_ns) * 1e-9 > s.scale_window_s:
            self._samples.pop(0)
        self._since_alignment += 1
        span_s = (t_ns - self._samples[0].stamp_ns) * 1e-9
        if span_s < s.scale_min_window_s or self._since_alignment < s.scale_align_every:
            return
        self._since_alignment = 0
        try:
            pims = [self._imu.preintegrate(self.params, bias_of(np.zeros(3), np.zeros(3)), a.stamp_ns, b.stamp_ns)
                    for a, b in zip(self._samples[:-1], self._samples[1:])]  # fmt: skip
            est = align_scale(self._samples, pims, self.T_body_cam, self._gravity_map, self._gyro_bias)
        except EngineError as exc:
            log.debug("%s: no scale from this window: %s", self.name, exc)
            return
        self._take_window(est, t_ns, T_map_cam)

    def _take_window(self, est: ScaleEstimate, t_ns: int, T_map_cam: np.ndarray) -> None:
        """Use one window's alignment: find the scale, or correct the map's by it; settle or unsettle the output."""
        s = self.settings
        log.debug("%s: window scale %.3f +- %.3f, |g| free %.2f, rms accel %.2f, fit %.2f at %.2f s", self.name,
                  est.scale, est.sigma, est.gravity_norm_free, est.rms_accel_m_s2, est.fit_rms,
                  t_ns * 1e-9)  # fmt: skip
        if est.scale <= 0 or est.rms_accel_m_s2 < s.min_acceleration_m_s2:
            return
        if self._gravity_map is None:
            # the first scale: |g| must come out right, and successive windows must agree
            if abs(est.gravity_norm_free - 9.81) > s.scale_gravity_tolerance or est.sigma > 0.3 * est.scale:
                self._first_scales.clear()
                return
            self._first_scales.append(est.scale)
            recent = np.array(self._first_scales[-s.scale_agreeing_windows :])
            if len(recent) < s.scale_agreeing_windows or recent.std() > s.scale_agreement * recent.mean():
                return
            log.info("%s: scale found at %.2f s: %.3f +- %.3f, |g| free %.2f m/s^2, gyro bias %s", self.name,
                     t_ns * 1e-9, est.scale, est.sigma, est.gravity_norm_free,
                     np.round(est.gyro_bias_rad_s, 4))  # fmt: skip
            self._rescale_map(float(np.median(recent)))
            self._m_per_unit = est.scale / float(np.median(recent))
            self._c_at_rescale = T_map_cam[:3, 3] * float(np.median(recent))  # the output's path starts here
            self.map_epoch += 1  # the output frame changes scale: a new epoch
            self._p_out = None
            self._settled = 0
            self._metric = False  # (flagged by the windows that follow, see _settle)
            if s.metric_sure_at_found and self._sure(est):
                self._metric = True
                log.info("%s: metric at %.2f s: the scale found is sure (%.3f +- %.3f, fit %.2f)", self.name,
                         t_ns * 1e-9, est.scale, est.sigma, est.fit_rms)  # fmt: skip
        elif est.sigma <= 0.3 * est.scale:  # corrected as far as the estimate is sure
            gain = s.scale_smoothing * min(1.0, (s.scale_max_sigma_ratio * est.scale / est.sigma) ** 2)
            factor = 1.0 + gain * (est.scale - 1.0)
            self._correct_scale(factor, T_map_cam)
            self._m_per_unit = est.scale / factor
            if not self._metric:
                self._settle(est, t_ns)
            elif s.metric_drop_fit > 0 and est.fit_rms > s.metric_drop_fit:
                self._unsettle(est, t_ns)
        self._gravity_map = est.gravity_map
        self._gyro_bias = self._gyro_bias + s.gyro_bias_gain * (est.gyro_bias_rad_s - self._gyro_bias)
        self._accel_bias = np.asarray(est.accel_bias_m_s2, float)
        # the velocity is only as good as the window (the walk's, of 12-15 % scale sigma, misled the prior)
        sure = est.velocity_m_s is not None and est.sigma <= s.scale_max_sigma_ratio * est.scale
        self._v_m_s = np.asarray(est.velocity_m_s, float) if sure else None

    def _settle(self, est, t_ns: int) -> None:
        """Flag the output metric once the windows since the scale was found agree and fit for ``metric_settled_s``.

        A window agrees when it finds the map within ``metric_settled_tolerance`` of its scale and fits: the
        alignment's whitened residual is at most ``metric_max_fit`` (and its scale's sigma is within
        ``metric_max_sigma_ratio`` of it). A young map's scale moves while its
        depths converge (through H.264, room2's first windows after the scale was found asked for 0.94, 0.95,
        0.72, 0.86, ...) and its path then fits the IMU's badly (0.4-1.2 on room2's fast turns, against 0.05-0.25
        elsewhere): flagged then, the output's first seconds carried that error. Until then the map is rescaled
        as after, only the output is not called metric; one window that does not agree starts again. One that
        agrees and is sure (``_sure``) flags it at once.
        """
        s = self.settings
        close = (abs(est.scale - 1.0) <= s.metric_settled_tolerance and est.fit_rms <= s.metric_max_fit
                 and est.sigma <= s.metric_max_sigma_ratio * est.scale)  # fmt: skip
        self._settled = self._settled + 1 if close else 0
        if self._settled == 1:
            self._settled_from_ns = t_ns
        if self._settled and (self._sure(est) or (t_ns - self._settled_from_ns) * 1e-9 >= s.metric_settled_s):
            self._metric = True
            self._p_out = None  # the output's path starts here
            log.info("%s: metric at %.2f s: %d windows over %.1f s within %.0f %% of the map's scale, fit at most "
                     "%.2f (last %.3f +- %.3f, fit %.2f)", self.name, t_ns * 1e-9, self._settled,
                     (t_ns - self._settled_from_ns) * 1e-9, 100 * s.metric_settled_tolerance, s.metric_max_fit,
                     est.scale, est.sigma, est.fit_rms)  # fmt: skip

    def _sure(self, est) -> bool:
        """Whether one window's scale is sure enough to flag the output metric without waiting for others."""
        s = self.settings
        return est.sigma <= s.metric_sure_sigma_ratio * est.scale and est.fit_rms <= s.metric_sure_fit

    def _unsettle(self, est, t_ns: int) -> None:
        """Stop flagging the output metric: vision's path and the IMU's no longer agree (a window fits badly).

        The output goes back to the map's poses in a new epoch (its frame changes) until ``_settle`` flags it
        again. room2 flagged at 3 s, then turned fast for 12 s: its windows' fit rose to 0.6-1.2 and its map's
        scale moved by up to 30 % a window; kept metric through it, its SE3 ATE was 22.9 cm, unflagged 7.3.
        """
        log.info("%s: not metric from %.2f s: the scale window fits at %.2f (limit %.2f)", self.name, t_ns * 1e-9,
                 est.fit_rms, self.settings.metric_drop_fit)  # fmt: skip
        self.map_epoch += 1  # the output leaves the integrated path for the map's poses
        self._metric = False
        self._settled = 0
        self._p_out = None
        self._pending_m = np.zeros(3)

    def _correct_scale(self, factor: float, T_map_cam: np.ndarray) -> None:
        """Rescale the map by ``factor`` and let the output's path since the last correction take it too.

        The output is the sum of the frames' steps, so a map rescaled about its origin leaves the output
        where the old scale put it: the path travelled since the last correction was too long or too
        short by ``factor``, and that difference (``output_rescale`` of it) joins the corrections the
        output takes gradually (``_pending_m``, at ``snap_rate_m_s``). Through H.264 at 3.5 Mbit/s the
        map's scale drifts between corrections (room2: windows of 0.67-0.96 in a row after the start).

        The map is rescaled the same way (``rescale_old_keyframes`` False): about the camera centre at the
        last correction, the keyframes made since and the current one; older keyframes stay where the output
        left them. Rescaled about the origin, a keyframe 2 m from it moved by 2 cm per 1 % of correction,
        and reusing it later pulled the output by that: table1's laps around the table were offset from each
        other by 10 cm, each reuse of the first lap's keyframes snapping to where rescaling had moved them.
        """
        if self._metric and self._c_at_rescale is not None:
            drift = self.settings.output_rescale * (factor - 1.0) * (T_map_cam[:3, 3] - self._c_at_rescale)
            self._pending_m = self._pending_m + drift
        about = None if self.settings.rescale_old_keyframes else self._c_at_rescale
        self._rescale_map(factor, about, 0 if about is None else self._rescaled_at_id)
        o = np.zeros(3) if about is None else about
        self._c_at_rescale = o + factor * (T_map_cam[:3, 3] - o)
        self._rescaled_at_id = self._keyframe_ids

    def _rescale_map(self, factor: float, about: np.ndarray | None = None, since_id: int = 0) -> None:
        """Scale the map (keyframes, depths, motion, scale window) by ``factor`` about ``about`` (None: its origin).

        The IMU's scale is fed back into the map: monocular depth propagation drifts in scale from
        keyframe to keyframe (by 2.7x over 17 s on the arc sequence), which a scale applied to the
        output alone would have to chase; rescaled every half second, the map's drift stays small.
        Keyframes made before ``since_id`` (but the current one) keep their pose and depths: the scale they
        were made at was the one corrected then, and only the path since has drifted.
        """
        o = np.zeros(3) if about is None else np.asarray(about, float)
        for kf in self._keyframes:
            if kf.keyframe_id < since_id and kf is not self.keyframe:
                continue
            kf.T_map_cam[:3, 3] = o + factor * (kf.T_map_cam[:3, 3] - o)
            kf.rho[kf.alive] /= factor
            kf.sigma2 /= factor**2
        self._T_cur_kf[:3, 3] *= factor
        self._motion[:3, 3] *= factor
        self._samples = [ScaleSample(x.stamp_ns, x.R_map_cam, o + factor * (x.c_map - o)) for x in self._samples]
        self._path_map *= factor
        self._path_at = {k: v * factor for k, v in self._path_at.items()}
        if self._last_T_map_cam is not None:
            self._last_T_map_cam = self._last_T_map_cam.copy()
            self._last_T_map_cam[:3, 3] = o + factor * (self._last_T_map_cam[:3, 3] - o)

    # ------------------------------------------------------------------ output

    def _output(self, inp: EngineInput, t_ns: int, T_map_cam: np.ndarray, state: str,
                keyframe: bool = False) -> EngineOutput:  # fmt: skip
        metric = self._metric
        if metric:
            l_cam = self.T_cam_body[:3, 3]
            if self._p_out is None or self._last_T_map_cam is None:
                p = T_map_cam[:3, 3] + T_map_cam[:3, :3] @ l_cam
            else:
                last = self._last_T_map_cam
                p = (self._p_out + (T_map_cam[:3, 3] - last[:3, 3])
                     + (T_map_cam[:3, :3] - last[:3, :3]) @ l_cam)  # fmt: skip
            dt_s = 0.0 if self._out_t_ns is None else (t_ns - self._out_t_ns) * 1e-9
            norm = float(np.linalg.norm(self._pending_m))
            if norm > 0.0 and dt_s > 0.0:
                step = self._pending_m * min(1.0, self.settings.snap_rate_m_s * dt_s / norm)
                p = p + step
                self._pending_m = self._pending_m - step
            self._out_t_ns = t_ns
            if state != "LOST":
                self._p_out, self._last_T_map_cam = p, T_map_cam
            T_local_body = np.eye(4)
            T_local_body[:3, :3] = T_map_cam[:3, :3] @ self.T_cam_body[:3, :3]
            T_local_body[:3, 3] = p
        else:
            T_local_body = T_map_cam @ self.T_cam_body
            self._last_T_map_cam = T_map_cam
        res = self._last_alignment
        health = EngineHealth(
            tracked_features=res.visible if res else 0,
            inliers=res.inliers if res else 0,
            residual_px=res.residual_grey if res else 0.0,
            keyframes=self._keyframes_in_map,
        )
        kf_out = self._keyframe_output(inp, T_local_body @ self.T_body_cam) if keyframe and metric else None
        return EngineOutput(True, T_local_body, state, map_epoch=self.map_epoch, metric=metric, health=health,
                            keyframe=kf_out)  # fmt: skip

    def _keyframe_output(self, inp: EngineInput, T_local_cam: np.ndarray) -> EngineKeyframe:
        """ORB keypoints and descriptors of the keyframe's image; landmarks from its converged points."""
        s = self.settings
        kf = self.keyframe
        keypoints, descriptors = self._orb.detectAndCompute(inp.gray, None)
        if descriptors is None or not keypoints:
            keypoints, descriptors = [], np.empty((0, 32), np.uint8)
        px = undistort_pixels(self.camera, np.array([kp.pt for kp in keypoints], np.float32))
        # landmark: the nearest point of known depth (sigma under 20 %) within 2 depth-level pixels of the keypoint
        fx, fy, cx, cy = level_intrinsics(self.K, s.depth_level)
        conv = np.flatnonzero(kf.converged(0.2))
        landmark_ids = np.full(len(px), -1, np.int64)
        if conv.size and len(px):
            scale_d = 0.5**s.depth_level
            ku, kv = (px[:, 0] + 0.5) * scale_d - 0.5, (px[:, 1] + 0.5) * scale_d - 0.5
            du = ku[:, None] - kf.u[conv][None, :]
            dv = kv[:, None] - kf.v[conv][None, :]
            dist = du**2 + dv**2
            nearest = np.argmin(dist, axis=1)
            close = dist[np.arange(len(px)), nearest] < 2.0**2
            landmark_ids[close] = kf.point_ids[conv[nearest[close]]]
            used = np.unique(conv[nearest[close]])
        else:
            used = np.empty(0, np.int64)
        P_cam = kf.x_n[used] / kf.rho[used, None]
        positions = P_cam @ T_local_cam[:3, :3].T + T_local_cam[:3, 3]
        return EngineKeyframe(
            keyframe_id=kf.keyframe_id,
            T_local_cam=T_local_cam,
            keypoints_px=px.astype(np.float32).reshape(-1, 2),
            octaves=np.array([kp.octave for kp in keypoints], np.int64),
            angles_deg=np.array([kp.angle for kp in keypoints], np.float32),
            descriptors=np.asarray(descriptors, np.uint8).reshape(-1, 32),
            landmark_ids=landmark_ids,
            landmark_ids_unique=kf.point_ids[used],
            landmarks_local_m=positions.reshape(-1, 3),
        )


def _exposure(levels: list[np.ndarray], kf: Keyframe) -> tuple[float, float]:
    """The brightness (a, b) to start from: the log ratio of the coarsest levels' means, no offset."""
    return float(np.log(max(levels[-1].mean(), 1.0) / max(kf.levels[-1].mean(), 1.0))), 0.0

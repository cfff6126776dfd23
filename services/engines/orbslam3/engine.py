"""The live ORB-SLAM3 engine (pyorbslam3), monocular or monocular-inertial, one frame at a time.

What pyorbslam3 0.1.1 gives per frame: ``TrackResult`` (state, ``pose_wc`` = T_orb_cam in
ORB-SLAM3's world, valid in OK and RECENTLY_LOST, ``num_tracked_points``), ``tracked_keypoints()``
(every undistorted keypoint of the frame, ~``n_features`` rows) and ``tracked_map_points()`` (world
positions of the frame's inlier map points, null entries dropped: the two arrays do NOT correspond
row by row: they are associated here by projecting the points with the pose, median 0.7 px), and
``map_changed()`` (loop closure, merge or global BA since the last call), ``imu_initialized()``
(``time_from_imu_init() > 0``, for the current map; that time counts from the map's first keyframe,
not from the initialisation). It gives no descriptors, keyframe events, map-point ids, scale or
gravity: this wrapper derives what the contract needs, as follows.

Continuity (``OutputFrame``): the published pose is ``T_local_body = T_out_orb @ T_orb_body`` (with
``T_orb_body = T_orb_cam @ inv(T_body_cam)``: before the map is metric the metric lever arm of
``T_body_cam`` is applied to a pose of arbitrary scale, so the "body" is the camera moved by it) with
one rigid ``T_out_orb`` per epoch. ORB-SLAM3's live pose jumps when its map changes under it: the IMU
initialisation (gravity + metric scale), the inertial refinements (VIBA 1 and 2 about 5 s and 15 s
later, scale refinements up to ~75 s), loop closures and a new map after a loss. On every such
discontinuity (``map_changed``, the metric flag turning on, a new ORB-SLAM3 map, or a step of more
than ``jump_depth_fraction`` of the scene depth, plus half the predicted step, away from a
constant-velocity prediction: a silent rescale; turns only count beyond ``jump_deg``, as handheld
angular accelerations give a few degrees of prediction error and ORB-SLAM3's map changes move
rather than turn the pose) ``T_out_orb`` is re-anchored so this frame's output equals the
constant-velocity prediction of the previous outputs (after two re-anchorings in a row the velocity
restarts from the next two frames), and ``map_epoch`` grows by one
(each epoch's local frame differs from the previous one by the known re-anchoring transform). Once
metric, the re-anchoring rotation is restricted to a yaw, so the local frame keeps ORB-SLAM3's
gravity (z up) and its metres. A relocalisation in the same ORB-SLAM3 map is not re-anchored: it may
jump back onto the map, in the same epoch, as the contract's RELOCALIZED allows.

* ``metric``: inertial mode, ``metric_after_s`` (frame stamps) after ``imu_initialized()`` turned on
  in the current map (measured: the flag turns on a few frames before the tracker's pose moves to the
  gravity-aligned metric map, so claiming it at once would re-anchor on a pose of the old map); never
  in monocular mode.
* States: NOT_INITIALIZED -> INITIALIZING; OK -> TRACKING, or RELOCALIZED on the first OK frame after
  a loss in the same map; RECENTLY_LOST -> LOST (its pose, an IMU prediction, is given only in
  inertial mode once metric; ORB-SLAM3's monocular RECENTLY_LOST pose is stale); LOST -> LOST.
* Health: ``tracked_features`` = ORB-SLAM3's tracked map points (after its outlier rejection);
  ``inliers`` / ``residual_px``: those of them that reproject within ``inlier_px`` of a keypoint of
  the frame, and their mean distance to it (measured here); ``keyframes``: this wrapper's keyframes in
  ORB-SLAM3's current map (ORB-SLAM3's own count is not exposed).
* Keyframes (``KeyframeMaker``): chosen here when tracking and fewer than ``keyframe_overlap`` of the
  map points tracked now were tracked at the last keyframe, or ``keyframe_period_s`` passed (never
  within ``min_interval_s`` of the last one). cv2's ORB re-detects the raw frame (same pyramid as
  ORB-SLAM3; the binding gives keypoint positions only, and cv2's ``compute`` at given keypoints
  takes their octave and angle as given), so keypoints, octaves, angles and descriptors are
  consistent; the keypoints are undistorted (the bus convention), and each tracked map point is
  projected with the frame pose through the ideal pinhole camera and attached to the nearest
  keypoint within ``attach_px`` x its scale (one landmark per keypoint, nearest first). About 10 ms
  per keyframe on an idle core, ~2 keyframes a second.
* Epoch links: a re-anchoring between two metric epochs (a map change or a jump, not a new map after a
  loss) puts this frame's output on the old epoch's prediction, so the old frame and the new one differ
  by ``T_previous_current = predicted @ inv(output)`` (near the identity; a yaw-only anchor leaves the
  roll and pitch ORB-SLAM3's new map gives): the engine publishes it, and the new epoch inherits the
  old one's place in the space.
  Landmark ids: a map point keeps its id while it stays within ``same_point_depth_fraction`` of its
  depth from where it was at the previous keyframes (ORB-SLAM3's local BA moves points a little); the
  registry is cleared at every epoch, so ids never span a re-anchoring.
* One system per process (``offline.claim_system``), and a crash inside ORB-SLAM3 (a segfault, its
  ``exit(-1)`` on bad settings) ends the process: the orchestrator restarts the engine.
"""

from __future__ import annotations

import logging
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import CameraCalibration
from arcoord.common.errors import EngineError
from arcoord.common.geometry import invert_transform
from arcoord.engines import keyframes as keyframe_features
from arcoord.engines.base import Engine, EngineHealth, EngineInput, EngineKeyframe, EngineOutput, EpochLink
from arcoord.engines.orbslam3.offline import check_vocabulary_file, claim_system
from arcoord.engines.orbslam3.settings import OrbExtractorSettings, write_settings

log = logging.getLogger(__name__)

# pyorbslam3 TrackingState names -> what ORB-SLAM3 is doing
_INITIALIZING = ("SYSTEM_NOT_READY", "NO_IMAGES_YET", "NOT_INITIALIZED")
_TRACKING = ("OK", "OK_KLT")
_RECENTLY_LOST = "RECENTLY_LOST"

# Extractor settings per mode, measured on the rendered walk, room1 and table1 (paced offline runs):
# monocular 1000 features lost table1 (92 % completion) and 1000 x 6 levels room1 (90 %), each ~20 %
# faster than 1500 x 8 (98-100 % on all three); mono-inertial below 2000 reset its map before the IMU
# initialised (metric after 8-10 s instead of 3-4 s).
MONO_ORB = OrbExtractorSettings(n_features=1500)
MONO_INERTIAL_ORB = OrbExtractorSettings(n_features=2000)


def imu_rows(imu, shift_ns: int) -> np.ndarray:
    """(N, 7) rows [t_s, gx, gy, gz, ax, ay, az] with stamps moved to the camera clock."""
    stamps_s = (np.asarray(imu.stamps_ns, np.int64) - shift_ns) * 1e-9
    return np.column_stack([stamps_s, imu.gyro_rad_s, imu.accel_m_s2]).reshape(-1, 7)


def rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis x angle, rad) of one rotation matrix (cv2: ~50x faster than scipy per call)."""
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].ravel()


def rotation(rotvec_rad: np.ndarray) -> np.ndarray:
    """Rotation matrix of one rotation vector (rad)."""
    return cv2.Rodrigues(np.asarray(rotvec_rad, np.float64).reshape(3, 1))[0]


def angle_deg(R: np.ndarray) -> float:
    """Angle of one rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def yaw_only(R: np.ndarray) -> np.ndarray:
    """The rotation about z closest to ``R`` (Frobenius norm)."""
    yaw = np.arctan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ContinuitySettings:
    """When a per-frame pose change counts as a jump (a discontinuity to absorb into a new epoch).

    A step is a jump when it lands farther than ``jump_depth_fraction`` x the median scene depth
    plus ``jump_step_fraction`` x the predicted step from the constant-velocity prediction, or turns
    more than ``jump_deg`` plus ``jump_step_fraction`` x the predicted turn away from it. Depths keep
    the test free of the (arbitrary, before metric) map scale. Poses more than ``max_predict_s`` apart
    predict no motion.
    """

    jump_depth_fraction: float = 0.012
    jump_step_fraction: float = 0.5
    jump_deg: float = 10.0
    max_predict_s: float = 0.25


class OutputFrame:
    """The continuous published pose: ``T_out_orb`` per epoch, re-anchored on discontinuities."""

    def __init__(self, settings: ContinuitySettings = ContinuitySettings()):
        self.settings = settings
        self.T_out_orb = np.eye(4)
        self.epoch = 0
        self.started = False  # a pose was published (the first one defines epoch 0's frame)
        self._history: list[tuple[int, np.ndarray]] = []  # last two (stamp_ns, T_out_body)
        self._reanchored = False  # reanchor() ran for the pose about to be published
        self._streak = 0  # consecutive frames re-anchored
        self._predicted: np.ndarray | None = None  # the prediction the last re-anchoring put its pose on
        self.link: np.ndarray | None = None  # T_previous_current of the last re-anchoring, once its pose is out

    def predict(self, stamp_ns: int) -> np.ndarray | None:
        """T_out_body at ``stamp_ns`` by constant velocity from the last two outputs (None before any)."""
        if not self._history:
            return None
        t1, T1 = self._history[-1]
        if len(self._history) < 2 or (stamp_ns - t1) * 1e-9 > self.settings.max_predict_s:
            return T1.copy()
        t0, T0 = self._history[-2]
        ratio = (stamp_ns - t1) / max(t1 - t0, 1)
        T = np.eye(4)
        T[:3, :3] = T1[:3, :3] @ rotation(ratio * rotvec(T0[:3, :3].T @ T1[:3, :3]))
        T[:3, 3] = T1[:3, 3] + ratio * (T1[:3, 3] - T0[:3, 3])
        return T

    def jump(self, T_orb_body: np.ndarray, stamp_ns: int, depth: float) -> tuple[float, float] | None:
        """(translation, rotation deg) off the prediction if this pose is a jump, else None."""
        predicted = self.predict(stamp_ns)
        if predicted is None or len(self._history) < 2 or not np.isfinite(depth):
            return None
        T = self.T_out_orb @ T_orb_body
        t1, T1 = self._history[-1]
        step_m = np.linalg.norm(predicted[:3, 3] - T1[:3, 3])
        turn_deg = angle_deg(T1[:3, :3].T @ predicted[:3, :3])
        off_m = float(np.linalg.norm(T[:3, 3] - predicted[:3, 3]))
        off_deg = angle_deg(predicted[:3, :3].T @ T[:3, :3])
        s = self.settings
        if off_m > s.jump_depth_fraction * depth + s.jump_step_fraction * step_m or (
            off_deg > s.jump_deg + s.jump_step_fraction * turn_deg
        ):
            return off_m, off_deg
        return None

    def reanchor(self, T_orb_body: np.ndarray, stamp_ns: int, gravity_aligned: bool) -> None:
        """New epoch whose ``T_out_orb`` puts this pose on the prediction (yaw only if ``gravity_aligned``)."""
        predicted = self.predict(stamp_ns)
        self._predicted = predicted if self.started else None
        if predicted is None:  # nothing to continue from: the ORB-SLAM3 world is the local frame
            self.T_out_orb = np.eye(4)
        else:
            T = predicted @ invert_transform(T_orb_body)
            if gravity_aligned:
                R = yaw_only(T[:3, :3])
                T[:3, 3] = predicted[:3, 3] - R @ T_orb_body[:3, 3]
                T[:3, :3] = R
            # The remembered outputs move with the frame (a yaw-only anchor turns it), so the velocity holds.
            D = T @ T_orb_body @ invert_transform(predicted)
            self._history = [(t, D @ H) for t, H in self._history]
            self.T_out_orb = T
        # The next frame is still tested against the velocity from before (a one-frame glitch of ORB-SLAM3's
        # pose then is re-anchored back), but a second re-anchoring in a row drops that velocity: carried on,
        # it made every later frame "jump" off a motion that had stopped (seen on room1).
        self._streak += 1
        self._reanchored = True
        if self._streak >= 2:
            self._history = []
        if self.started:
            self.epoch += 1

    def publish(self, T_orb_body: np.ndarray, stamp_ns: int) -> np.ndarray:
        """T_local_body of this pose in the current epoch (and remember it for the prediction)."""
        T = self.T_out_orb @ T_orb_body
        self.link = None
        if self._reanchored and self._predicted is not None:
            self.link = self._predicted @ invert_transform(T)  # where the old frame put this pose, in the new one
        self._predicted = None
        self._history = [*self._history[-1:], (stamp_ns, T)]
        self.started = True
        if not self._reanchored:
            self._streak = 0
        self._reanchored = False
        return T


class LandmarkIds:
    """Stable ids for ORB-SLAM3's id-less map points: nearest previous position within a depth fraction."""

    def __init__(self, same_point_depth_fraction: float = 0.01, forget_after_keyframes: int = 20):
        self.fraction = same_point_depth_fraction
        self.forget_after = forget_after_keyframes
        self._next_id = 0
        self.clear()

    def clear(self) -> None:
        self._ids = np.zeros(0, np.int64)
        self._positions = np.zeros((0, 3))
        self._seen = np.zeros(0, np.int64)  # keyframe count when last seen
        self._count = 0

    def assign(self, positions_orb: np.ndarray, depths: np.ndarray) -> np.ndarray:
        """Ids of these map points (ORB-SLAM3 world), new ones for points not seen before; remembers them."""
        n = len(positions_orb)
        ids = np.full(n, -1, np.int64)
        if len(self._ids) and n:
            radius = self.fraction * np.maximum(depths, 1e-9)
            dist, index = cKDTree(self._positions).query(positions_orb, distance_upper_bound=float(radius.max()))
            hit = np.flatnonzero(np.isfinite(dist) & (dist <= radius))
            order = hit[np.argsort(dist[hit])]
            taken = set()
            for i in order:  # each remembered point goes to its nearest claimant only
                j = int(index[i])
                if j not in taken:
                    taken.add(j)
                    ids[i] = self._ids[j]
        new = ids < 0
        ids[new] = np.arange(self._next_id, self._next_id + int(new.sum()))
        self._next_id += int(new.sum())
        self._count += 1
        keep = ~np.isin(self._ids, ids) & (self._seen >= self._count - self.forget_after)
        self._ids = np.concatenate([self._ids[keep], ids])
        self._positions = np.concatenate([self._positions[keep], positions_orb])
        self._seen = np.concatenate([self._seen[keep], np.full(n, self._count)])
        return ids


@dataclass(frozen=True)
class KeyframeSettings:
    """When a tracked frame becomes a keyframe, and how its features are extracted (see the module docstring)."""

    keyframe_overlap: float = 0.5
    keyframe_period_s: float = 1.0
    min_interval_s: float = 0.25
    same_point_depth_fraction: float = 0.02
    attach_px: float = 2.5
    n_features: int = 1000


class KeyframeMaker:
    """Picks keyframes and builds them: cv2 ORB features, landmarks attached by projection."""

    def __init__(
        self, camera: CameraCalibration, orb: OrbExtractorSettings, settings: KeyframeSettings = KeyframeSettings()
    ):
        self.camera = camera
        self.K = np.asarray(camera.K, float)
        self.settings = settings
        self.scale_factor = float(orb.scale_factor)
        self._orb = cv2.ORB_create(settings.n_features, orb.scale_factor, orb.n_levels, 31, 0, 2,
                                   cv2.ORB_HARRIS_SCORE, 31, orb.ini_fast_threshold)  # fmt: skip
        self.ids = LandmarkIds(settings.same_point_depth_fraction)
        self._next_keyframe_id = 0
        self._last_stamp_ns: int | None = None
        self._last_points: cKDTree | None = None
        self.extract_s: list[float] = []  # wall time of each keyframe built

    def new_epoch(self) -> None:
        self.ids.clear()
        self._last_stamp_ns, self._last_points = None, None

    def wanted(self, stamp_ns: int, points_orb: np.ndarray, depths: np.ndarray) -> bool:
        """Whether this tracked frame should be a keyframe."""
        if len(points_orb) == 0:
            return False
        if self._last_points is None:
            return True
        since_s = (stamp_ns - self._last_stamp_ns) * 1e-9
        if since_s < self.settings.min_interval_s:
            return False
        if since_s >= self.settings.keyframe_period_s:
            return True
        dist, _ = self._last_points.query(points_orb)
        overlap = float(np.mean(dist <= self.settings.same_point_depth_fraction * depths))
        return overlap < self.settings.keyframe_overlap

    def make(self, gray: np.ndarray, stamp_ns: int, T_orb_cam: np.ndarray, T_out_orb: np.ndarray,
             points_orb: np.ndarray, depths: np.ndarray) -> EngineKeyframe:  # fmt: skip
        """The keyframe of this frame; ``points_orb`` are its tracked map points in ORB-SLAM3's world."""
        started = time.perf_counter()
        features = keyframe_features.detect(self._orb, gray, self.camera)
        ids = self.ids.assign(points_orb, depths)
        landmark_ids = keyframe_features.attach(features.keypoints_px, features.octaves, self.scale_factor, self.K,
                                                T_orb_cam, ids, points_orb, self.settings.attach_px)  # fmt: skip
        used = np.isin(ids, landmark_ids)
        points_out = points_orb[used] @ T_out_orb[:3, :3].T + T_out_orb[:3, 3]
        keyframe = EngineKeyframe(
            keyframe_id=self._next_keyframe_id,
            T_local_cam=T_out_orb @ T_orb_cam,
            keypoints_px=features.keypoints_px,
            octaves=features.octaves,
            angles_deg=features.angles_deg,
            descriptors=features.descriptors,
            landmark_ids=landmark_ids,
            landmark_ids_unique=ids[used],
            landmarks_local_m=points_out,
            scale_factor=self.scale_factor,
        )
        self._next_keyframe_id += 1
        self._last_stamp_ns, self._last_points = stamp_ns, cKDTree(points_orb)
        self.extract_s.append(time.perf_counter() - started)
        return keyframe


class OrbSlam3Engine(Engine):
    """ORB-SLAM3 behind the engine contract: continuous body poses, epochs, health and keyframes."""

    def __init__(
        self,
        name: str,
        calibration: DeviceCalibration,
        vocabulary_path: str | Path | None,
        inertial: bool,
        orb: OrbExtractorSettings | None = None,
        metric_after_s: float = 0.5,
        continuity: ContinuitySettings = ContinuitySettings(),
        keyframes: KeyframeSettings = KeyframeSettings(),
        inlier_px: float = 3.0,
        system=None,
        link_sigma_m: float = 0.005,
        link_sigma_deg: float = 0.2,
    ):
        """``system``: an already built ``pyorbslam3.Slam``-like object to drive instead (tests).
        ``link_sigma_*``: the uncertainty its epoch links are published with (a frame's prediction error)."""
        if orb is None:
            orb = MONO_INERTIAL_ORB if inertial else MONO_ORB
        self.name = name
        self.inertial = inertial
        self.metric_after_s = metric_after_s
        self.inlier_px = inlier_px
        self.link_sigma_m, self.link_sigma_deg = link_sigma_m, link_sigma_deg
        camera = calibration.camera
        self._size = (int(camera.width), int(camera.height))
        self._K = np.asarray(camera.K, float)
        self._T_cam_body = invert_transform(np.asarray(camera.T_body_cam, float))
        self._shift_ns = int(round(calibration.imu.timeshift_cam_imu_s * 1e9))
        self.load_time_s = 0.0
        self._slam = system if system is not None else self._build(calibration, vocabulary_path, orb)
        self._output = OutputFrame(continuity)
        self._keyframes = KeyframeMaker(camera, orb, keyframes)
        self._last_stamp_ns: int | None = None
        self._metric = False
        self._imu_ready_ns: int | None = None  # first frame stamp with the current map's IMU initialised
        self._new_map = True  # ORB-SLAM3 is (re)starting a map: its next pose is in a new world
        self._map_changed = False  # map_changed() said so since the last valid pose
        self._lost = False  # the last frame's state was LOST
        self._keyframes_in_map = 0  # this wrapper's keyframes in ORB-SLAM3's current map
        self._closed = False

    def _build(self, calibration: DeviceCalibration, vocabulary_path, orb: OrbExtractorSettings):
        """The ORB-SLAM3 system: settings file, vocabulary, threads (``load_time_s`` measures it)."""
        try:
            import pyorbslam3
        except ImportError:
            raise EngineError(f"engine {self.name}: pyorbslam3 (the ORB-SLAM3 bindings) is not installed") from None
        if vocabulary_path is None:
            raise EngineError(f"engine {self.name}: ORB-SLAM3 needs a vocabulary (ARCOORD_VOCABULARY)")
        vocabulary_path = Path(vocabulary_path)
        try:
            check_vocabulary_file(vocabulary_path)
        except Exception as exc:
            raise EngineError(f"engine {self.name}: {exc}") from None
        sensor = pyorbslam3.Sensor.IMU_MONOCULAR if self.inertial else pyorbslam3.Sensor.MONOCULAR
        imu = calibration.imu if self.inertial else None
        with tempfile.TemporaryDirectory(prefix="arcoord-orbslam3-") as tmp:
            try:
                settings = write_settings(Path(tmp) / "settings.yaml", calibration.camera, imu, orb)
            except Exception as exc:
                raise EngineError(f"engine {self.name}: {exc}") from None
            claim_system()
            started = time.perf_counter()
            slam = pyorbslam3.Slam(str(vocabulary_path), str(settings), sensor)
        self.load_time_s = time.perf_counter() - started
        log.info("ORB-SLAM3 %s ready in %.2f s (vocabulary %s)", self.name, self.load_time_s, vocabulary_path)
        return slam

    @property
    def map_epoch(self) -> int:
        """The epoch of the last output."""
        return self._output.epoch

    @property
    def keyframe_extract_s(self) -> list[float]:
        """Wall time of building each keyframe so far (ORB extraction, ids, projection)."""
        return self._keyframes.extract_s

    def _check(self, inp: EngineInput) -> None:
        """``EngineError`` for a frame ORB-SLAM3 must not get (wrong size or type, not newer, engine closed)."""
        if self._closed:
            raise EngineError(f"engine {self.name} is closed")
        height, width = inp.gray.shape[:2]
        if (width, height) != self._size or inp.gray.dtype != np.uint8 or inp.gray.ndim != 2:
            raise EngineError(
                f"engine {self.name}: frame {inp.frame_seq} is {inp.gray.dtype} {width}x{height}, "
                f"calibration says uint8 {self._size[0]}x{self._size[1]}"
            )
        if self._last_stamp_ns is not None and inp.stamp_ns <= self._last_stamp_ns:
            raise EngineError(f"engine {self.name}: frame {inp.frame_seq} is not newer than the last one")

    def track(self, inp: EngineInput) -> EngineOutput:
        self._check(inp)
        self._last_stamp_ns = inp.stamp_ns
        imu = imu_rows(inp.imu, self._shift_ns) if self.inertial else None
        result = self._slam.track_monocular(inp.gray, inp.stamp_ns * 1e-9, imu=imu)
        orb_state = result.state.name
        self._map_changed = self._slam.map_changed() or self._map_changed  # kept until a pose takes it
        imu_ready = self.inertial and self._slam.imu_initialized()
        if not imu_ready:
            self._imu_ready_ns = None
        elif self._imu_ready_ns is None:
            self._imu_ready_ns = inp.stamp_ns
        metric = imu_ready and (inp.stamp_ns - self._imu_ready_ns) * 1e-9 >= self.metric_after_s
        if orb_state in _INITIALIZING or orb_state == "LOST":
            self._new_map = True
            self._keyframes_in_map = 0
        if orb_state in _INITIALIZING:
            self._metric = False
            return self._output_of(False, None, "INITIALIZING", result)
        tracking = orb_state in _TRACKING
        valid = bool(result.pose_valid) and result.pose_wc is not None
        if orb_state == _RECENTLY_LOST:
            valid = valid and self.inertial and metric  # an IMU prediction; monocular poses there are stale
        if not valid:
            self._lost = self._lost or not tracking
            self._metric = metric
            return self._output_of(False, None, "LOST" if not tracking else "TRACKING", result)

        T_orb_cam = np.asarray(result.pose_wc, np.float64)
        T_orb_body = T_orb_cam @ self._T_cam_body
        points_orb = np.asarray(self._slam.tracked_map_points(), np.float64).reshape(-1, 3)
        depths = (points_orb - T_orb_cam[:3, 3]) @ T_orb_cam[:3, 2]
        depth = float(np.median(depths)) if len(depths) else np.nan
        reason = None
        linkable = False  # the new epoch can say where it sits in the old one (see the module docstring)
        if self._new_map:
            reason = "a new ORB-SLAM3 map"
        elif self._map_changed:
            reason, linkable = "ORB-SLAM3's map changed (loop closure, merge or global BA)", True
        elif metric and not self._metric:
            reason = "the IMU initialised (gravity and metric scale)"
        elif self._metric and not metric:
            reason = "ORB-SLAM3 lost its inertial map"
        elif not (self._lost and tracking):  # a relocalisation may jump onto the same map
            off = self._output.jump(T_orb_body, inp.stamp_ns, depth)
            if off is not None:
                reason = f"a jump of {off[0]:.3f} (map units) and {off[1]:.1f} deg off the prediction"
                linkable = True
        linkable = linkable and metric and self._metric
        previous_epoch = self._output.epoch
        if reason is not None:
            self._output.reanchor(T_orb_body, inp.stamp_ns, gravity_aligned=metric)
            self._keyframes.new_epoch()
            log.info("engine %s: map epoch %d from frame %d: %s", self.name, self._output.epoch, inp.frame_seq, reason)
        state = "TRACKING" if tracking else "LOST"
        if tracking and self._lost and not self._new_map:
            state = "RELOCALIZED"
        self._new_map = self._map_changed = False
        self._lost = not tracking
        self._metric = metric
        T_local_body = self._output.publish(T_orb_body, inp.stamp_ns)
        link = None
        if reason is not None and linkable and self._output.link is not None:
            link = EpochLink(previous_epoch, self._output.link, self.link_sigma_m, self.link_sigma_deg)
        keyframe = None
        if tracking and self._keyframes.wanted(inp.stamp_ns, points_orb, depths):
            keyframe = self._keyframes.make(inp.gray, inp.stamp_ns, T_orb_cam, self._output.T_out_orb,
                                            points_orb, depths)  # fmt: skip
            self._keyframes_in_map += 1
        return self._output_of(True, T_local_body, state, result, T_orb_cam, points_orb, keyframe, link)

    def _output_of(self, valid, T_local_body, state, result, T_orb_cam=None, points_orb=None, keyframe=None,
                   link=None):  # fmt: skip
        """The contract's output of this frame (metric only with a valid pose; gravity-aligned once metric)."""
        metric = bool(valid and self._metric)
        return EngineOutput(
            pose_valid=valid,
            T_local_body=T_local_body,
            state=state,
            map_epoch=self._output.epoch,
            metric=metric,
            health=self._health(result, T_orb_cam, points_orb),
            keyframe=keyframe,
            gravity_aligned=metric and self.inertial,
            epoch_link=link,
        )

    def _health(self, result, T_orb_cam, points_orb) -> EngineHealth:
        """Tracked map points, and the inliers and residual measured by reprojecting them (see the module docstring)."""
        tracked = int(result.num_tracked_points)
        inliers, residual_px = 0, 0.0
        if T_orb_cam is not None and points_orb is not None and len(points_orb):
            keypoints = np.asarray(self._slam.tracked_keypoints(), np.float64).reshape(-1, 2)
            if len(keypoints):
                uv = keyframe_features.project(self._K, invert_transform(T_orb_cam), points_orb)
                dist, _ = cKDTree(keypoints).query(uv, distance_upper_bound=self.inlier_px)
                near = dist[np.isfinite(dist)]
                inliers, residual_px = int(near.size), float(near.mean()) if near.size else 0.0
        return EngineHealth(tracked_features=tracked, inliers=inliers, residual_px=residual_px,
                            keyframes=self._keyframes_in_map)  # fmt: skip

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._slam.shutdown()

"""The live ORB-SLAM3 engine's own logic (continuity, epochs, states, metric, keyframes) on a scripted ORB-SLAM3.

``ScriptedSlam`` stands in for ``pyorbslam3.Slam``: it reports the true camera poses and map points of a
smooth motion in a "world" the test changes at will (a silent rescale, gravity alignment, a new map),
as ORB-SLAM3 does to its live pose.
"""

from __future__ import annotations

import logging
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration, ImuSamples
from arcoord.common.geometry import invert_transform, make_transform, so3_exp
from arcoord.engines.base import EngineInput
from arcoord.engines.orbslam3.engine import (
    ContinuitySettings,
    KeyframeMaker,
    LandmarkIds,
    OrbSlam3Engine,
    OutputFrame,
    angle_deg,
    yaw_only,
)
from arcoord.engines.orbslam3.settings import OrbExtractorSettings

log = logging.getLogger(__name__)

RATE_HZ = 30.0
T_BODY_CAM = make_transform(so3_exp(np.array([0.0, 0.0, np.pi / 2])), [0.02, -0.05, 0.01])
CAMERA = CameraCalibration(640, 480, 450.0, 450.0, 319.5, 239.5, rate_hz=RATE_HZ, T_body_cam=T_BODY_CAM)
CALIBRATION = DeviceCalibration(CAMERA, ImuCalibration())
T0_NS = 1_000_000_000_000


def body_pose(t_s: float) -> np.ndarray:
    """True T_world_body of a handheld-like motion: ~0.5 m/s, turning, with z up."""
    p = np.array([1.2 * np.sin(0.4 * t_s), 0.8 * np.sin(0.55 * t_s), 1.4 + 0.1 * np.sin(1.1 * t_s)])
    R = so3_exp(np.array([0.1 * np.sin(0.9 * t_s), 0.08 * np.sin(0.7 * t_s), 0.5 * t_s]))
    return make_transform(R, p)


def similarity(scale: float, R: np.ndarray, t) -> np.ndarray:
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = scale * R, t
    return S


def apply_sim(S: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A pose expressed in a world changed by the similarity ``S`` (rotation kept orthonormal)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = S[:3, :3] @ T[:3, :3] / s
    out[:3, 3] = S[:3, :3] @ T[:3, 3] + S[:3, 3]
    return out


class ScriptedSlam:
    """A ``pyorbslam3.Slam`` stand-in: ``script(i)`` -> (state, world similarity S or None, flags) per frame."""

    def __init__(self, script, rng=None):
        self.script = script
        self.i = -1
        self.points_world = (rng or np.random.default_rng(0)).uniform([-5, -5, 1.8], [5, 5, 4.5], (20000, 3))
        self._flags = {}
        self._map_points = np.zeros((0, 3))
        self._keypoints = np.zeros((0, 2))

    def track_monocular(self, gray, t_s, imu=None):
        self.i += 1
        state, S, self._flags = self.script(self.i)
        T_world_cam = body_pose((t_s * 1e9 - T0_NS) * 1e-9) @ CAMERA.T_body_cam
        valid = S is not None and state in ("OK", "RECENTLY_LOST")
        self._map_points, self._keypoints = np.zeros((0, 3)), np.zeros((0, 2))
        if valid:
            T_cam_world = invert_transform(T_world_cam)
            p = self.points_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
            uv = p[:, :2] / p[:, 2:3] * 450.0 + [319.5, 239.5]
            seen = (p[:, 2] > 0.3) & np.all((uv > 0) & (uv < [640, 480]), axis=1)
            pts = self.points_world[seen][:300]
            self._map_points = pts @ S[:3, :3].T + S[:3, 3]
            self._keypoints = np.vstack([uv[seen][:300], np.random.default_rng(self.i).uniform(0, 480, (500, 2))])
        return SimpleNamespace(state=SimpleNamespace(name=state), pose_valid=valid,
                               pose_wc=apply_sim(S, T_world_cam) if valid else None,
                               num_tracked_points=len(self._map_points))  # fmt: skip

    def map_changed(self):
        return bool(self._flags.get("map_changed", False))

    def imu_initialized(self):
        return bool(self._flags.get("imu", False))

    def tracked_map_points(self):
        return self._map_points.astype(np.float32)

    def tracked_keypoints(self):
        return self._keypoints.astype(np.float32)

    def shutdown(self):
        pass


def run(script, n: int, inertial: bool = False, **kwargs):
    """Outputs of ``n`` frames of the scripted ORB-SLAM3 through the engine, and the true body poses."""
    engine = OrbSlam3Engine("test", CALIBRATION, None, inertial=inertial, system=ScriptedSlam(script), **kwargs)
    gray = np.zeros((480, 640), np.uint8)
    no_imu = ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    outs, truth = [], []
    for i in range(n):
        stamp = T0_NS + int(round(i * 1e9 / RATE_HZ))
        outs.append(engine.track(EngineInput(stamp, gray, no_imu, frame_seq=i)))
        truth.append(body_pose(i / RATE_HZ))
    return outs, truth


def step_errors(outs, truth, scale: float = 1.0) -> np.ndarray:
    """|output step - true step x scale| of the camera over consecutive valid frames, seen from the camera.

    A step seen from the camera (R_a^T (p_b - p_a)) does not depend on the world it is written in, so
    this compares outputs of any epoch with the truth: what is left is the jumps a user sees. (The
    camera, not the body: in a map of arbitrary scale the body is the camera moved by the metric
    ``T_body_cam``, whose lever arm does not scale.)
    """
    errors = []
    T_bc = CAMERA.T_body_cam
    for a, b, ta, tb in zip(outs[:-1], outs[1:], truth[:-1], truth[1:]):
        if a.pose_valid and b.pose_valid:
            Ta, Tb, ta, tb = a.T_local_body @ T_bc, b.T_local_body @ T_bc, ta @ T_bc, tb @ T_bc
            out_step = Ta[:3, :3].T @ (Tb[:3, 3] - Ta[:3, 3])
            true_step = ta[:3, :3].T @ (tb[:3, 3] - ta[:3, 3])
            errors.append(np.linalg.norm(out_step - scale * true_step))
    return np.array(errors)


def test_a_silent_rescale_is_absorbed_into_a_new_epoch_and_the_output_stays_continuous():
    S0 = similarity(0.3, so3_exp(np.array([0.3, -0.2, 1.0])), [0.5, 0.1, -0.2])
    S1 = similarity(1.15, np.eye(3), [0.0, 0.0, 0.0]) @ S0  # the map rescaled about its origin, unannounced

    def script(i):
        return ("NOT_INITIALIZED", None, {}) if i < 10 else ("OK", S0 if i < 60 else S1, {})

    outs, truth = run(script, 120)
    assert all(o.state == "INITIALIZING" and not o.pose_valid and o.T_local_body is None for o in outs[:10])
    assert all(o.state == "TRACKING" and o.pose_valid and not o.metric for o in outs[10:])
    epochs = [o.map_epoch for o in outs[10:]]
    assert epochs[0] == 0 and epochs[-1] == 1 and epochs.index(1) == 50  # exactly one new epoch, at the rescale
    # In the first epoch's units (0.3), every step matches the true one up to the constant-velocity residual;
    # after the rescale the steps are 1.15 times longer (the new map's scale), still without a jump.
    true_step = 0.3 * np.median([np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(truth[:-1], truth[1:])])
    assert step_errors(outs[10:60], truth[10:60], 0.3).max() < 0.05 * true_step
    assert step_errors(outs[59:61], truth[59:61], 0.3).max() < 0.2 * true_step
    assert step_errors(outs[61:], truth[61:], 0.3 * 1.15).max() < 0.05 * true_step


def test_the_imu_initialisation_makes_the_output_metric_and_gravity_aligned_without_a_jump():
    R_visual = so3_exp(np.array([1.2, 0.4, -0.3]))  # the first keyframe's camera: gravity unknown
    S_visual = similarity(0.4, R_visual, [0.2, 0.3, 0.1]) @ invert_transform(body_pose(0.3) @ CAMERA.T_body_cam)
    S_metric = similarity(1.0, so3_exp(np.array([0.0, 0.0, 0.7])), [1.0, -2.0, 0.0])  # gravity-aligned, metres

    def script(i):
        if i < 9:
            return "NOT_INITIALIZED", None, {}
        if i < 45:
            return "OK", S_visual, {"imu": i >= 43}  # the flag turns on before the pose moves (as measured)
        return "OK", S_metric, {"imu": True}

    outs, truth = run(script, 150, inertial=True, metric_after_s=0.5)
    valid = outs[9:]
    metric = [o.metric for o in valid]
    first_metric = metric.index(True) + 9
    assert not any(metric[: first_metric - 9]) and all(metric[first_metric - 9 :])
    assert first_metric == 43 + 15  # 0.5 s of frames after the flag
    assert outs[first_metric].map_epoch > outs[first_metric - 1].map_epoch > 0
    # Metric and gravity-aligned: the local frame differs from the true world by a yaw and a shift only.
    D = [o.T_local_body @ invert_transform(t) for o, t in zip(outs[first_metric:], truth[first_metric:])]
    for d in D:
        assert abs(d[2, 2] - 1.0) < 1e-6 and np.allclose(d, D[0], atol=1e-6)
    # Continuous throughout (visual scale 0.4 before the switch to metres, 1.0 after).
    true_step = np.median([np.linalg.norm(b[:3, 3] - a[:3, 3]) for a, b in zip(truth[:-1], truth[1:])])
    assert step_errors(outs[9:45], truth[9:45], 0.4).max() < 0.05 * 0.4 * true_step
    assert step_errors(outs[46:first_metric], truth[46:first_metric], 1.0).max() < 0.05 * true_step
    assert step_errors(outs[first_metric:], truth[first_metric:], 1.0).max() < 0.05 * true_step
    # Where the frame turns to gravity the body position continues (only its orientation is re-expressed).
    predicted = 2 * outs[first_metric - 1].T_local_body[:3, 3] - outs[first_metric - 2].T_local_body[:3, 3]
    assert np.linalg.norm(outs[first_metric].T_local_body[:3, 3] - predicted) < 0.05 * true_step
    assert np.linalg.norm(outs[45].T_local_body[:3, 3] - outs[44].T_local_body[:3, 3]) < 2 * 0.4 * true_step


def test_a_relocalisation_in_the_same_map_keeps_the_epoch_and_a_new_map_starts_one():
    S = similarity(0.5, so3_exp(np.array([0.2, 0.1, 0.3])), [0.0, 0.0, 0.0])
    S_new = similarity(0.8, so3_exp(np.array([-0.5, 0.4, 0.0])), [3.0, 0.0, 1.0])

    def script(i):
        if i < 5:
            return "NOT_INITIALIZED", None, {}
        if 30 <= i < 36:  # monocular RECENTLY_LOST: ORB-SLAM3's pose there is stale
            return "RECENTLY_LOST", S, {}
        if 60 <= i < 70:
            return ("LOST", None, {}) if i < 62 else ("NOT_INITIALIZED", None, {})
        return "OK", S if i < 60 else S_new, {}

    outs, truth = run(script, 110)
    states = [o.state for o in outs]
    assert all(s == "LOST" and not o.pose_valid for s, o in zip(states[30:36], outs[30:36]))
    assert states[36] == "RELOCALIZED" and states[37] == "TRACKING"
    assert outs[36].map_epoch == outs[29].map_epoch == 0  # same map: same frame, same epoch
    # Same frame: the relocalised pose agrees with the truth through the pre-loss relation.
    T_bc = CAMERA.T_body_cam

    def orb_body(i):  # what ORB-SLAM3's pose gives as the body pose in its world S
        return apply_sim(S, truth[i] @ T_bc) @ invert_transform(T_bc)

    D = outs[29].T_local_body @ invert_transform(orb_body(29))
    np.testing.assert_allclose(D @ orb_body(36), outs[36].T_local_body, atol=1e-9)
    assert all(s == "LOST" for s in states[60:62]) and all(s == "INITIALIZING" for s in states[62:70])
    assert states[70] == "TRACKING" and outs[70].map_epoch == 1  # a new map: a new epoch, not RELOCALIZED
    # The new map starts where the output last was (no velocity carried over the 0.3 s gap).
    assert np.linalg.norm(outs[70].T_local_body[:3, 3] - outs[59].T_local_body[:3, 3]) < 1e-9
    assert all(o.health.keyframes == 0 for o in outs[60:70]) and outs[70].health.keyframes == 1


def test_no_jump_is_seen_in_fast_smooth_motion_and_health_is_measured():
    S = similarity(1.0, np.eye(3), [0.0, 0.0, 0.0])
    outs, _ = run(lambda i: ("OK", S, {}), 200)
    assert {o.map_epoch for o in outs} == {0}
    h = outs[-1].health
    assert h.tracked_features == 300 and h.inliers == 300 and h.residual_px < 1e-3  # exact projections


def test_output_frame_prediction_and_the_yaw_only_anchor():
    frame = OutputFrame(ContinuitySettings())
    for i in range(3):
        frame.publish(body_pose(i / RATE_HZ), T0_NS + int(i * 1e9 / RATE_HZ))
    assert frame.jump(body_pose(3 / RATE_HZ), T0_NS + int(3e9 / RATE_HZ), depth=2.0) is None
    jumped = body_pose(3 / RATE_HZ).copy()
    jumped[:3, 3] += [0.05, 0.0, 0.0]  # 5 cm at 2 m depth: above 1.2 % of it plus half a 1.7 cm step
    assert frame.jump(jumped, T0_NS + int(3e9 / RATE_HZ), depth=2.0) is not None
    predicted = frame.predict(T0_NS + int(3e9 / RATE_HZ))
    assert np.linalg.norm(predicted[:3, 3] - body_pose(3 / RATE_HZ)[:3, 3]) < 2e-3
    frame.reanchor(jumped, T0_NS + int(3e9 / RATE_HZ), gravity_aligned=True)
    assert frame.epoch == 1 and np.allclose(frame.T_out_orb[:3, :3], yaw_only(frame.T_out_orb[:3, :3]))
    out = frame.publish(jumped, T0_NS + int(3e9 / RATE_HZ))
    assert np.linalg.norm(out[:3, 3] - predicted[:3, 3]) < 1e-9 and angle_deg(out[:3, :3].T @ predicted[:3, :3]) < 1


def test_landmark_ids_follow_points_that_move_a_little():
    rng = np.random.default_rng(1)
    ids = LandmarkIds(same_point_depth_fraction=0.01)
    points = rng.uniform(-2, 2, (200, 3))
    depths = np.full(200, 2.0)
    first = ids.assign(points, depths)
    assert len(set(first.tolist())) == 200
    moved = points[:150] + rng.normal(0, 0.003, (150, 3))  # local BA: mm
    fresh = rng.uniform(-2, 2, (50, 3)) + 10.0
    second = ids.assign(np.vstack([moved, fresh]), np.full(200, 2.0))
    assert np.array_equal(second[:150], first[:150])
    assert not set(second[150:].tolist()) & set(first.tolist())
    ids.clear()
    assert not set(ids.assign(points, depths).tolist()) & set(first.tolist())


def test_a_keyframe_has_orb_features_and_the_tracked_map_points_on_them(planar_texture_sequence):
    from arcoord.common.datasets.euroc import read_euroc

    seq = read_euroc(planar_texture_sequence)
    gray = seq.image(0)
    K = seq.camera.K
    maker = KeyframeMaker(seq.camera, OrbExtractorSettings(n_features=1500))
    keypoints = cv2.ORB_create(1000).detect(gray)
    px = np.array([k.pt for k in keypoints])[::3]  # map points behind a third of the corners, at 2 m
    points_cam = np.column_stack([(px - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(px))]) * 2.0
    T_orb_cam = make_transform(so3_exp(np.array([0.1, 0.2, 0.0])), [0.3, 0.0, 0.1])
    points_orb = points_cam @ T_orb_cam[:3, :3].T + T_orb_cam[:3, 3]
    T_out_orb = make_transform(so3_exp(np.array([0.0, 0.0, 1.0])), [1.0, 2.0, 0.0])
    assert maker.wanted(T0_NS, points_orb, np.full(len(px), 2.0))
    started = time.perf_counter()
    kf = maker.make(gray, T0_NS, T_orb_cam, T_out_orb, points_orb, np.full(len(px), 2.0))
    log.info("keyframe of %d keypoints, %d landmarks: %.1f ms", len(kf.keypoints_px),
             len(kf.landmark_ids_unique), 1e3 * (time.perf_counter() - started))  # fmt: skip
    assert kf.descriptors.shape == (len(kf.keypoints_px), 32) and kf.descriptors.dtype == np.uint8
    attached = kf.landmark_ids >= 0
    assert attached.sum() >= 0.8 * len(px) and len(set(kf.landmark_ids[attached].tolist())) == attached.sum()
    assert set(kf.landmark_ids[attached].tolist()) == set(kf.landmark_ids_unique.tolist())
    np.testing.assert_allclose(kf.T_local_cam, T_out_orb @ T_orb_cam)
    # Each landmark sits, in the local frame, on the ray of the keypoint that observes it.
    position = dict(zip(kf.landmark_ids_unique.tolist(), kf.landmarks_local_m))
    T_cam_local = invert_transform(kf.T_local_cam)
    for xy, octave, lid in zip(kf.keypoints_px[attached], kf.octaves[attached], kf.landmark_ids[attached]):
        p = T_cam_local[:3, :3] @ position[int(lid)] + T_cam_local[:3, 3]
        uv = K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2]
        assert np.linalg.norm(uv - xy) <= 2.5 * 1.2**octave + 1e-6
    # The same view right after: the map points are the last keyframe's, no keyframe is wanted.
    assert not maker.wanted(T0_NS + 300_000_000, points_orb, np.full(len(px), 2.0))
    assert not maker.wanted(T0_NS + 300_000_000, points_orb[: len(px) // 3], np.full(len(px) // 3, 2.0))
    assert maker.wanted(T0_NS + 300_000_000, points_orb[: len(px) // 3] + 1.0, np.full(len(px) // 3, 2.0))


@pytest.mark.parametrize("bad", [np.zeros((480, 641), np.uint8), np.zeros((480, 640), np.float32)])
def test_frames_of_the_wrong_size_or_type_are_refused(bad):
    from arcoord.common.errors import EngineError

    engine = OrbSlam3Engine("test", CALIBRATION, None, inertial=False, system=ScriptedSlam(lambda i: ("OK", None, {})))
    no_imu = ImuSamples(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(EngineError):
        engine.track(EngineInput(T0_NS, bad, no_imu))


def test_after_a_reanchoring_the_old_velocity_is_not_carried_on():
    """A jump absorbed while turning, then the device stops: the stop must not look like jumps every frame."""
    frame = OutputFrame(ContinuitySettings())

    def turning(i):  # 6 deg and 10 cm per frame
        return make_transform(so3_exp(np.array([0.0, 0.0, np.radians(6.0) * i])), [0.1 * i, 0.0, 0.0])

    stamp = [T0_NS + int(i * 1e9 / RATE_HZ) for i in range(40)]
    for i in range(10):
        frame.publish(turning(i), stamp[i])
    moved = turning(10) @ make_transform(np.eye(3), [0.3, 0.0, 0.0])
    assert frame.jump(moved, stamp[10], depth=2.0) is not None
    frame.reanchor(moved, stamp[10], gravity_aligned=False)
    frame.publish(moved, stamp[10])
    jumps = []
    for i in range(11, 40):  # stopped where the jump left it
        if frame.jump(moved, stamp[i], depth=2.0) is not None:
            jumps.append(i)
            frame.reanchor(moved, stamp[i], gravity_aligned=False)
        frame.publish(moved, stamp[i])
    assert jumps == [11]  # the stop is one more jump off the old velocity, then that velocity is dropped
    assert frame.epoch == 2


def test_a_one_frame_glitch_is_re_anchored_back():
    frame = OutputFrame(ContinuitySettings())
    stamp = [T0_NS + int(i * 1e9 / RATE_HZ) for i in range(30)]
    outs = []
    for i in range(30):
        T = body_pose(i / RATE_HZ)
        if i == 15:  # ORB-SLAM3's pose off by 20 cm for one frame
            T = T @ make_transform(np.eye(3), [0.2, 0.0, 0.0])
        if frame.jump(T, stamp[i], depth=2.0) is not None:
            frame.reanchor(T, stamp[i], gravity_aligned=False)
        outs.append(frame.publish(T, stamp[i]))
    assert frame.epoch == 2
    errors = [np.linalg.norm(o[:3, 3] - body_pose(i / RATE_HZ)[:3, 3]) for i, o in enumerate(outs)]
    assert max(errors) < 2e-3  # the glitch never reached the output


def test_a_metric_map_change_links_the_new_epoch_to_the_old_one():
    """ORB-SLAM3 changes its gravity-aligned metric map under the pose (a loop closure's correction): the new epoch
    says where it sits in the old one, so the old frame's view of the body carries on through the link."""
    S_metric = similarity(1.0, so3_exp(np.array([0.0, 0.0, 0.7])), [1.0, -2.0, 0.0])
    # the corrected map: turned by 3 degrees of yaw and shifted by 4 cm, as a loop closure moves it
    S_corrected = similarity(1.0, so3_exp(np.array([0.0, 0.0, np.radians(3.0)])), [0.04, 0.0, 0.0]) @ S_metric

    def script(i):
        if i < 5:
            return "NOT_INITIALIZED", None, {}
        if i < 70:
            return "OK", S_metric, {"imu": True}
        return "OK", S_corrected, {"imu": True, "map_changed": i == 70}

    outs, truth = run(script, 110, inertial=True, metric_after_s=0.5)
    metric_from = next(i for i, o in enumerate(outs) if o.metric)
    assert outs[metric_from].epoch_link is None  # from a map of arbitrary scale: nothing to link
    assert all(o.gravity_aligned == o.metric for o in outs)
    old, new = outs[69].map_epoch, outs[70].map_epoch
    assert new == old + 1
    linked = [i for i, o in enumerate(outs) if o.epoch_link is not None]
    assert linked == [70]
    link = outs[70].epoch_link
    assert link.previous_epoch == old and link.sigma_m > 0 and link.sigma_deg > 0
    # The old epoch's local frame against the truth (metric, gravity-aligned: a rigid transform).
    T_old_world = outs[69].T_local_body @ invert_transform(truth[69])
    for i in range(70, 110):
        through_link = link.T_previous_current @ outs[i].T_local_body
        expected = T_old_world @ truth[i]
        assert np.linalg.norm(through_link[:3, 3] - expected[:3, 3]) < 5e-3
        assert angle_deg(through_link[:3, :3].T @ expected[:3, :3]) < 0.5


def test_keyframe_keypoints_are_undistorted_and_landmarks_sit_on_them(planar_texture_sequence):
    """With a distorted lens the published keypoints are the ideal pinhole camera's (the bus convention), and a
    map point attaches to the keypoint its pinhole projection lands on."""
    from dataclasses import replace

    from arcoord.common.calibration import undistort_pixels
    from arcoord.common.datasets.euroc import read_euroc

    seq = read_euroc(planar_texture_sequence)
    camera = replace(seq.camera, distortion_coefficients=(-0.28, 0.07, 2e-4, 2e-5))  # EuRoC's cam0, about
    gray = seq.image(0)
    K = camera.K
    maker = KeyframeMaker(camera, OrbExtractorSettings(n_features=1500))
    raw = np.array([k.pt for k in cv2.ORB_create(1000).detect(gray)])[::3]
    undistorted = undistort_pixels(camera, raw).astype(float)
    assert np.percentile(np.linalg.norm(undistorted - raw, axis=1), 90) > 3.0  # the lens matters here
    points_cam = np.column_stack([(undistorted - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(raw))]) * 2.0
    kf = maker.make(gray, T0_NS, np.eye(4), np.eye(4), points_cam, np.full(len(raw), 2.0))
    detected = np.array([k.pt for k in maker._orb.detect(gray, None)], np.float32)
    assert len(kf.keypoints_px) == len(detected)
    np.testing.assert_allclose(np.sort(kf.keypoints_px, axis=0), np.sort(undistort_pixels(camera, detected), axis=0),
                               atol=1e-3)  # fmt: skip
    attached = kf.landmark_ids >= 0
    assert attached.sum() >= 0.8 * len(raw)
    position = dict(zip(kf.landmark_ids_unique.tolist(), kf.landmarks_local_m))
    for xy, octave, lid in zip(kf.keypoints_px[attached], kf.octaves[attached], kf.landmark_ids[attached]):
        p = position[int(lid)]
        uv = K[:2, :2] @ (p[:2] / p[2]) + K[:2, 2]
        assert np.linalg.norm(uv - xy) <= 2.5 * 1.2**octave + 1e-6
    assert kf.scale_factor == pytest.approx(1.2)

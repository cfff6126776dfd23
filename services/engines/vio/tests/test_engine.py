"""The whole vio engine on a rendered 8 s walk (blur, noise, IMU noise): metric accuracy, continuity, recovery.

Measured on this render (seed 0): first pose 0.93 s, completion 0.99, SE3 ATE 0.6 cm, Sim3 scale 1.000,
largest jump 0.5 cm, median keyframe residual 0.5 px (with the IMU held constant between samples, as
before the trapezoid preintegration: 3.7 cm and scale 0.974). The bounds leave room for run-to-run
timing only (the engine is deterministic); a wrong frame, sign or time base fails them by far.
"""

from __future__ import annotations

import numpy as np

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.metrics import completion, evaluate
from arcoord.engines.base import EngineInput
from arcoord.engines.registry import build_engine
from arcoord.engines.vio.engine import VioEngine


def test_the_walk_is_tracked_metric_from_the_start(walk_run):
    sequence, run = walk_run
    gt = sequence.groundtruth.trajectory
    first = run.time_to_first_pose_s()
    assert first is not None and first < 2.0
    assert run.time_to_metric_s() == first
    i0 = int(np.argmax(run.valid))
    assert {o.state for o in run.outputs[:i0]} == {"INITIALIZING"}
    assert run.valid[i0:].all() and {o.map_epoch for o in run.outputs[i0:]} == {0}
    gt_after = gt.select(gt.stamps_ns >= run.stamps_ns[i0])
    assert completion(gt_after, run.trajectory).coverage >= 0.95
    se3 = evaluate(gt, run.trajectory, align="se3")
    assert se3["ate"]["translation_m"]["rmse"] < 0.025
    assert se3["largest_jump"]["translation_m"] < 0.03
    sim3 = evaluate(gt, run.trajectory, align="sim3")
    assert abs(sim3["alignment"]["scale"] - 1.0) < 0.015


def test_health_and_keyframes_are_filled(walk_run):
    sequence, run = walk_run
    tracking = [o for o in run.outputs if o.state == "TRACKING"]
    assert np.median([o.health.tracked_features for o in tracking]) > 80
    assert all(o.health.inliers <= o.health.tracked_features for o in tracking)
    keyframes = [o for o in run.outputs if o.keyframe is not None]
    assert 0.15 < len(keyframes) / len(tracking) < 0.5  # every 2-4 frames
    assert 0.1 < np.median([o.health.residual_px for o in keyframes]) < 1.5
    assert np.median([o.health.keyframes for o in keyframes]) >= 10
    ids = [o.keyframe.keyframe_id for o in keyframes]
    assert ids == sorted(set(ids))
    T_body_cam = sequence.camera.T_body_cam
    for o in keyframes[5:]:
        kf = o.keyframe
        assert kf.descriptors.dtype == np.uint8 and kf.descriptors.shape[1] == 32 and len(kf.descriptors) > 50
        assert np.allclose(kf.T_local_cam, o.T_local_body @ T_body_cam)
        seen = kf.landmark_ids[kf.landmark_ids >= 0]
        assert len(seen) > 20 and set(seen.tolist()) == set(kf.landmark_ids_unique.tolist())
        # landmarks project onto their keypoints in that keyframe
        K = sequence.camera.K
        T_cam_local = np.linalg.inv(kf.T_local_cam)
        position = dict(zip(kf.landmark_ids_unique.tolist(), kf.landmarks_local_m))
        p = np.array([T_cam_local[:3, :3] @ position[i] + T_cam_local[:3, 3] for i in seen.tolist()])
        assert np.all(p[:, 2] > 0)
        uv = (p @ K.T)[:, :2] / p[:, 2:3]
        assert np.median(np.linalg.norm(uv - kf.keypoints_px[kf.landmark_ids >= 0], axis=1)) < 2.0


def test_a_blackout_falls_back_on_the_imu_then_starts_a_new_map(rendered_walk):
    """2 s of black frames: LOST with IMU poses, the map dropped, then a new epoch TRACKING soon after the images.

    The walk is then at a near-constant 0.8 m/s, where a moving start cannot observe the scale: the new map
    starts from the old map's state carried over the blackout by the IMU (measured: tracking again on the
    first frame back, the new epoch's Sim3 scale 1.02, SE3 ATE 1.6 cm).
    """
    from arcoord.common.datasets.euroc import read_euroc

    sequence = read_euroc(rendered_walk)
    engine = build_engine("vio", DeviceCalibration.of_sequence(sequence))
    assert isinstance(engine, VioEngine)
    stamps = sequence.frame_stamps_ns
    dark = range(90, 150)
    outputs = []
    previous = int(stamps[0]) - int(np.median(np.diff(stamps)))
    for i in range(len(stamps)):
        gray = np.zeros_like(sequence.image(0)) if i in dark else sequence.image(i)
        imu = sequence.imu_between(previous, int(stamps[i]))
        outputs.append(engine.track(EngineInput(int(stamps[i]), gray, imu, i)))
        previous = int(stamps[i])
    assert outputs[89].state == "TRACKING" and outputs[89].map_epoch == 0
    lost = [o for o in outputs[91:100]]
    assert all(o.state == "LOST" and o.pose_valid and o.map_epoch == 0 for o in lost)
    assert any(o.state == "INITIALIZING" and o.map_epoch == 1 for o in outputs[100:150])
    assert all(o.map_epoch == 1 for o in outputs[150:])
    assert all(o.metric for o in outputs[150:] if o.pose_valid)
    back = [i for i in range(150, len(outputs)) if outputs[i].state == "TRACKING"]
    assert back and back[0] < 150 + 60  # within 2 s of the images returning
    assert all(o.pose_valid for o in outputs[back[0] :])
    # the new epoch is metric: its scale against the truth
    from arcoord.common.geometry import quat_wxyz_from_rotation
    from arcoord.common.trajectory import Trajectory

    T = np.array([o.T_local_body for o in outputs[back[0] :]])
    new_epoch = Trajectory(stamps[back[0] :], T[:, :3, 3], quat_wxyz_from_rotation(T[:, :3, :3]))
    sim3 = evaluate(sequence.groundtruth.trajectory, new_epoch, align="sim3")
    assert abs(sim3["alignment"]["scale"] - 1.0) < 0.05
    # the IMU-only poses of the blackout stay near the truth for its first 0.3 s
    gt = sequence.groundtruth.trajectory
    T89, T99 = outputs[89].T_local_body, outputs[99].T_local_body
    g89 = gt.interpolate(stamps[[89]]).positions_m[0]
    g99 = gt.interpolate(stamps[[99]]).positions_m[0]
    assert abs(np.linalg.norm(T99[:3, 3] - T89[:3, 3]) - np.linalg.norm(g99 - g89)) < 0.05

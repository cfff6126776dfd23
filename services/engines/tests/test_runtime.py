"""The engine module wrapper on a real Zenoh router: latest-frame-wins, IMU merging, failing engines."""

from __future__ import annotations

import time

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session, realtime_publisher
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration
from arcoord.common.errors import EngineError
from arcoord.common.pb import bus_pb2
from arcoord.common.settings import CalibratedDeviceSettings
from arcoord.common.telemetry import metric_values
from arcoord.decoder.testing import T0_NS, Inbox, frame_message, imu_at
from arcoord.engines.base import EngineOutput
from arcoord.engines.runtime import (
    EPOCHS_PER_GENERATION,
    MAX_MERGED_IMU_SAMPLES,
    EngineModule,
    FrameMerge,
    LatestSlot,
)

SPACE = "lab"


def metric(name: str, device: str, engine: str) -> float:
    return metric_values().get(f'{name}{{device="{device}",engine="{engine}",space="{SPACE}"}}', 0.0)


def run_frames(bus, device, engine, frames, period_s, generation=0, calibration=None, keyframes=None):
    """Publish ``frames`` to an EngineModule running ``engine``; return the poses once they stop coming.

    With a list ``keyframes``, the Keyframe messages the module published are appended to it.
    """
    settings = CalibratedDeviceSettings(space=SPACE, device=device, bus=bus, generation=generation,
                                        calibration="" if calibration is None else calibration.to_json())  # fmt: skip
    with open_session(bus) as decoder, open_session(bus) as node, open_session(bus) as sink:
        poses = Inbox(sink, keys.engine_pose(SPACE, device, engine.name), bus_pb2.EnginePose)
        kf_inbox = Inbox(sink, keys.keyframe(SPACE, device, engine.name), bus_pb2.Keyframe)
        module = EngineModule(node, settings, engine)
        publisher = realtime_publisher(decoder, keys.frame(SPACE, device))
        time.sleep(0.5)
        for frame in frames:
            publisher.put(frame.SerializeToString())
            time.sleep(period_s)
        got = poses.quiet(quiet_s=0.6)
        if keyframes is not None:
            keyframes.extend(kf_inbox.quiet(quiet_s=0.1))
        module.close()
    return got


def test_keyframes_go_to_the_global_map_with_intrinsics_and_no_pixels(
    bus_client, device_id, recording_engine, frames_with_imu
):
    T_body_cam = np.eye(4)
    T_body_cam[:3, 3] = (0.03, 0.0, -0.01)
    calibration = DeviceCalibration(CameraCalibration(64, 48, 50.0, 51.0, 32.0, 24.0, T_body_cam=T_body_cam),
                                    ImuCalibration())  # fmt: skip
    engine = recording_engine("mapper", keyframes_on=(2, 5))
    frames, _ = frames_with_imu(SPACE, device_id, 8)
    published: list[bus_pb2.Keyframe] = []
    poses = run_frames(bus_client, device_id, engine, frames, 0.03, calibration=calibration, keyframes=published)
    assert len(poses) == 8
    assert [k.keyframe_id for k in published] == [2, 5]
    kf = published[1]
    assert kf.engine == "mapper" and kf.map_epoch == 1 and kf.metric and kf.header.frame_seq == 5
    assert (kf.fx_px, kf.fy_px, kf.cx_px, kf.cy_px) == (50.0, 51.0, 32.0, 24.0)
    assert kf.T_body_cam.position_m.x == pytest.approx(0.03) and kf.T_local_cam.position_m.x == pytest.approx(0.05)
    assert kf.descriptor_bytes == 32 and len(kf.descriptors) == 6 * 32 and kf.descriptors[32 * 3] == 3
    assert [k.landmark_id for k in kf.keypoints] == [100, -1, 102, -1, 104, -1]
    assert [m.id for m in kf.landmarks] == [100, 102, 104] and kf.landmarks[2].position_local_m.x == pytest.approx(1.04)
    assert kf.keypoints[4].x_px == 40.0 and kf.keypoints[4].octave == 1
    assert kf.gravity_aligned and kf.keypoint_scale_factor == pytest.approx(1.2)
    assert not any(f.name in ("gray8", "pixels", "image") for f in kf.DESCRIPTOR.fields)
    assert metric("arcoord_engine_keyframes_published_total", device_id, "mapper") == 2


def test_every_pose_of_a_linked_epoch_carries_its_link_to_the_previous_one(
    bus_client, device_id, recording_engine, frames_with_imu
):
    engine = recording_engine("linker", link_on=4)
    frames, _ = frames_with_imu(SPACE, device_id, 8)
    poses = run_frames(bus_client, device_id, engine, frames, 0.03, generation=2)
    poses = sorted(poses, key=lambda p: p.header.frame_seq)
    base = 2 * EPOCHS_PER_GENERATION
    assert [p.map_epoch for p in poses] == [base + 1] * 4 + [base + 2] * 4
    assert all(p.gravity_aligned for p in poses)
    assert not any(p.HasField("epoch_link") for p in poses[:4])
    for pose in poses[4:]:  # every pose of the new epoch: a late listener learns the link from any of them
        link = pose.epoch_link
        assert link.previous_epoch == base + 1 and link.sigma_m == pytest.approx(0.004)
        assert link.T_previous_current.position_m.x == pytest.approx(0.05) and link.T_previous_current.qw == 1.0


def test_a_slow_engine_gets_the_latest_frame_and_every_imu_sample(
    bus_client, device_id, recording_engine, frames_with_imu
):
    engine = recording_engine("slowpoke", delay_s=0.08)
    frames, imu_stamps = frames_with_imu(SPACE, device_id, 30)
    poses = run_frames(bus_client, device_id, engine, frames, period_s=0.01)

    tracked = [inp.frame_seq for inp in engine.inputs]
    assert 3 <= len(tracked) < 20 and tracked == sorted(tracked)
    assert tracked[0] == 0 and tracked[-1] == 29  # the newest frame is never the one dropped
    dropped = metric("arcoord_engine_frames_dropped_total", device_id, "slowpoke")
    assert dropped == 30 - len(tracked) == poses[-1].frames_dropped
    # the dropped frames' samples reached the engine with the next frame it tracked: none lost, none twice
    seen = np.concatenate([inp.imu.stamps_ns for inp in engine.inputs])
    np.testing.assert_array_equal(seen, imu_stamps)
    for inp in engine.inputs:
        assert np.all(inp.imu.stamps_ns <= inp.stamp_ns)
        assert inp.gray.shape == (48, 64)
    # one pose per tracked frame, with the frame's header and the engine's hops after the decoder's
    assert [p.header.frame_seq for p in poses] == tracked
    pose = poses[-1]
    assert pose.engine == "slowpoke" and pose.pose_valid and pose.state == bus_pb2.TRACKING_STATE_TRACKING
    assert pose.map_epoch == 1 and pose.metric and pose.health.tracked_features == 129
    assert pose.health.inliers == 90 and pose.health.residual_px == pytest.approx(0.7) and pose.health.keyframes == 3
    assert pose.T_local_body.position_m.x == pytest.approx(0.29) and pose.T_local_body.qw == pytest.approx(1.0)
    assert 70 < pose.processing_ms < 500
    assert pose.header.capture_stamp_ns == frames[29].header.capture_stamp_ns
    events = [(h.service, h.event) for h in pose.header.trace]
    assert events == [("gateway", "published")] + [("engine:slowpoke", e) for e in
                                                   ("received", "started", "tracked", "published")]  # fmt: skip
    stamps = [h.stamp_ns for h in pose.header.trace[1:]]
    assert stamps == sorted(stamps)


def test_an_engine_that_raises_loses_that_frame_only(bus_client, device_id, recording_engine, frames_with_imu):
    failures = {3: EngineError("no features"), 4: RuntimeError("segfault-ish"), 7: ValueError("bad matrix")}
    engine = recording_engine("flaky", fail_on=failures)
    frames, _ = frames_with_imu(SPACE, device_id, 10)
    poses = run_frames(bus_client, device_id, engine, frames, period_s=0.03)

    assert [p.header.frame_seq for p in poses] == list(range(10))
    for p in poses:
        failed = p.header.frame_seq in failures
        assert p.pose_valid is not failed
        assert p.state == (bus_pb2.TRACKING_STATE_LOST if failed else bus_pb2.TRACKING_STATE_TRACKING)
        assert p.map_epoch == 1  # a failed frame keeps the last epoch the engine gave
    assert metric("arcoord_engine_errors_total", device_id, "flaky") == 3
    assert metric("arcoord_engine_poses_valid_total", device_id, "flaky") == 7
    assert engine.closed.is_set()


def test_frames_with_wrong_sizes_are_rejected_not_tracked(bus_client, device_id, recording_engine, frames_with_imu):
    engine = recording_engine("picky")
    frames, _ = frames_with_imu(SPACE, device_id, 3)
    frames[1].gray8 = frames[1].gray8[:-5]
    poses = run_frames(bus_client, device_id, engine, frames, period_s=0.03)
    assert [p.header.frame_seq for p in poses] == [0, 2]
    assert [inp.frame_seq for inp in engine.inputs] == [0, 2]


def test_a_restarted_engine_publishes_new_map_epochs(bus_client, device_id, recording_engine, frames_with_imu):
    """The orchestrator's restart count (ARCOORD_GENERATION) moves the epochs: the new process's maps are new."""
    frames, _ = frames_with_imu(SPACE, device_id, 5)
    first = run_frames(bus_client, device_id, recording_engine("phoenix"), frames, period_s=0.05)
    again = run_frames(bus_client, device_id, recording_engine("phoenix"), frames, period_s=0.05, generation=2)
    assert first and again
    assert {p.map_epoch for p in first} == {1}  # the recording engine's own epoch
    assert {p.map_epoch for p in again} == {2 * EPOCHS_PER_GENERATION + 1}


def imu_flood_frames(space: str, device: str, n: int, samples_per_frame: int) -> tuple[list, np.ndarray]:
    """``n`` frames 10 ms apart, each with ``samples_per_frame`` IMU samples of its own (a device flooding IMU)."""
    frames, stamps = [], []
    gray = np.zeros((48, 64), np.uint8)
    for i in range(n):
        stamp_ns = T0_NS + i * 10_000_000
        own = stamp_ns - 10_000_000 + 1 + np.arange(samples_per_frame, dtype=np.int64)
        frames.append(frame_message(space, device, i, stamp_ns, gray, imu_at(own)))
        stamps.append(own)
    return frames, np.concatenate(stamps)


def test_the_slot_keeps_a_bounded_window_of_the_skipped_frames_imu(device_id):
    frames, stamps = imu_flood_frames(SPACE, device_id, 30, 400)
    merge = FrameMerge()
    slot = LatestSlot(merge)
    for frame in frames:  # the engine takes none: stuck on a frame for long
        slot.put(frame)
    merged = slot.take(0.1)
    assert len(merged.imu) == MAX_MERGED_IMU_SAMPLES  # not 12,000
    np.testing.assert_array_equal([s.stamp_ns for s in merged.imu], stamps[-MAX_MERGED_IMU_SAMPLES:])  # the newest
    assert merge.imu_dropped == len(stamps) - MAX_MERGED_IMU_SAMPLES


def test_a_stuck_engine_gets_the_newest_imu_and_the_drop_is_counted(bus_client, device_id, recording_engine):
    engine = recording_engine("stuck", delay_s=0.4)
    frames, stamps = imu_flood_frames(SPACE, device_id, 30, 400)
    run_frames(bus_client, device_id, engine, frames, period_s=0.01)
    # frames came 10 ms apart while each one took 400 ms: the slot merged their IMU up to the bound
    assert 2 <= len(engine.inputs) <= 3 and engine.inputs[-1].frame_seq == 29
    assert all(len(inp.imu) <= MAX_MERGED_IMU_SAMPLES for inp in engine.inputs)
    np.testing.assert_array_equal(engine.inputs[-1].imu.stamps_ns, stamps[-len(engine.inputs[-1].imu) :])
    seen = np.concatenate([inp.imu.stamps_ns for inp in engine.inputs])
    dropped = metric("arcoord_engine_imu_dropped_total", device_id, "stuck")
    assert dropped > 0 and dropped + len(seen) == len(stamps)  # every sample went to the engine or was counted
    assert np.all(np.diff(seen) > 0)  # the oldest went, never a sample in the middle


def test_latest_slot_merges_what_it_replaces():
    slot = LatestSlot(merge=lambda old, new: old + new)
    assert not slot.put([1])
    assert slot.put([2]) and slot.put([3])
    assert slot.take(0.1) == [1, 2, 3] and slot.dropped == 2
    assert slot.take(0.01) is None
    slot.close()
    assert slot.take(None) is None


def test_engine_output_checks_its_fields():
    with pytest.raises(ValueError, match="state"):
        EngineOutput(False, None, "CONFUSED")
    with pytest.raises(ValueError, match="4x4"):
        EngineOutput(True, None, "TRACKING")
    assert EngineOutput.lost(4).state == "LOST" and EngineOutput.lost(4).map_epoch == 4

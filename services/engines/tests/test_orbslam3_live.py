"""The live ORB-SLAM3 engine in its deployment shape: ``python -m arcoord.engines`` as its own process on a
real Zenoh router, fed by the real decoder with the H.264 of a rendered walk at camera rate."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import stats, wait_healthy
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.geometry import quat_wxyz_from_rotation
from arcoord.common.metrics import evaluate
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix
from arcoord.common.trajectory import Trajectory
from arcoord.decoder.service import DecoderModule
from arcoord.decoder.settings import DecoderSettings
from arcoord.decoder.testing import Inbox, Stream, play_stream
from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder

SPACE, DEVICE, ENGINE = "lab", "walker", "orbslam3-mono"


@pytest.fixture(scope="session")
def walk(render_walk):
    """A rendered 7 s handheld walk (640x480 at 30 Hz, 200 Hz IMU, no motion blur), as a EuRoC folder."""
    return read_euroc(render_walk(7.0, seed=1))


def device_stream(sequence) -> Stream:
    """The walk as the device SDK would send it: H.264 access units at the camera's stamps, its IMU."""
    frames = [sequence.image(i) for i in range(len(sequence))]
    encoder = H264Encoder(EncoderSettings(sequence.camera.width, sequence.camera.height, sequence.camera.rate_hz))
    encoded = [encoder.encode(f) for f in frames]
    encoder.close()
    return Stream(frames, sequence.frame_stamps_ns, [e.access_unit for e in encoded],
                  [e.keyframe for e in encoded], sequence.imu)  # fmt: skip


@pytest.mark.slow
def test_orbslam3_behind_the_engine_module_tracks_a_walk(bus_client, zenoh_router, orb_vocabulary, walk, tmp_path):
    calibration = DeviceCalibration.of_sequence(walk)
    stream = device_stream(walk)
    grpc_port = free_port()
    env = {
        **os.environ, "ARCOORD_SPACE": SPACE, "ARCOORD_DEVICE": DEVICE, "ARCOORD_ENGINE": ENGINE,
        "ARCOORD_CALIBRATION": calibration.to_json(), "ARCOORD_VOCABULARY": str(orb_vocabulary),
        "ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": zenoh_router, "ARCOORD_GRPC_PORT": str(grpc_port),
    }  # fmt: skip
    log_path = tmp_path / "engine.log"
    with open(log_path, "w") as log_file:
        engine = subprocess.Popen([sys.executable, "-m", "arcoord.engines"], env=env, stdout=log_file,
                                  stderr=subprocess.STDOUT)  # fmt: skip
    try:
        address = f"127.0.0.1:{grpc_port}"
        wait_healthy(address, timeout_s=120)
        decoder_settings = DecoderSettings(space=SPACE, device=DEVICE, bus=bus_client,
                                           calibration=calibration.to_json())  # fmt: skip
        with open_session(bus_client) as gateway, open_session(bus_client) as node, open_session(bus_client) as sink:
            poses = Inbox(sink, keys.engine_pose(SPACE, DEVICE, ENGINE), bus_pb2.EnginePose)
            kf_inbox = Inbox(sink, keys.keyframe(SPACE, DEVICE, ENGINE), bus_pb2.Keyframe)
            decoder = DecoderModule(node, decoder_settings)
            time.sleep(0.5)
            play_stream(gateway, SPACE, DEVICE, stream, period_s=1.0 / walk.camera.rate_hz)
            got = poses.quiet(quiet_s=1.5)
            decoder.close()
        reply = stats(address)
        engine.send_signal(signal.SIGTERM)
        assert engine.wait(timeout=60) == 0
    finally:
        if engine.poll() is None:
            engine.kill()
            engine.wait()
    output = log_path.read_text()

    n = len(stream.frames)
    seqs = [p.header.frame_seq for p in got]
    assert seqs == sorted(seqs) and len(got) >= 0.5 * n, output[-2000:]
    assert got[-1].frames_dropped == n - len(got)  # every frame reached the engine or was counted as dropped
    valid = [p for p in got if p.pose_valid]
    assert valid, output[-2000:]
    first = seqs.index(valid[0].header.frame_seq)
    assert len(valid) >= 0.9 * (len(got) - first), "tracking lost after initialisation"
    assert valid[0].header.frame_seq < n // 3, "initialised late"
    tracking = (bus_pb2.TRACKING_STATE_TRACKING, bus_pb2.TRACKING_STATE_RELOCALIZED)
    assert all(p.engine == ENGINE and p.state in tracking for p in valid)
    assert all(p.state == bus_pb2.TRACKING_STATE_INITIALIZING for p in got[:first])
    assert not any(p.metric for p in got)  # monocular: no metric scale
    assert all(p.health.tracked_features > 0 and 0 < p.health.inliers <= p.health.tracked_features
               and 0 < p.health.residual_px < 3.0 for p in valid)  # fmt: skip
    assert np.median([p.processing_ms for p in got]) < 200
    events = {(h.service, h.event) for h in got[-1].header.trace}
    assert {("decoder", "published"), (f"engine:{ENGINE}", "tracked"), (f"engine:{ENGINE}", "published")} <= events

    # Body poses, continuous within an epoch: each epoch is a rigid (arbitrary-scale) copy of the walk.
    gt = walk.groundtruth.trajectory
    for epoch in sorted({p.map_epoch for p in valid}):
        mine = [p for p in valid if p.map_epoch == epoch]
        if len(mine) < 30:
            continue
        T = np.stack([pose_matrix(p.T_local_body) for p in mine])
        estimate = Trajectory(np.array([p.header.capture_stamp_ns for p in mine], np.int64), T[:, :3, 3],
                              quat_wxyz_from_rotation(T[:, :3, :3]))  # fmt: skip
        report = evaluate(gt, estimate, align="sim3")
        assert report["ate"]["translation_m"]["rmse"] < 0.10, (epoch, report["ate"])

    keyframes = kf_inbox.quiet(quiet_s=0.5)
    assert keyframes, "no keyframe published"
    for kf in keyframes:
        ids = [k.landmark_id for k in kf.keypoints if k.landmark_id >= 0]
        assert len(kf.descriptors) == 32 * len(kf.keypoints) and len(set(ids)) == len(ids) > 0
        assert set(ids) <= {lm.id for lm in kf.landmarks}
    assert len({kf.keyframe_id for kf in keyframes}) == len(keyframes)

    labels = f'device="{DEVICE}",engine="{ENGINE}",space="{SPACE}"'
    tracked = reply.values[f"arcoord_engine_frames_tracked_total{{{labels}}}"]
    assert reply.service == f"engine:{ENGINE}" and tracked == len(got)

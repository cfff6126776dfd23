"""``arcoord bench globalmap``'s parts: the recording file, a recorded device replayed lap after lap, and the
quantiles it reads from the global map's Prometheus histograms. (The whole benchmark against a real global map
process runs in ``tests/test_coordination.py``, on the recording of a real run.)"""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.cli.globalmap_bench import SPACE, histogram_quantile, lapped, load_streams
from arcoord.cli.recording import RecordingWriter, read_recording
from arcoord.common import keys
from arcoord.common.errors import ArcoordError
from arcoord.common.pb import bus_pb2


def test_a_recording_gives_back_every_sample_in_order(tmp_path):
    path = tmp_path / "sub" / "run.rec"
    writer = RecordingWriter(path)
    samples = [("a/b", b""), ("arcoord/x/y", bytes(range(256)) * 300), ("é/ü", b"\x00\xff")]
    for key, payload in samples:
        writer.write(key, payload)
    writer.close()
    back = list(read_recording(path))
    assert [(k, p) for _, k, p in back] == samples
    times = [t for t, _, _ in back]
    assert times[0] == 0.0 and times == sorted(times)


def test_a_file_that_is_not_a_recording_is_refused(tmp_path):
    path = tmp_path / "x.rec"
    path.write_bytes(b"PNG\r\n\x1a\n....")
    with pytest.raises(ArcoordError, match="not a recording"):
        list(read_recording(path))


def _recorded_device(tmp_path, frames: int = 6):
    """A recording of one device: an engine pose per frame, a keyframe every third frame."""
    path = tmp_path / "dev.rec"
    writer = RecordingWriter(path)
    for seq in range(frames):
        pose = bus_pb2.EnginePose(engine="vio", map_epoch=0, pose_valid=True)
        pose.header.space, pose.header.device, pose.header.frame_seq = "room", "phone", seq
        pose.header.capture_stamp_ns = 10**12 + seq * 33_000_000
        writer.write(keys.engine_pose("room", "phone", "vio"), pose.SerializeToString())
        if seq % 3 == 0:
            kf = bus_pb2.Keyframe(engine="vio", map_epoch=0, keyframe_id=seq // 3 + 1)
            kf.header.CopyFrom(pose.header)
            writer.write(keys.keyframe("room", "phone", "vio"), kf.SerializeToString())
    writer.close()
    return path


def test_a_replica_walks_the_recorded_path_again_and_again_in_one_map(tmp_path):
    (stream,) = load_streams([_recorded_device(tmp_path)])
    assert [kind for _, kind, _ in stream].count("keyframe") == 2
    replayed = list(lapped(stream, "p07", start_s=0.1, minutes=0.7 / 60))  # 0.6 s: three laps of 0.2 s
    times = [t for t, _, _ in replayed]
    assert times[0] == pytest.approx(0.1) and times == sorted(times) and times[-1] <= 0.7
    poses, keyframes = [], []
    for _, key, payload in replayed:
        _, device, rest = keys.parse_device_key(key)
        assert device == "p07"
        if rest.startswith("keyframe"):
            keyframes.append(bus_pb2.Keyframe.FromString(payload))
        else:
            poses.append(bus_pb2.EnginePose.FromString(payload))
    assert all(p.header.space == SPACE and p.header.device == "p07" for p in poses + keyframes)
    seqs = [p.header.frame_seq for p in poses]
    assert len(seqs) > 6 and seqs == list(range(len(seqs)))  # frame numbers go on from lap to lap
    ids = [k.keyframe_id for k in keyframes]
    assert len(ids) > 2 and len(set(ids)) == len(ids) and ids == sorted(ids)
    stamps = [p.header.capture_stamp_ns for p in poses]
    assert np.all(np.diff(stamps) > 0)


def test_quantiles_come_from_the_cumulative_buckets():
    name = "arcoord_globalmap_retrieval_seconds"
    values = {f'{name}_bucket{{le="0.001",space="s"}}': 10.0, f'{name}_bucket{{le="0.01",space="s"}}': 90.0,
              f'{name}_bucket{{le="0.1",space="s"}}': 100.0, f'{name}_bucket{{le="+Inf",space="s"}}': 100.0,
              f'{name}_count{{space="s"}}': 100.0, f'{name}_sum{{space="s"}}': 0.5}  # fmt: skip
    assert histogram_quantile(values, name, 0.05) == pytest.approx(0.0005)
    assert histogram_quantile(values, name, 0.5) == pytest.approx(0.001 + 0.5 * 0.009)
    assert histogram_quantile(values, name, 0.95) == pytest.approx(0.01 + 0.5 * 0.09)
    assert histogram_quantile({}, name, 0.5) is None

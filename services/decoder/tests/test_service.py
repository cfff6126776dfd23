"""The decoder on a real Zenoh router: the gateway's messages in, frames, metadata and keyframe requests out."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session
from arcoord.common.control import configure, stats, wait_healthy
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.telemetry import hop_stamp, metric_values
from arcoord.decoder.decode import blur_laplacian_var
from arcoord.decoder.service import DecoderModule, main
from arcoord.decoder.settings import DecoderSettings
from arcoord.decoder.testing import Inbox, Stream, bomb_access_unit, play_stream

SPACE = "lab"


def settings_for(bus, device: str, **extra) -> DecoderSettings:
    return DecoderSettings(space=SPACE, device=device, bus=bus, **extra)


def metric(name: str, device: str) -> float:
    return metric_values().get(f'{name}{{device="{device}",space="{SPACE}"}}', 0.0)


def test_frames_come_out_with_pixels_blur_and_a_partition_of_the_imu(bus_client, stream):
    device = "phone-rt"
    with open_session(bus_client) as gateway, open_session(bus_client) as node, open_session(bus_client) as sink:
        frames = Inbox(sink, keys.frame(SPACE, device), bus_pb2.Frame)
        metas = Inbox(sink, keys.frame_meta(SPACE, device), bus_pb2.FrameMeta)
        module = DecoderModule(node, settings_for(bus_client, device, width=640, height=480))
        time.sleep(0.5)  # declarations reach the router
        play_stream(gateway, SPACE, device, stream, period_s=0.012)
        got = metas.wait(len(stream.frames))
        got_frames = frames.wait(len(stream.frames))
        module.close()

    assert [m.header.frame_seq for m in got] == list(range(len(stream.frames)))
    assert len(got_frames) >= len(stream.frames) - 2  # frames may be dropped under congestion, never metadata
    assert frames.shared_memory == len(got_frames) and metas.shared_memory == 0  # pixels through shared memory
    for frame in got_frames:
        seq = frame.header.frame_seq
        gray = np.frombuffer(frame.gray8, np.uint8).reshape(frame.height, frame.width)
        assert (frame.width, frame.height) == (640, 480)
        assert np.abs(gray.astype(int) - stream.frames[seq]).mean() < 3.0
        assert frame.blur_laplacian_var == pytest.approx(blur_laplacian_var(gray))
        assert frame.keyframe == stream.keyframes[seq]
        assert frame.header.capture_stamp_ns == stream.stamps_ns[seq]
        assert [s.stamp_ns for s in frame.imu] == [s.stamp_ns for s in got[seq].imu]
        events = [(h.service, h.event) for h in frame.header.trace]
        assert events == [("gateway", "published"), ("decoder", "received"), ("decoder", "decoded"),
                          ("decoder", "published")]  # fmt: skip
    # IMU: each frame gets (previous capture, this capture]; together every sample once, in order
    stamps = [[s.stamp_ns for s in m.imu] for m in got]
    for seq, slice_ns in enumerate(stamps):
        assert all(t <= stream.stamps_ns[seq] for t in slice_ns)
        assert seq == 0 or all(t > stream.stamps_ns[seq - 1] for t in slice_ns)
    flat = np.concatenate([np.array(s, np.int64) for s in stamps])
    np.testing.assert_array_equal(flat, stream.imu.stamps_ns[stream.imu.stamps_ns <= stream.stamps_ns[-1]])
    sample = got[5].imu[0]
    i = int(np.searchsorted(stream.imu.stamps_ns, sample.stamp_ns))
    assert sample.gyro_rad_s.x == pytest.approx(stream.imu.gyro_rad_s[i, 0])
    assert sample.accel_m_s2.z == pytest.approx(stream.imu.accel_m_s2[i, 2])
    assert "gray8" not in bus_pb2.FrameMeta.DESCRIPTOR.fields_by_name  # metadata has no pixels at all
    assert all(hop_stamp(m.header, "decoder", "published") for m in got)
    assert metric("arcoord_decoder_frames_total", device) == len(stream.frames)
    assert metric("arcoord_decoder_decode_ms_count", device) == len(stream.frames)


def test_a_garbage_access_unit_is_counted_skipped_and_asks_for_a_keyframe(bus_client, stream):
    device = "phone-bad"
    garbage = b"\x00\x00\x00\x01\x41" + bytes(np.random.default_rng(5).integers(0, 256, 4000, np.uint8))
    with open_session(bus_client) as gateway, open_session(bus_client) as node, open_session(bus_client) as sink:
        metas = Inbox(sink, keys.frame_meta(SPACE, device), bus_pb2.FrameMeta)
        requests = Inbox(sink, keys.ALL_KEYFRAME_REQUESTS, bus_pb2.KeyframeRequest)
        module = DecoderModule(node, settings_for(bus_client, device))
        time.sleep(0.5)
        play_stream(gateway, SPACE, device, stream, period_s=0.012, replace={13: garbage})
        got = metas.quiet()
        module.close()

    seqs = [m.header.frame_seq for m in got]
    assert seqs == [*range(13), *range(20, len(stream.frames))]  # 13 corrupt, 14-19 wait for the IDR at 20
    assert metric("arcoord_decoder_corrupt_total", device) == 1
    assert metric("arcoord_decoder_skipped_total", device) == 6
    asked = requests.wait(1)
    assert asked[0].header.device == device and asked[0].header.frame_seq == 13 and "corrupt" in asked[0].reason
    assert metric("arcoord_decoder_keyframe_requests_total", device) == len(asked)
    # the skipped frames' IMU samples went to frame 20: nothing lost
    frame20 = got[seqs.index(20)]
    assert frame20.imu[0].stamp_ns > stream.stamps_ns[12] and frame20.imu[-1].stamp_ns <= stream.stamps_ns[20]
    flat = np.concatenate([np.array([s.stamp_ns for s in m.imu], np.int64) for m in got])
    want = stream.imu.stamps_ns[stream.imu.stamps_ns <= stream.stamps_ns[-1]]
    np.testing.assert_array_equal(flat, want)


def test_a_bomb_idr_is_refused_counted_and_the_stream_resumes_at_the_next_idr(bus_client, stream):
    device, other = "phone-bomb", "phone-honest"
    bomb = bomb_access_unit(stream.access_units[0], 16000, 16000)
    with open_session(bus_client) as gateway, open_session(bus_client) as node, open_session(bus_client) as sink:
        metas = Inbox(sink, keys.frame_meta(SPACE, device), bus_pb2.FrameMeta)
        honest = Inbox(sink, keys.frame_meta(SPACE, other), bus_pb2.FrameMeta)
        modules = [DecoderModule(node, settings_for(bus_client, d, width=640, height=480)) for d in (device, other)]
        time.sleep(0.5)
        players = [
            threading.Thread(target=play_stream, args=(gateway, SPACE, device, stream, 0.012), kwargs={"replace": {
                13: bomb, 17: bomb}}),
            threading.Thread(target=play_stream, args=(gateway, SPACE, other, stream, 0.012)),
        ]  # fmt: skip
        for player in players:
            player.start()
        for player in players:
            player.join()
        got, got_honest = metas.quiet(), honest.quiet()
        for module in modules:
            module.close()
    assert [m.header.frame_seq for m in got] == [*range(13), *range(20, len(stream.frames))]
    assert metric("arcoord_decoder_corrupt_total", device) == 0  # refused before decoding, not corrupt
    refused = f'arcoord_decoder_rejected_total{{device="{device}",reason="declared_size",space="{SPACE}"}}'
    assert metric_values().get(refused) == 2
    assert len(got_honest) == len(stream.frames)  # the other device's decoder served every frame


def test_service_reports_health_and_takes_only_its_parameters(bus_client):
    device = "phone-ctl"
    settings = settings_for(bus_client, device, grpc_port=free_port())
    stop = threading.Event()
    runner = threading.Thread(target=main, args=(settings, stop))
    runner.start()
    try:
        address = f"127.0.0.1:{settings.grpc_port}"
        wait_healthy(address, timeout_s=10)
        refused = configure(address, {"bitrate": "1"})
        assert not refused.applied and "bitrate" in refused.message
        assert not configure(address, {"keyframe_request_interval_s": "soon"}).applied
        applied = configure(address, {"keyframe_request_interval_s": "0.25"})
        assert applied.applied and applied.params["keyframe_request_interval_s"] == "0.25"
        reply = stats(address)
        assert reply.service == "decoder" and reply.device == device
        assert any(name.startswith("arcoord_decoder_") for name in reply.values)
    finally:
        stop.set()
        runner.join(timeout=10)
    assert not runner.is_alive()


def test_a_decoder_joining_mid_stream_asks_for_a_keyframe_and_starts_at_the_next_idr(bus_client, stream):
    device = "phone-late"
    late = Stream(stream.frames[4:25], stream.stamps_ns[4:25], stream.access_units[4:25], stream.keyframes[4:25],
                  stream.imu)  # fmt: skip
    with open_session(bus_client) as gateway, open_session(bus_client) as node, open_session(bus_client) as sink:
        metas = Inbox(sink, keys.frame_meta(SPACE, device), bus_pb2.FrameMeta)
        requests = Inbox(sink, keys.keyframe_request(SPACE, device), bus_pb2.KeyframeRequest)
        module = DecoderModule(node, settings_for(bus_client, device, keyframe_request_interval_s=10.0))
        time.sleep(0.5)
        play_stream(gateway, SPACE, device, late, period_s=0.012)
        got = metas.quiet()
        module.close()
    assert got[0].header.frame_seq == 6 and got[0].keyframe  # play_stream numbers frames from 0: frame 10 is 6
    asked = requests.wait(1)
    assert len(asked) == 1 and asked[0].reason == "waiting for an IDR"  # once per interval, not once per frame
    assert metric("arcoord_decoder_skipped_total", device) == 6

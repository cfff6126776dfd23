"""The gateway on a real bus with real sockets: frames up, poses down, every datagram rejection, isolation."""

from __future__ import annotations

import logging
import socket
import time

import av
import numpy as np

from arcoord.common import keys, wire
from arcoord.common.pb import bus_pb2
from arcoord.common.telemetry import RateLimitedLog, stamp
from arcoord.device.sdk import DeviceClient, DeviceClock
from arcoord.gateway import testing
from arcoord.gateway.testing import RawDevice, imu_slice, wait_until

REJECTED = "arcoord_gateway_datagrams_rejected_total"
LATENCY = "arcoord_gateway_pose_latency_seconds"


def events(header) -> list[tuple[str, str]]:
    return [(h.service, h.event) for h in header.trace]


def publish_pose(probe_bus, space: str, device: str, header=None, source: str = "test", frame_seq: int = 0):
    pose = bus_pb2.SelectedPose(source=source, pose_valid=True)
    if header is not None:
        pose.header.CopyFrom(header)
    else:
        pose.header.space, pose.header.device, pose.header.frame_seq = space, device, frame_seq
    stamp(pose.header, "selector", "published")
    pose.T_local_cam.position_m.x, pose.T_local_cam.qw = 1.5, 1.0
    publisher = probe_bus.declare_publisher(keys.selected_pose(space, device))
    time.sleep(0.1)  # the gateway's subscription must know of the publisher before the put
    publisher.put(pose.SerializeToString())
    publisher.undeclare()
    return pose


def test_frames_reach_the_bus_and_poses_come_back(gateway, registration, recorder, probe_bus, h264_frames, metric):
    space, device = "e2e", "phone"
    # one subscriber for both keys: Zenoh runs separate subscribers' callbacks on separate threads, so only
    # one subscription shows the order the gateway published in
    record = recorder(keys.imu(space, device).rsplit("/", 1)[0] + "/*")
    clock = DeviceClock(offset_ns=250_000_000, drift_ppm=50.0)
    stream = {"width": 160, "height": 120, "rate_hz": 30}
    with DeviceClient(registration(space, device), clock=clock, stream=stream) as c:
        session = gateway.gateway.device_session(space, device)
        assert wait_until(lambda: session.clock.ready, 3.0)
        sent_imu, captures = [], []
        for k, frame in enumerate(h264_frames):
            capture = clock.now_ns()
            imu = imu_slice(10**12 + k * 7 * 4_700_000, 7, 4_700_000)  # contiguous slices
            sent_imu.append(imu)
            captures.append(capture)
            c.send_frame(k, capture, frame.access_unit, frame.keyframe, imu, encoded_ns=capture + 1_000_000)
            time.sleep(0.005)
        videos = record.wait_for(keys.video(space, device), len(h264_frames))
        assert len(videos) == len(h264_frames)

        # IMU before its frame, on the same session: the order a decoder relies on
        kinds = {"imu": bus_pb2.ImuBatch, "video": bus_pb2.VideoPacket}
        order = [(kind, kinds[kind].FromString(p).header.frame_seq) for kind, p in
                 ((key.rsplit("/", 1)[1], p) for key, p in record.samples) if kind in kinds]
        for k in range(len(h264_frames)):
            assert order.index(("imu", k)) < order.index(("video", k))

        decoder = av.CodecContext.create("h264", "r")
        for k, payload in enumerate(videos):
            packet = bus_pb2.VideoPacket.FromString(payload)
            h = packet.header
            assert packet.access_unit == h264_frames[k].access_unit and packet.keyframe == h264_frames[k].keyframe
            assert (h.space, h.device, h.frame_seq, h.capture_stamp_ns) == (space, device, k, captures[k])
            assert (packet.width, packet.height, packet.codec) == (160, 120, bus_pb2.CODEC_H264)
            assert abs(h.capture_server_ns - clock.to_monotonic(captures[k])) < 2_000_000  # the clock model
            assert events(h) == [("device", "capture"), ("gateway", "received"), ("gateway", "reassembled"),
                                 ("gateway", "published")]
            gateway_stamps = [hop.stamp_ns for hop in h.trace[1:]]
            assert gateway_stamps == sorted(gateway_stamps)
            (image,) = decoder.decode(av.Packet(packet.access_unit))
            assert image.to_ndarray(format="gray").shape == (120, 160)

        batches = [bus_pb2.ImuBatch.FromString(p) for p in record.of(keys.imu(space, device))]
        got = [(s.stamp_ns, s.gyro_rad_s.x, s.accel_m_s2.z) for b in batches for s in b.samples]
        expected = np.concatenate(sent_imu)
        assert [g[0] for g in got] == expected["stamp_ns"].tolist()  # every sample once, in order
        assert np.allclose([g[1] for g in got], expected["gyro_rad_s"][:, 0], atol=1e-6)
        assert np.allclose([g[2] for g in got], expected["accel_m_s2"][:, 2], atol=1e-5)

        # a selector's pose for frame 3 goes back to this device over UDP
        header = bus_pb2.VideoPacket.FromString(videos[3]).header
        publish_pose(probe_bus, space, device, header=header, source="orbslam3")
        received = c.get_pose(3.0)
        assert received is not None and received.frame_seq == 3
        pose = received.selected_pose
        assert pose.source == "orbslam3" and pose.T_local_cam.position_m.x == 1.5
        assert events(pose.header) == [
            ("device", "capture"), ("device", "encoded"), ("device", "sent"), ("gateway", "received"),
            ("gateway", "reassembled"), ("gateway", "published"), ("selector", "published"),
            ("gateway", "pose_received"), ("gateway", "pose_sent"), ("device", "pose_arrived"),
        ]
        assert 0 < received.latency_ns < 5_000_000_000
        assert c.stats.poses_rejected == 0
        # its capture (on the gateway clock) to its sending is the pose latency
        observed = metric(f"{LATENCY}_sum", space=space, device=device)
        assert metric(f"{LATENCY}_count", space=space, device=device) == 1
        assert 0 < observed * 1e9 < received.latency_ns + 2_000_000  # within the device's view, up to the clock fit


def test_every_datagram_rejection_is_counted(gateway, raw_device, registration, metric):
    device = raw_device("rej", "phone")
    before = {r: metric(REJECTED, reason=r) for r in ("malformed", "unknown_session", "bad_mac", "replayed", "too_old")}
    rng = np.random.default_rng(5)
    for _ in range(50):
        device.send_raw(rng.integers(0, 256, int(rng.integers(1, 1300)), dtype=np.uint8).tobytes())
    stranger = registration("rej", "stranger")  # registered, never connected
    device.send_raw(wire.encode(wire.HELLO, stranger["session_id"], 1, b"", bytes(32)))
    device.send(wire.HELLO, key=bytes(32))  # the device's session, a wrong key
    hello = device.send(wire.HELLO)
    device.send_raw(hello)  # replayed
    device.send(wire.HELLO, seq=5000)
    device.send(wire.HELLO, seq=5000 - 1024)  # behind the window
    video = device.datagram(wire.VIDEO, wire.video_bodies(0, 1, True, b"x" * 3000)[0])
    device.send_raw(video[:-10])  # truncated: the MAC no longer verifies
    device.send(wire.VIDEO, wire.video_bodies(0, 1, True, b"x" * 3000)[0][:21], seq=5001)  # valid MAC, cut body
    device.send(wire.POSE, b"")  # a downlink type sent uplink
    expected = {"malformed": 52, "unknown_session": 1, "bad_mac": 2, "replayed": 1, "too_old": 1}
    wait_until(lambda: all(metric(REJECTED, reason=r) - before[r] >= n for r, n in expected.items()), 3.0)
    assert {r: metric(REJECTED, reason=r) - before[r] for r in expected} == expected
    # only authentic datagrams moved the replay window (the cut body's MAC was valid: its seq counts)
    assert gateway.gateway.device_session("rej", "phone").replay.top == 5001


def test_lost_fragments_lose_their_frames_but_no_imu(gateway, raw_device, recorder, metric):
    space, device_id = "loss", "phone"
    record = recorder(keys.imu(space, device_id), keys.video(space, device_id))
    device = raw_device(space, device_id)
    labels = {"space": space, "device": device_id}
    lost_before = metric("arcoord_gateway_frames_lost_total", **labels)
    fragments_before = metric("arcoord_gateway_fragments_lost_total", **labels)
    slices, previous = [], None
    for k in range(20):
        current = imu_slice(1_000_000_000 + k * 33_000_000, 6)
        skip = {1} if k == 2 else {0} if k == 5 else ()  # frame 2 loses a fragment, frame 5 its fragment 0
        count = device.frame(k, 1_000_000_000 + k * 33_000_000, bytes([k]) * 2500, current, previous, skip=skip)
        assert count == 3
        slices.append(current)
        previous = current
    videos = record.wait_for(keys.video(space, device_id), 18)
    assert [bus_pb2.VideoPacket.FromString(v).header.frame_seq for v in videos] == [
        k for k in range(20) if k not in (2, 5)
    ]
    assert all(bus_pb2.VideoPacket.FromString(v).access_unit == bytes([k]) * 2500 for v, k in
               zip(videos, [k for k in range(20) if k not in (2, 5)]))
    assert wait_until(lambda: metric("arcoord_gateway_frames_lost_total", **labels) - lost_before == 2, 2.0)
    assert metric("arcoord_gateway_fragments_lost_total", **labels) - fragments_before == 2
    stamps = [s.stamp_ns for p in record.of(keys.imu(space, device_id)) for s in bus_pb2.ImuBatch.FromString(p).samples]
    assert stamps == np.concatenate(slices)["stamp_ns"].tolist()  # frame 5's IMU came with frame 6
    # the gateway asked the device for an IDR at once (rate-limited: frames 2 and 5 are 0.5 s apart at most)
    requests = [m for m in device.control_messages(0.5) if m["type"] == "keyframe_request"]
    assert requests and requests[0]["reason"] == "frame_lost" and requests[0]["frame_seq"] == 2


def test_a_disconnected_session_is_unknown(gateway, raw_device, metric):
    device = raw_device("gone", "phone")
    device.send(wire.HELLO)
    assert wait_until(lambda: gateway.gateway.device_session("gone", "phone").addr is not None, 2.0)
    device.ws.close()
    assert wait_until(lambda: gateway.gateway.device_session("gone", "phone") is None, 2.0)
    before = metric(REJECTED, reason="unknown_session")
    device.send(wire.HELLO)
    assert wait_until(lambda: metric(REJECTED, reason="unknown_session") - before == 1, 2.0)


def test_two_devices_one_sending_garbage(gateway, registration, raw_device, recorder, probe_bus, h264_frames, metric):
    space = "pair"
    record = recorder(keys.video(space, "good"), keys.video(space, "bad"), keys.imu(space, "bad"))
    bad = raw_device(space, "bad")
    good_reply = registration(space, "good")
    zero_key = bytes(32)
    rng = np.random.default_rng(9)
    with DeviceClient(good_reply, stream={"width": 160, "height": 120, "rate_hz": 30}) as good:
        for k, frame in enumerate(h264_frames):
            # between every good frame: random bytes, the good session's id with the bad key, malformed
            # bodies under a valid MAC, replays and stale seqs of the bad session
            bad.send_raw(rng.integers(0, 256, 700, dtype=np.uint8).tobytes())
            bad.send_raw(wire.encode(wire.VIDEO, good_reply["session_id"], 10_000 + k, b"\x00" * 40, bad.key))
            bad.send_raw(wire.encode(wire.HELLO, good_reply["session_id"], 20_000 + k, b"", zero_key))
            bad.send(wire.VIDEO, b"\x00\x00\x00\x07\x00\x05\x00\x02" + bytes(30))
            replay = bad.send(wire.HELLO)
            bad.send_raw(replay)
            good.send_frame(k, good.clock.now_ns(), frame.access_unit, frame.keyframe, imu_slice(k * 10**8))
        videos = record.wait_for(keys.video(space, "good"), len(h264_frames))
        assert [bus_pb2.VideoPacket.FromString(v).access_unit for v in videos] == [f.access_unit for f in h264_frames]
        assert record.of(keys.video(space, "bad")) == [] and record.of(keys.imu(space, "bad")) == []
        # the good session was never confused by datagrams that claimed its id
        assert gateway.gateway.device_session(space, "good").replay.top == good.stats.datagrams_sent

        # each device gets its own poses only
        publish_pose(probe_bus, space, "good", source="for-good", frame_seq=1)
        publish_pose(probe_bus, space, "bad", source="for-bad", frame_seq=2)
        received = good.get_pose(2.0)
        assert received is not None and received.selected_pose.source == "for-good"
        assert [p.source for p in bad.poses(0.5)] == ["for-bad"]
        assert good.get_pose(0.3) is None and good.stats.poses_rejected == 0


def test_poses_of_devices_not_connected_are_dropped(gateway, probe_bus, metric):
    before = metric("arcoord_gateway_poses_dropped_total", reason="no_session")
    publish_pose(probe_bus, "nowhere", "nobody")
    assert wait_until(lambda: metric("arcoord_gateway_poses_dropped_total", reason="no_session") - before == 1, 2.0)


def test_keyframe_requests_on_the_bus_reach_their_device(gateway, registration, probe_bus, metric):
    asked: list[str] = []
    with DeviceClient(registration("kf", "phone"), on_keyframe_request=asked.append):
        request = bus_pb2.KeyframeRequest(reason="corrupt_access_unit")
        request.header.space, request.header.device, request.header.frame_seq = "kf", "phone", 17
        publisher = probe_bus.declare_publisher(keys.keyframe_request("kf", "phone"))
        time.sleep(0.1)
        publisher.put(request.SerializeToString())
        assert wait_until(lambda: asked == ["corrupt_access_unit"], 2.0)
        publisher.undeclare()
    assert metric("arcoord_gateway_keyframe_requests_sent_total", space="kf", device="phone") == 1


def test_a_pose_with_a_trace_too_long_for_a_datagram_is_shortened(gateway, registration, probe_bus):
    with DeviceClient(registration("long", "phone")) as client:
        assert wait_until(lambda: gateway.gateway.device_session("long", "phone").addr is not None, 2.0)
        pose = bus_pb2.SelectedPose(source="x")
        pose.header.space, pose.header.device = "long", "phone"
        for i in range(80):
            hop = pose.header.trace.add(service=f"engine:e{i}", event="tracked", stamp_ns=i)
            hop.host = "a-very-long-kubernetes-pod-name-7c9d8f5b6-xk2lp"
        publisher = probe_bus.declare_publisher(keys.selected_pose("long", "phone"))
        time.sleep(0.1)
        publisher.put(pose.SerializeToString())
        received = client.get_pose(2.0)
        publisher.undeclare()
    assert received is not None
    assert [h.service for h in received.selected_pose.header.trace] == ["gateway", "gateway", "device"]


def test_pose_latency_is_capture_to_sent(gateway, registration, probe_bus, metric):
    """Each pose sent is observed from its frame's capture_server_ns; a pose without one (0) is not."""
    space, device = "lat", "phone"

    def sample(suffix: str, **labels) -> float:
        return metric(f"{LATENCY}_{suffix}", space=space, device=device, **labels)

    with DeviceClient(registration(space, device)) as client:
        assert wait_until(lambda: gateway.gateway.device_session(space, device).addr is not None, 2.0)
        header = bus_pb2.Header(space=space, device=device, frame_seq=1)
        header.capture_server_ns = time.monotonic_ns() - 30_000_000  # captured 30 ms ago (gateway clock)
        publish_pose(probe_bus, space, device, header=header)
        assert client.get_pose(2.0) is not None
        assert wait_until(lambda: sample("count") == 1, 1.0)
        assert 0.030 <= sample("sum") < 0.2
        assert sample("bucket", le="0.03") == 0 and sample("bucket", le="0.2") == 1

        publish_pose(probe_bus, space, device, header=bus_pb2.Header(space=space, device=device, frame_seq=2))
        received = client.get_pose(2.0)
        assert received is not None and received.frame_seq == 2
        assert sample("count") == 1  # no capture on the gateway clock: no latency


def test_a_flood_from_many_source_addresses_logs_a_bounded_number_of_lines(gateway, raw_device, metric, caplog):
    # Spoofed sources: the rate-limited log kept a key and wrote a line for every source address.
    honest = raw_device("flood", "phone")
    before = metric(REJECTED, reason="malformed")
    sources: set[int] = set()
    with caplog.at_level(logging.WARNING, "arcoord.gateway.service"):
        for _ in range(2):
            socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(300)]
            for sock in socks:
                sock.bind(("127.0.0.1", 0))
                sources.add(sock.getsockname()[1])
                sock.sendto(b"garbage from a spoofed source", ("127.0.0.1", gateway.udp_port))
            for sock in socks:
                sock.close()
        assert wait_until(lambda: metric(REJECTED, reason="malformed") - before == 600, 5.0)
    lines = [r for r in caplog.records if "rejected (malformed)" in r.getMessage()]
    assert len(lines) < len(sources) / 2  # not a line per source
    assert len(lines) <= RateLimitedLog.MAX_KEYS + 1 and len(gateway.gateway._bad) <= RateLimitedLog.MAX_KEYS
    honest.send(wire.HELLO)  # still served
    assert wait_until(lambda: gateway.gateway.device_session("flood", "phone").addr is not None, 2.0)


def test_detached_sessions_free_their_frames_and_the_oldest_are_evicted(bus_endpoint, metric):
    evicted_before = metric("arcoord_gateway_detached_sessions_evicted_total")
    with testing.bus_client(bus_endpoint) as session, testing.running_gateway(
        session, bus_endpoint, max_detached_sessions=2
    ) as runner:
        gateway = runner.gateway
        sids = []
        for i in range(4):
            device = RawDevice(testing.registration_reply(runner, "detach", f"d{i}"))
            sids.append(device.sid)
            held = gateway.session(device.sid).reassembler
            for k in range(3):  # three frames, each one fragment short of complete: held for reassembly
                count = device.frame(k, 1_000_000_000 + k, bytes(100 * wire.VIDEO_ROOM), skip={0})
                assert wait_until(lambda: sum(len(p.payloads) for p in held._pending.values()) == (count - 1) * (k + 1),
                                  3.0)
            device.close()
            assert wait_until(lambda: not gateway.session(device.sid).attached, 2.0)
            # its partial frames (350 kB here, up to ~15 MB) freed at once, not kept until the token expires
            assert gateway.session(device.sid).reassembler._pending == {}
        assert [sid for sid in sids if gateway.session(sid) is not None] == sids[2:]
        assert metric("arcoord_gateway_detached_sessions_evicted_total") - evicted_before == 2
        assert metric("arcoord_gateway_detached_sessions") == 2

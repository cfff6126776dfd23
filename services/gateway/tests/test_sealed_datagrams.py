"""Protocol version 3 seals datagrams (ChaCha20-Poly1305): what a tap on the path records does not show the video,
the IMU or the poses; a bit flipped anywhere is refused; version 2 clients still work, MACed in clear.

A real gateway on a loopback bus, the SDK's client or a device written from PROTOCOL.md, a real UDP hop between.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from arcoord.common import keys, wire
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import set_pose
from arcoord.device.sdk import DeviceClient
from arcoord.gateway.testing import RawDevice, UdpTap, wait_until

STREAM = {"width": 160, "height": 120, "rate_hz": 30}
POSE_SOURCE = "engine-name-seen-only-by-its-device"  # a plaintext a tap would find in a clear pose


def _imu(k: int) -> np.ndarray:
    stamps = 10**12 + k * 33_000_000 + 4_700_000 * np.arange(1, 8)
    return wire.imu_array(stamps, np.tile([0.123, -0.456, 0.789], (7, 1)), np.tile([0.5, 0.25, 9.80665], (7, 1)))


def _stream_through_a_tap(gateway, registration, recorder, probe_bus, h264_frames, device: str, protocols):
    """Frames and a pose between a client and the gateway, through a tap: (tap, the bodies sent, what the bus
    got, the pose received)."""
    tap = UdpTap(("127.0.0.1", gateway.udp_port))
    record = recorder(keys.video("tap", device))
    bodies = []
    with contextlib.ExitStack() as stack:
        stack.callback(tap.close)
        client = stack.enter_context(DeviceClient(tap.registration(registration("tap", device)), stream=STREAM,
                                                  protocols=protocols))  # fmt: skip
        assert client.protocol == protocols[0]
        session = gateway.gateway.device_session("tap", device)
        assert wait_until(lambda: session.addr is not None, 2.0)
        previous = None
        for k, frame in enumerate(h264_frames[:4]):
            capture_ns = 10**12 + k * 33_000_000
            bodies += wire.video_bodies(k, capture_ns, frame.keyframe, frame.access_unit, _imu(k), previous)
            client.send_frame(k, capture_ns, frame.access_unit, frame.keyframe, _imu(k))
            previous = _imu(k)
            time.sleep(0.005)
        videos = [bus_pb2.VideoPacket.FromString(p) for p in record.wait_for(keys.video("tap", device), 4)]
        pose = bus_pb2.SelectedPose(source=POSE_SOURCE, pose_valid=True)
        pose.header.space, pose.header.device, pose.header.frame_seq = "tap", device, 3
        set_pose(pose.T_local_cam, np.eye(4))
        probe_bus.put(keys.selected_pose("tap", device), pose.SerializeToString())
        received = client.get_pose(3.0)
    return tap, bodies, videos, received


def test_a_version_3_stream_is_not_readable_on_the_wire(gateway, registration, recorder, probe_bus, h264_frames):
    tap, bodies, videos, received = _stream_through_a_tap(gateway, registration, recorder, probe_bus, h264_frames,
                                                          "sealed", (3, 2, 1))  # fmt: skip
    uplink, downlink = tap.uplink(), tap.downlink()
    assert {d[2] for d in uplink + downlink} == {wire.SEALED_VERSION}
    wire_bytes = b"|".join(uplink)
    for body in bodies:  # no 16 bytes in a row of any fragment's body (IMU, access unit) are on the wire
        assert not any(body[at : at + 16] in wire_bytes for at in range(0, len(body) - 15, 8))
    assert not any(_imu(0).tobytes()[at : at + 16] in wire_bytes for at in range(0, 7 * 32 - 15))
    assert POSE_SOURCE.encode() not in b"|".join(downlink)
    # ... yet the gateway read them all, and the device its pose
    assert [v.access_unit for v in videos] == [f.access_unit for f in h264_frames[:4]]
    assert received is not None and received.selected_pose.source == POSE_SOURCE


def test_version_2_clients_still_work_maced_in_clear(gateway, registration, recorder, probe_bus, h264_frames):
    tap, bodies, videos, received = _stream_through_a_tap(gateway, registration, recorder, probe_bus, h264_frames,
                                                          "maced", (2, 1))  # fmt: skip
    uplink = tap.uplink()
    assert {d[2] for d in uplink + tap.downlink()} == {wire.VERSION}
    assert all(any(body in d for d in uplink) for body in bodies)  # the tap sees what version 3 hides
    assert POSE_SOURCE.encode() in b"|".join(tap.downlink())
    assert [v.access_unit for v in videos] == [f.access_unit for f in h264_frames[:4]]
    assert received is not None and received.selected_pose.source == POSE_SOURCE


def test_a_bit_flipped_anywhere_in_a_sealed_datagram_is_refused_and_counted(gateway, registration, metric):
    device = RawDevice(registration("flip", "phone"), [3])
    (body,) = wire.video_bodies(0, 10**9, True, b"\x00\x00\x00\x01\x65\x88", _imu(0))
    good = device.datagram(wire.VIDEO, body, seq=1)
    rejected = "arcoord_gateway_datagrams_rejected_total"
    before = {r: metric(rejected, reason=r) for r in ("bad_mac", "malformed", "unknown_session")}
    for bit in range(len(good) * 8):
        flipped = bytearray(good)
        flipped[bit // 8] ^= 1 << bit % 8
        device.send_raw(bytes(flipped))
        if bit % 64 == 63:
            time.sleep(0.002)  # within the receive buffer
    after = lambda: {r: metric(rejected, reason=r) - before[r] for r in before}  # noqa: E731
    assert wait_until(lambda: sum(after().values()) == len(good) * 8, 5.0), after()
    # magic, version and type are checked as bytes, a flip in the session id names another session, seq 1 may
    # become 0; every other flip (seq, body, tag) fails the tag
    assert after() == {"malformed": 4 * 8 + 1, "unknown_session": 64, "bad_mac": (len(good) - 12) * 8 - 1}
    session = gateway.gateway.device_session("flip", "phone")
    assert session.replay.top == 0 and session.addr is None  # nothing moved the window or the address
    device.send_raw(good)
    assert wait_until(lambda: session.replay.top == 1, 2.0) and session.addr == device.sock.getsockname()
    device.close()

"""Protocol version 3: each connection seals its datagrams under a key of its own, so nothing of an earlier
connection replays.

A real gateway on a loopback bus; devices written from PROTOCOL.md (``RawDevice``), datagrams by hand.
"""

from __future__ import annotations

import base64

import numpy as np

from arcoord.common import auth, wire
from arcoord.gateway.testing import RawDevice, publish_selected_pose, wait_until


def _key(device: RawDevice) -> wire.DatagramKey:
    key = auth.connection_key(device.key, base64.b64decode(device.welcome["connection_nonce"]))
    assert device.datagram_key == wire.DatagramKey(key, sealed=True)
    return device.datagram_key


def test_a_datagram_of_an_earlier_connection_verifies_on_no_later_one(gateway, registration, metric, probe_bus):
    reply = registration("keys", "phone")
    first = RawDevice(reply, [3, 2, 1])
    assert first.welcome["protocol"] == 3 and first.welcome["next_uplink_seq"] == 1
    captured = [first.send(wire.HELLO, key=_key(first)) for _ in range(5)]
    session = gateway.gateway.device_session("keys", "phone")
    assert wait_until(lambda: session.replay.top == 5, 2.0) and session.addr == first.sock.getsockname()
    second = RawDevice(reply, [3])  # the device again (a reconnect), on a new socket
    assert second.welcome["next_uplink_seq"] == 1 and second.welcome["next_downlink_seq"] == 1
    assert second.welcome["connection_nonce"] != first.welcome["connection_nonce"]
    second.send(wire.HELLO, key=_key(second))
    assert wait_until(lambda: session.addr == second.sock.getsockname(), 2.0)
    before = metric("arcoord_gateway_datagrams_rejected_total", reason="bad_mac")
    for data in captured:  # the first connection's datagrams, from its old address: numbers 1-5 are fresh here
        first.send_raw(data)
    assert wait_until(lambda: metric("arcoord_gateway_datagrams_rejected_total", reason="bad_mac") == before + 5, 2.0)
    assert session.addr == second.sock.getsockname() and session.replay.top == 1
    publish_selected_pose(probe_bus, "keys", "phone", 1, np.eye(4))  # poses: under the new key, numbered from 1
    (pose,) = second.poses(1.0, key=_key(second))
    assert pose.header.frame_seq == 1
    first.close()
    second.close()


def test_older_versions_continue_the_session_keys_counters_across_a_version_3_connection(gateway, registration):
    reply = registration("keys", "mixed")
    old = RawDevice(reply, [2])
    assert "connection_nonce" not in old.welcome
    for _ in range(7):
        old.send(wire.HELLO)
    session = gateway.gateway.device_session("keys", "mixed")
    assert wait_until(lambda: session.replay.top == 7, 2.0)
    new = RawDevice(reply, [3])
    new.send(wire.HELLO, key=_key(new))
    assert wait_until(lambda: session.replay.top == 1, 2.0)
    again = RawDevice(reply, [2])  # back to the session key: its counters go on from 7, not from the version 3 ones
    assert again.welcome["next_uplink_seq"] == 8
    for device in (old, new, again):
        device.close()

"""The SDK keeps its session across gateway restarts and network changes, and stops on a final close.

Real gateways (in this process, on a loopback Zenoh router) on fixed ports, restarted in place; real sockets.
The gateway killed as a process, hung and replayed at is in ``tests/test_faults.py``.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from arcoord.common import auth, wire
from arcoord.device.sdk import DeviceClient
from arcoord.device.sdk.client import ConnectionFailed
from arcoord.device.sdk.reconnect import FINAL_CLOSES, Backoff, is_final
from arcoord.gateway import testing
from arcoord.gateway.testing import publish_selected_pose, wait_until

# ---------------------------------------------------------------------------------------------- pure parts


def test_backoff_doubles_to_its_cap_and_jitter_only_shortens():
    backoff = Backoff(initial_s=0.1, factor=2.0, max_s=1.0, jitter=0.5)
    assert [backoff.delay_s(a, 0.0) for a in range(6)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0, 1.0])
    assert backoff.delay_s(10_000, 0.0) == 1.0  # no overflow however long the outage
    assert backoff.delay_s(3, 0.999) == pytest.approx(0.4, rel=0.01)  # half the delay at most is taken off


@pytest.mark.parametrize("code", [4401, 4406, 4409, 1003, 1008, 1009])
def test_refusals_are_final(code):
    assert is_final(code) and FINAL_CLOSES[code]


@pytest.mark.parametrize("code", [None, 1000, 1001, 1006, 1011, 1012, 1013, 1014])
def test_restarts_losses_and_try_again_later_are_retried(code):
    assert not is_final(code)


def test_connection_keys_differ_per_nonce_and_session():
    session_a, session_b = auth.session_key(testing.TEST_SECRET, 1), auth.session_key(testing.TEST_SECRET, 2)
    nonce_1, nonce_2 = auth.new_connection_nonce(), auth.new_connection_nonce()
    keys = {auth.connection_key(s, n) for s in (session_a, session_b) for n in (nonce_1, nonce_2)}
    assert len(keys) == 4 and not keys & {session_a, session_b}


# ---------------------------------------------------------------------------------------------- against a gateway


@pytest.fixture
def gateways(gateway_bus, bus_endpoint):
    with testing.RestartableGateway(gateway_bus, bus_endpoint) as made:
        yield made


class _PoseSource:
    """Stands for the device's selector: a pose per 50 ms on the bus, frame numbers counting up."""

    def __init__(self, bus, space: str, device: str):
        self._stop = threading.Event()
        self.frame_seq = 0

        def run():
            while not self._stop.wait(0.05):
                self.frame_seq += 1
                publish_selected_pose(bus, space, device, self.frame_seq, np.eye(4))

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self):
        self._stop.set()
        self._thread.join()


def _arrivals(poses: list, since_s: float) -> int:
    return sum(1 for t, _ in poses if t >= since_s)


def test_a_restarted_gateway_gets_the_device_back_with_fresh_keys_and_an_idr(gateways, probe_bus):
    reply = gateways.reply("rc", "phone")
    poses, keyframes = [], []
    source = _PoseSource(probe_bus, "rc", "phone")
    with DeviceClient(reply, on_pose=lambda p: poses.append((time.monotonic(), p.frame_seq)),
                      on_keyframe_request=keyframes.append) as client:  # fmt: skip
        assert client.protocol == 3 and wait_until(lambda: len(poses) > 5, 5.0)
        first_nonce = client.welcome["connection_nonce"]
        gateways.stop()  # a clean stop: uvicorn closes the WebSocket with 1012
        assert wait_until(lambda: not client.connected, 3.0)
        stopped_at = time.monotonic()
        assert client.close_code is None  # not the end of the session
        sent = client.send_frame(0, client.clock.now_ns(), b"\x00\x00\x00\x01\x65", True)  # dropped, counted
        assert sent and client.stats.frames_dropped == 1
        time.sleep(0.5)
        gateways.start()
        back_at = time.monotonic()
        assert client.wait_connected(5.0)
        # a new connection: its own key and counters, from 1 both ways, poses accepted from the first
        assert client.welcome["connection_nonce"] != first_nonce
        assert client.welcome["next_uplink_seq"] == 1 and client.welcome["next_downlink_seq"] == 1
        assert wait_until(lambda: _arrivals(poses, back_at) > 5, 5.0), client.stats
        assert keyframes[-1] == "reconnected" and client.stats.reconnects == 1
    source.close()
    first_back = min(t for t, _ in poses if t >= stopped_at)
    assert first_back - back_at < 2.0  # the backoff's cap is 1 s


def test_a_final_close_does_not_loop(gateways):
    reply = gateways.reply("rc", "twice")
    with DeviceClient(reply) as first:
        with DeviceClient(reply) as second:  # the device again: the first is told 4409 and must not fight back
            assert wait_until(lambda: first.close_code == 4409, 3.0)
            time.sleep(1.5)
            assert first.stats.reconnects == 0 and not first.connected and second.connected
            with pytest.raises(ConnectionFailed, match="4409"):
                first.send_frame(0, 0, b"\x00\x00\x00\x01\x65", True)


def test_a_revoked_device_stops_reconnecting(gateways):
    reply = gateways.reply("rc", "revoked")
    with DeviceClient(reply) as client:
        gateways.board.admit("rc", "revoked", auth.new_session_id(), reply["expires_at"])  # registered elsewhere
        assert wait_until(lambda: client.close_code == 4401, 3.0)
        time.sleep(1.0)
        assert client.stats.reconnects == 0 and not client.wait_connected(0.5)


def test_a_new_local_address_moves_the_session_and_its_poses(gateways, probe_bus):
    reply = gateways.reply("rc", "roaming")
    address = ["127.0.0.1"]
    poses: list = []
    source = _PoseSource(probe_bus, "rc", "roaming")
    with DeviceClient(reply, on_pose=lambda p: poses.append((time.monotonic(), p.frame_seq)),
                      local_address=lambda: address[0]) as client:  # fmt: skip
        assert wait_until(lambda: len(poses) > 3, 5.0)
        assert client.udp_address[0] == "127.0.0.1"
        address[0] = "127.0.0.2"  # Wi-Fi to cellular, as far as the device can tell
        moved_at = time.monotonic()
        assert wait_until(lambda: client.stats.reconnects == 1 and client.connected, 5.0)
        assert client.udp_address[0] == "127.0.0.2"
        assert wait_until(lambda: _arrivals(poses, moved_at + 0.3) > 3, 5.0)
        session = gateways.runner.gateway.device_session("rc", "roaming")
        assert session.addr == client.udp_address
        # a datagram under the session key (what a version 2 connection used) does not verify on this one
        legacy = wire.encode(wire.HELLO, reply["session_id"], 10_000, b"",
                             auth.session_key(testing.TEST_SECRET, reply["session_id"]))  # fmt: skip
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(legacy, ("127.0.0.1", gateways.udp_port))
        time.sleep(0.2)
        assert session.addr == client.udp_address
    source.close()

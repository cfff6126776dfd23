"""Token revocation across the orchestrator and the gateway: after a device's DELETE (and its registration
again) its old token neither keeps nor regains a session, nor takes the new one over, nor receives its poses.

A real orchestrator (static backend over stand-in gRPC services) and a real gateway on one loopback bus.
"""

from __future__ import annotations

import base64
import socket
import time

import httpx
import pytest

from arcoord.common import keys, wire
from arcoord.common.bus import client_settings
from arcoord.common.errors import AuthError
from arcoord.common.pb import bus_pb2
from arcoord.device.sdk import DeviceClient
from arcoord.device.sdk.client import register
from arcoord.gateway import testing
from arcoord.gateway.testing import wait_until
from arcoord.orchestrator.testing import ADMIN_TOKEN, static_orchestrator

CALIBRATION = {
    "camera": {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0, "rate_hz": 30.0},
    "imu": {"rate_hz": 200.0},
}
HEADERS = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def metric_of(name: str, **labels) -> float:
    from prometheus_client import REGISTRY

    return REGISTRY.get_sample_value(name, labels) or 0.0


def publish_pose(bus, space: str, device: str, source: str) -> None:
    pose = bus_pb2.SelectedPose(source=source, pose_valid=True)
    pose.header.space, pose.header.device, pose.header.frame_seq = space, device, 1
    pose.T_local_cam.qw = 1.0
    publisher = bus.declare_publisher(keys.selected_pose(space, device))
    time.sleep(0.1)  # the gateway's subscription must know of the publisher before the put
    publisher.put(pose.SerializeToString())
    publisher.undeclare()


@pytest.fixture
def orchestrator(gateway, bus_endpoint):
    with static_orchestrator(
        "rev", "phone", token_secret=testing.TEST_SECRET, gateway_udp_port=gateway.udp_port,
        gateway_ws_url=gateway.ws_url, bus=client_settings(bus_endpoint),
    ) as (runner, _):
        yield runner


def test_a_deleted_and_registered_again_device_s_old_token_is_refused(gateway, orchestrator, probe_bus):
    url = orchestrator.url
    old = register(url, "rev", "phone", CALIBRATION, admin_token=ADMIN_TOKEN)
    revoked_before = metric_of("arcoord_gateway_sessions_revoked_total")
    refused_before = metric_of("arcoord_gateway_tokens_rejected_total", reason="revoked")
    victim = DeviceClient(old).connect()
    try:
        # DELETE closes the live session at once (the gateway hears the orchestrator's announcement).
        assert httpx.delete(f"{url}/v1/devices/rev/phone", headers=HEADERS, timeout=10).status_code == 204
        assert wait_until(lambda: victim.close_code == 4401, 3.0), victim.close_code
        assert "revoked" in victim.close_reason
        assert gateway.gateway.device_session("rev", "phone") is None
        assert gateway.gateway.session(old["session_id"]) is None  # forgotten, replay state and all
        assert metric_of("arcoord_gateway_sessions_revoked_total") - revoked_before >= 1
    finally:
        victim.close()
    with pytest.raises(AuthError, match="4401"):  # not registered: the old token does not re-attach
        DeviceClient(old).connect()

    new = register(url, "rev", "phone", CALIBRATION, admin_token=ADMIN_TOKEN)
    with DeviceClient(new) as device:
        with pytest.raises(AuthError, match="4401.*revoked"):  # nor take the new session over (it was 4409)
            DeviceClient(old).connect()
        assert device.connected and gateway.gateway.device_session("rev", "phone").sid == new["session_id"]
        # The old session's datagrams are unknown (its key reaches nothing) and no pose goes to their sender.
        unknown_before = metric_of("arcoord_gateway_datagrams_rejected_total", reason="unknown_session")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            sock.settimeout(0.5)
            hello = wire.encode(wire.HELLO, old["session_id"], 10_000, b"", base64.b64decode(old["session_key"]))
            sock.sendto(hello, ("127.0.0.1", gateway.udp_port))
            assert wait_until(
                lambda: metric_of("arcoord_gateway_datagrams_rejected_total", reason="unknown_session")
                - unknown_before == 1, 2.0,
            )
            publish_pose(probe_bus, "rev", "phone", "for-the-new-session")
            received = device.get_pose(2.0)
            assert received is not None and received.selected_pose.source == "for-the-new-session"
            with pytest.raises(TimeoutError):
                sock.recv(2048)
    assert metric_of("arcoord_gateway_tokens_rejected_total", reason="revoked") - refused_before == 2
    assert httpx.delete(f"{url}/v1/devices/rev/phone", headers=HEADERS, timeout=10).status_code == 204

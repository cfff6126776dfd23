"""The SDK client: its clock, registration, and what it accepts on its UDP socket (real gateway, real sockets)."""

from __future__ import annotations

import base64
import inspect
import socket
import threading
import time

import httpx
import pytest

from arcoord.common import keys, wire
from arcoord.common.auth import connection_key, session_key
from arcoord.common.errors import OrchestratorError, WireError
from arcoord.common.pb import bus_pb2
from arcoord.device.sdk import DeviceClient, DeviceClock, Registration, register
from arcoord.device.sdk.client import REGISTER_TIMEOUT_S
from arcoord.gateway import testing
from arcoord.gateway.testing import wait_until
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.testing import ADMIN_TOKEN, static_orchestrator


def test_device_clock_offset_drift_and_inverse():
    clock = DeviceClock(offset_ns=-5_000_000_000, drift_ppm=100.0)
    t = time.monotonic_ns()
    later = t + 10_000_000_000
    assert clock.from_monotonic(later) - clock.from_monotonic(t) == 10_000_000_000 + 1_000_000  # 100 ppm of 10 s
    assert abs(clock.from_monotonic(t) - t - -5_000_000_000) < 1_000_000
    assert abs(clock.to_monotonic(clock.from_monotonic(later)) - later) <= 1
    started = time.monotonic()
    clock.sleep_until(clock.now_ns() + 50_000_000)
    assert 0.045 < time.monotonic() - started < 0.5


def test_registration_reply_is_checked():
    reply = {"token": "t", "session_id": 5, "session_key": "AAAA", "udp": {"host": "h", "port": 1}, "ws_url": "ws://x"}
    with pytest.raises(WireError, match="32"):
        Registration.from_reply(reply)
    with pytest.raises(WireError, match="ws_url"):
        Registration.from_reply({k: v for k, v in reply.items() if k != "ws_url"})


def test_register_at_the_real_api():
    """register() against the orchestrator's API (static backend over stand-in gRPC services)."""
    calibration = {
        "camera": {"width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0, "rate_hz": 30.0},
        "imu": {"rate_hz": 200.0},
    }
    with static_orchestrator("lab", "phone", token_secret=testing.TEST_SECRET) as (runner, _):
        url = runner.url
        reply = register(url, "lab", "phone", calibration, admin_token=ADMIN_TOKEN)  # engines: the default
        registration = Registration.from_reply(reply)
        assert (registration.space, registration.device) == ("lab", "phone")
        assert registration.session_key == session_key(testing.TEST_SECRET, registration.session_id)
        listed = httpx.get(f"{url}/v1/devices", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).json()
        assert [(d["device"], d["engines"]) for d in listed] == [("phone", "none")]

        with pytest.raises(OrchestratorError, match="409.*already registered"):
            register(url, "lab", "phone", calibration, engines="none", admin_token=ADMIN_TOKEN)
        with pytest.raises(OrchestratorError, match="401.*sent no key"):
            register(url, "lab", "phone", calibration)
        with pytest.raises(OrchestratorError, match="401.*sent a wrong or revoked key"):
            register(url, "lab", "phone", calibration, admin_token="wrong")
        # the space's application key passes where the admin token did (the device exists: 409, not 401)
        key = httpx.post(f"{url}/v1/spaces/lab/keys", json={"name": "sdk"},
                         headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}).json()["key"]  # fmt: skip
        with pytest.raises(OrchestratorError, match="409.*already registered"):
            register(url, "lab", "phone", calibration, app_key=key)
        with pytest.raises(OrchestratorError, match="403.*serves only the device lab/phone"):
            register(url, "lab", "other", calibration, admin_token=ADMIN_TOKEN)
        with pytest.raises(OrchestratorError, match=r"422\): Value error, video 320x240 does not match"):
            register(url, "lab", "phone", calibration, video={"width": 320, "height": 240, "rate_hz": 30.0},
                     admin_token=ADMIN_TOKEN)
        with pytest.raises(OrchestratorError, match=r"422\): video.rate_hz: Input should be greater than 0"):
            register(url, "lab", "phone", calibration, video={"width": 640, "height": 480, "rate_hz": 0},
                     admin_token=ADMIN_TOKEN)
        # A key the API does not take is refused here, with the reason, instead of a 422.
        with pytest.raises(OrchestratorError, match="'bitrate_bps', which the orchestrator does not take"):
            register(url, "lab", "phone", calibration, admin_token=ADMIN_TOKEN,
                     video={"width": 640, "height": 480, "rate_hz": 30.0, "bitrate_bps": 3_500_000})
    with pytest.raises(OrchestratorError, match="cannot reach"):
        register(url, "lab", "phone", calibration, timeout_s=1)


def test_register_waits_for_the_orchestrators_start_timeout():
    """The orchestrator starts the services in the background, up to its start timeout: register waits that long
    for them, reading the device's status with its own token."""
    assert REGISTER_TIMEOUT_S >= OrchestratorSettings.model_fields["start_timeout_s"].default
    assert inspect.signature(register).parameters["timeout_s"].default == REGISTER_TIMEOUT_S
    calibration = {"camera": {"width": 64, "height": 48, "fu": 50.0, "fv": 50.0, "cu": 32.0, "cv": 24.0}}
    with static_orchestrator("lab", "slow", token_secret=testing.TEST_SECRET, start_timeout_s=3.0) as (
        runner, pipeline
    ):
        pipeline.serve(False)
        threading.Timer(1.5, pipeline.serve).start()
        started = time.monotonic()
        reply = register(runner.url, "lab", "slow", calibration, admin_token=ADMIN_TOKEN, timeout_s=10)
        assert time.monotonic() - started >= 1.4 and reply["device"] == "slow"
        # Shorter than the orchestrator takes: a clear error, not a hang.
        pipeline.serve(False)
        httpx.delete(f"{runner.url}/v1/devices/lab/slow", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
        with pytest.raises(OrchestratorError, match="did not answer within 1 s .or lab/slow did not start"):
            register(runner.url, "lab", "slow", calibration, admin_token=ADMIN_TOKEN, timeout_s=1)


def test_forged_and_replayed_poses_are_dropped(gateway, probe_bus):
    reply = testing.registration_reply(gateway, "sdk", "phone")
    session_key_ = Registration.from_reply(reply).session_key
    with DeviceClient(reply) as client:
        nonce = base64.b64decode(client.welcome["connection_nonce"])  # version 3: the connection's sealing key
        key = wire.DatagramKey(connection_key(session_key_, nonce), sealed=True)
        assert wait_until(lambda: gateway.gateway.device_session("sdk", "phone").addr is not None, 2.0)
        pose = bus_pb2.SelectedPose(source="real")
        publisher = probe_bus.declare_publisher(keys.selected_pose("sdk", "phone"))
        time.sleep(0.1)
        publisher.put(pose.SerializeToString())
        good = client.get_pose(2.0)
        publisher.undeclare()
        assert good is not None and good.selected_pose.source == "real"
        # now an attacker who sees the device's address
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        target = ("127.0.0.1", client.udp_address[1])
        forged = bus_pb2.SelectedPose(source="forged").SerializeToString()
        sid = reply["session_id"]
        attacker.sendto(wire.seal(wire.POSE, sid, 100, forged, bytes(32)), target)  # wrong key
        attacker.sendto(key.encode(wire.POSE, sid + 1, 101, forged), target)  # other session
        attacker.sendto(key.encode(wire.POSE, sid, 1, forged), target)  # seq 1: replayed
        attacker.sendto(key.encode(wire.VIDEO, sid, 102, forged), target)  # uplink type
        attacker.sendto(b"\x00" * 50, target)
        attacker.sendto(key.encode(wire.POSE, sid, 103, b"\xff\xff\xff"), target)  # not protobuf
        attacker.sendto(wire.encode(wire.POSE, sid, 104, forged, session_key_), target)  # MACed, not sealed
        assert wait_until(lambda: client.stats.poses_rejected == 7, 2.0)
        assert client.get_pose(0.2) is None and client.stats.poses_received == 1
        attacker.close()

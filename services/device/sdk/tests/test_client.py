"""The SDK client: its clock, registration, and what it accepts on its UDP socket (real gateway, real sockets)."""

from __future__ import annotations

import socket
import threading
import time

import pytest
import uvicorn
from fastapi import FastAPI, HTTPException

from arcoord.common import keys, wire
from arcoord.common.errors import OrchestratorError, WireError
from arcoord.common.pb import bus_pb2
from arcoord.device.sdk import DeviceClient, DeviceClock, Registration, register
from arcoord.gateway import testing
from arcoord.gateway.testing import wait_until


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


def test_register_posts_to_the_orchestrator():
    app = FastAPI()
    bodies = []

    @app.post("/v1/devices", status_code=201)
    def admit(body: dict) -> dict:
        if body["device"] == "taken":
            raise HTTPException(409, "device lab/taken is already registered")
        bodies.append(body)
        return {"token": "tok", "session_id": 9}

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_config=None, lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    try:
        assert wait_until(lambda: server.started, 5.0)
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        calibration = {"camera": {"width": 640, "height": 480, "rate_hz": 30.0}, "imu": {}}
        assert register(url, "lab", "phone", calibration, engines="orbslam3-mono") == {"token": "tok", "session_id": 9}
        assert bodies == [{"space": "lab", "device": "phone", "calibration": calibration, "engines": "orbslam3-mono",
                           "video": {"width": 640, "height": 480, "rate_hz": 30.0, "codec": "h264"}}]
        register(url, "lab", "phone2", calibration)
        assert "engines" not in bodies[-1]  # the orchestrator's default
        with pytest.raises(OrchestratorError, match="409.*already registered"):
            register(url, "lab", "taken", calibration)
    finally:
        server.should_exit = True
        thread.join(5)
    with pytest.raises(OrchestratorError, match="cannot reach"):
        register(url, "lab", "phone", calibration, timeout_s=1)


def test_forged_and_replayed_poses_are_dropped(gateway, probe_bus):
    reply = testing.registration_reply(gateway, "sdk", "phone")
    key = Registration.from_reply(reply).session_key
    with DeviceClient(reply) as client:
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
        attacker.sendto(wire.encode(wire.POSE, reply["session_id"], 100, forged, bytes(32)), target)  # wrong key
        attacker.sendto(wire.encode(wire.POSE, reply["session_id"] + 1, 101, forged, key), target)  # other session
        attacker.sendto(wire.encode(wire.POSE, reply["session_id"], 1, forged, key), target)  # seq 1: replayed
        attacker.sendto(wire.encode(wire.VIDEO, reply["session_id"], 102, forged, key), target)  # uplink type
        attacker.sendto(b"\x00" * 50, target)
        attacker.sendto(wire.encode(wire.POSE, reply["session_id"], 103, b"\xff\xff\xff", key), target)  # not protobuf
        assert wait_until(lambda: client.stats.poses_rejected == 6, 2.0)
        assert client.get_pose(0.2) is None and client.stats.poses_received == 1
        attacker.close()

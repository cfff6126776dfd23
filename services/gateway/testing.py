"""Real parts for tests of the gateway and of what talks to it: a loopback bus, a running gateway, a
registration reply as the orchestrator gives it. Imported by the conftests of the gateway, SDK and simulator.
"""

from __future__ import annotations

import base64
import contextlib
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import zenoh
from websockets.sync.client import connect as ws_connect

from arcoord.common import wire
from arcoord.common.auth import issue_session
from arcoord.common.bus import client_settings, open_session, router_settings
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.gateway.service import GatewayRunner
from arcoord.gateway.settings import GatewaySettings

TEST_SECRET = "arcoord-test-secret-0123456789-abcdefghij"  # >= 32 bytes, as HS256 wants


@contextlib.contextmanager
def loopback_bus() -> Iterator[str]:
    """A Zenoh router on a free loopback port (multicast scouting off); yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(router_settings(endpoint)):
        yield endpoint


@contextlib.contextmanager
def bus_client(endpoint: str) -> Iterator[zenoh.Session]:
    with open_session(client_settings(endpoint)) as session:
        yield session


def gateway_settings(endpoint: str, **overrides) -> GatewaySettings:
    values = dict(
        token_secret=TEST_SECRET, host="127.0.0.1", udp_port=0, http_port=0, log_level="INFO",
        bus=client_settings(endpoint),
    )
    values.update(overrides)
    return GatewaySettings(**values)


@contextlib.contextmanager
def running_gateway(session: zenoh.Session, endpoint: str, **overrides) -> Iterator[GatewayRunner]:
    runner = GatewayRunner(gateway_settings(endpoint, **overrides), session).start()
    try:
        yield runner
    finally:
        runner.stop()


def registration_reply(
    runner: GatewayRunner | None, space: str, device: str, ttl_s: float = 3600, secret: str = TEST_SECRET,
    udp_port: int = 0, ws_url: str = "",
) -> dict:
    """The orchestrator's ``POST /v1/devices`` reply for a device at ``runner``'s gateway (or the given ports)."""
    grant = issue_session(secret, space, device, ttl_s)
    return {
        "space": space, "device": device, "token": grant.token, "session_id": grant.session_id,
        "session_key": grant.session_key_b64,
        "udp": {"host": "127.0.0.1", "port": runner.udp_port if runner else udp_port},
        "ws_url": runner.ws_url if runner else ws_url, "expires_at": grant.expires_at,
    }


class BusRecorder:
    """Every sample on some keys, in arrival order: (key, payload bytes)."""

    def __init__(self, session, *keys: str):
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._subscribers = [session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def of(self, key: str) -> list[bytes]:
        with self._lock:
            return [p for k, p in self.samples if k == key]

    def wait_for(self, key: str, count: int, timeout_s: float = 5.0) -> list[bytes]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.of(key)
            if len(got) >= count:
                return got
            time.sleep(0.01)
        return self.of(key)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


class RawDevice:
    """A device written from PROTOCOL.md alone: a WebSocket hello, then datagrams built by hand on a UDP socket.

    It never answers pings; ``control_messages`` reads what else the gateway sends on the WebSocket.
    """

    def __init__(self, reply: dict):
        self.reply = reply
        self.sid = reply["session_id"]
        self.key = base64.b64decode(reply["session_key"])
        self.addr = (reply["udp"]["host"], reply["udp"]["port"])
        self.ws = ws_connect(reply["ws_url"], max_size=None).__enter__()
        self.ws.send(json.dumps({"type": "hello", "token": reply["token"]}))
        self.welcome = json.loads(self.ws.recv(timeout=5))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.seq = 0

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def datagram(self, type_: int, body: bytes, seq: int | None = None, key: bytes | None = None) -> bytes:
        return wire.encode(type_, self.sid, self.next_seq() if seq is None else seq, body, key or self.key)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def send(self, type_: int, body: bytes = b"", **kwargs) -> bytes:
        data = self.datagram(type_, body, **kwargs)
        self.send_raw(data)
        return data

    def frame(self, frame_seq: int, capture_ns: int, au: bytes, current=None, previous=None, keyframe=False,
              skip=()) -> int:
        """Send a frame's fragments except those in ``skip`` (their seqs are used: a loss); the fragment count."""
        bodies = wire.video_bodies(frame_seq, capture_ns, keyframe, au, current, previous)
        for index, body in enumerate(bodies):
            data = self.datagram(wire.VIDEO, body)
            if index not in skip:
                self.send_raw(data)
        return len(bodies)

    def poses(self, timeout_s: float = 1.0) -> list:
        """POSE datagrams received within ``timeout_s`` that verify with this device's key."""
        deadline, poses = time.monotonic() + timeout_s, []
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            datagram = wire.decode(data, self.key, wire.DOWNLINK_TYPES)
            pose = bus_pb2.SelectedPose()
            pose.ParseFromString(datagram.body)
            poses.append(pose)
        return poses

    def control_messages(self, timeout_s: float = 1.0) -> list[dict]:
        """WebSocket messages other than pings within ``timeout_s``."""
        deadline, messages = time.monotonic() + timeout_s, []
        while time.monotonic() < deadline:
            try:
                message = json.loads(self.ws.recv(timeout=0.05))
            except TimeoutError:
                continue
            if message["type"] != "ping":
                messages.append(message)
        return messages

    def close(self) -> None:
        self.ws.close()
        self.sock.close()


def imu_slice(t0_ns: int, n: int = 7, step_ns: int = 5_000_000) -> np.ndarray:
    """n IMU samples after t0_ns (a wire.IMU_DTYPE array) with distinct values."""
    stamps = t0_ns + step_ns * np.arange(1, n + 1)
    phase = (stamps % 1_000_000_007) * 1e-9
    gyro = np.column_stack([np.sin(phase), np.cos(phase), 0.01 * np.arange(n)])
    return wire.imu_array(stamps, gyro, 9.8 * gyro[:, ::-1])


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()

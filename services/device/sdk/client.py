"""The device side of the gateway protocol (PROTOCOL.md): registration, WebSocket control, UDP frames and poses.

``DeviceClient`` is blocking and thread-based: ``connect()`` returns once the gateway welcomed the
session; a WebSocket thread answers clock pings (with the device clock), forwards keyframe requests and
keeps the space's anchors and the device's alignment (protocol version 2); a UDP thread receives POSE
datagrams (MAC and replay checked) and sends the HELLO keepalive. ``send_frame`` may be called from any
one thread; the anchor requests (``host_anchor`` ...) block their caller, from any thread, until answered.

The WebSocket thread also keeps the session alive (``reconnect.py``): when the gateway closes for a reason that
is not final (1012, its restart), the connection is lost, the gateway falls silent or the local address
changes, it reconnects with backoff under the same registration; frames sent meanwhile are dropped (counted),
and the first one after the new welcome is an IDR (``on_keyframe_request("reconnected")``). With protocol
version 3 every connection has datagram keys and counters of its own (``connection_key``), and its datagrams are
sealed (ChaCha20-Poly1305): video, IMU and poses are not readable on the way.

The device clock is injectable (``DeviceClock``: an offset and a drift over ``time.monotonic_ns``), so a
simulator can show the gateway estimating it.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import itertools
import json
import logging
import queue
import random
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import connect as ws_connect

from arcoord.common import wire
from arcoord.common.auth import CONNECTION_NONCE_BYTES, connection_key
from arcoord.common.errors import ArcoordError, AuthError, OrchestratorError, WireError
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix
from arcoord.common.tls import client_context
from arcoord.device.sdk.anchors import (
    TIMEOUT,
    UNSUPPORTED,
    Alignment,
    Anchor,
    AnchorError,
    cam_from_local,
    local_from_global,
    pose_json,
)
from arcoord.device.sdk.reconnect import FINAL_CLOSES, Backoff, is_final, route_address

log = logging.getLogger(__name__)

DEVICE_SERVICE = "device"
KEEPALIVE_S = 2.0
MAX_WS_MESSAGE_BYTES = 65536
FRAME_TIMES_KEPT = 1024
PROTOCOLS = (3, 2, 1)  # the versions this SDK speaks, preferred first
ANCHOR_PROTOCOL = 2
CONNECTION_KEY_PROTOCOL = 3
# No message from the gateway this long (it pings every second) and the connection is taken as dead.
SILENCE_S = 3.0
RECONNECT_OPEN_TIMEOUT_S = 3.0
WS_CLOSE_TIMEOUT_S = 1.0  # a silent gateway never answers the close handshake: give it up soon
WATCH_INTERVAL_S = 0.25  # how often the WebSocket thread checks for silence and a changed local address
ANCHOR_REQUEST_TIMEOUT_S = 5.0  # the gateway gives the global map 3 s by default, then answers "unavailable"


class ConnectionFailed(ArcoordError):
    """The gateway cannot be reached, or closed the session (``code`` and ``reason`` say why)."""

    def __init__(self, message: str, code: int | None = None, reason: str = ""):
        super().__init__(message)
        self.code, self.reason = code, reason


class _Reconnecting(ConnectionFailed):
    """A datagram was to go out while the session is between connections (dropped, not an error)."""


class DeviceClock:
    """The device's clock: ``time.monotonic_ns`` shifted by ``offset_ns`` and running ``drift_ppm`` fast.

    The offset holds at construction; afterwards the clock gains ``drift_ppm`` ns per ms.
    """

    def __init__(self, offset_ns: int = 0, drift_ppm: float = 0.0):
        self.offset_ns = int(offset_ns)
        self.drift_ppm = float(drift_ppm)
        self._base_ns = time.monotonic_ns()

    def from_monotonic(self, monotonic_ns: int) -> int:
        elapsed = int(monotonic_ns) - self._base_ns
        return int(monotonic_ns) + self.offset_ns + round(elapsed * self.drift_ppm * 1e-6)

    def to_monotonic(self, device_ns: int) -> int:
        rate = 1.0 + self.drift_ppm * 1e-6
        return self._base_ns + round((int(device_ns) - self.offset_ns - self._base_ns) / rate)

    def now_ns(self) -> int:
        return self.from_monotonic(time.monotonic_ns())

    def sleep_until(self, device_ns: int) -> None:
        delay_ns = self.to_monotonic(device_ns) - time.monotonic_ns()
        if delay_ns > 0:
            time.sleep(delay_ns / 1e9)


@dataclass(frozen=True)
class Registration:
    """The parts of the orchestrator's ``POST /v1/devices`` reply a device needs."""

    token: str
    session_id: int
    session_key: bytes
    udp_host: str
    udp_port: int
    ws_url: str
    space: str = ""
    device: str = ""

    @classmethod
    def from_reply(cls, reply: dict) -> Registration:
        if isinstance(reply, Registration):
            return reply
        try:
            key = reply["session_key"]
            key = base64.b64decode(key, validate=True) if isinstance(key, str) else bytes(key)
            registration = cls(
                token=str(reply["token"]), session_id=int(reply["session_id"]), session_key=key,
                udp_host=str(reply["udp"]["host"]), udp_port=int(reply["udp"]["port"]), ws_url=str(reply["ws_url"]),
                space=str(reply.get("space", "")), device=str(reply.get("device", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise WireError(f"registration reply lacks or mangles {exc}: needs token, session_id, "
                            "session_key (base64), udp {host, port}, ws_url") from None
        if len(registration.session_key) != 32:
            raise WireError(f"session_key has {len(registration.session_key)} bytes, expected 32")
        return registration


# How long ``register`` waits for the device's services to report SERVING, which the orchestrator allows up to its
# ARCOORD_START_TIMEOUT_S (60 s by default), plus a margin.
REGISTER_TIMEOUT_S = 90.0
REGISTER_CONNECT_TIMEOUT_S = 10.0
REGISTER_POLL_S = 0.2  # a starting device's status read this often
VIDEO_FIELDS = ("width", "height", "rate_hz", "codec")  # what the API's ``video`` object takes (no other key)


def register(
    api_url: str,
    space: str,
    device: str,
    calibration,
    engines: str | None = None,
    video: dict | None = None,
    timeout_s: float = REGISTER_TIMEOUT_S,
    admin_token: str | None = None,
    app_key: str | None = None,
    ca_file: str | Path | None = None,
    latency_budget_ms: float | None = None,
) -> dict:
    """Admit a device at the orchestrator (``POST {api_url}/v1/devices``); the reply dict for ``DeviceClient``,
    once the device's services serve.

    ``calibration``: a ``DeviceCalibration`` or its dict; ``engines``: a preset name (None: the
    orchestrator's default); ``video``: {width, height, rate_hz, codec} (default: the calibration's camera
    at its rate, H.264); ``latency_budget_ms``: the end-to-end budget placement must meet (None: the
    orchestrator's); ``app_key``: the space's application key (``POST /v1/spaces/{space}/keys``), what an
    app should hold, or ``admin_token``: the orchestrator's ARCOORD_ADMIN_TOKEN, sent as a bearer token
    (neither: none sent, for an orchestrator whose API is open). The orchestrator answers at once (202) and starts
    the device's services; this polls the device's status with the device's own token until they serve, which
    takes seconds (up to the orchestrator's start timeout): ``timeout_s`` bounds the whole. An ``https://``
    orchestrator is verified by ``ca_file`` (a private CA's certificates), else by the system's trust.
    """
    cal = calibration.to_dict() if hasattr(calibration, "to_dict") else dict(calibration)
    if video is None:
        camera = cal["camera"]
        video = {"width": camera["width"], "height": camera["height"], "rate_hz": camera.get("rate_hz") or 30.0,
                 "codec": "h264"}
    unknown = sorted(set(video) - set(VIDEO_FIELDS))
    if unknown:
        raise OrchestratorError(
            f"registration of {space}/{device}: video has {', '.join(map(repr, unknown))}, which the orchestrator "
            f"does not take (only {', '.join(VIDEO_FIELDS)})"
        )
    body = {"space": space, "device": device, "calibration": cal, "video": dict(video)}
    if engines is not None:
        body["engines"] = engines
    if latency_budget_ms is not None:
        body["latency_budget_ms"] = latency_budget_ms
    bearer = app_key or admin_token
    headers = {"Authorization": f"Bearer {bearer}"} if bearer else {}
    base = api_url.rstrip("/")
    url = base + "/v1/devices"
    deadline = time.monotonic() + timeout_s
    verify = client_context(ca_file)

    def remaining() -> httpx.Timeout:
        left = max(deadline - time.monotonic(), 0.1)
        return httpx.Timeout(left, connect=min(left, REGISTER_CONNECT_TIMEOUT_S))

    try:
        response = httpx.post(url, json=body, headers=headers, timeout=remaining(), verify=verify)
        if response.status_code >= 400:
            raise OrchestratorError(
                f"registration of {space}/{device} refused ({response.status_code}): {_refusal(response, bearer)}"
            )
        reply = response.json()
        own = {"Authorization": f"Bearer {reply['token']}"}  # the device's own token reads its status
        while reply.get("state") == "starting":
            if time.monotonic() > deadline:
                raise httpx.TimeoutException("starting")
            time.sleep(REGISTER_POLL_S)
            status = httpx.get(base + reply["status_url"], headers=own, timeout=remaining(), verify=verify)
            if status.status_code >= 400:
                raise OrchestratorError(f"registration of {space}/{device}: its status ({status.status_code}): "
                                        f"{_refusal(status, reply['token'])}")  # fmt: skip
            state = status.json()
            if state["state"] == "failed":
                raise OrchestratorError(f"registration of {space}/{device}: its services did not start: "
                                        f"{state.get('error')}")  # fmt: skip
            if state["state"] != "starting":
                reply.update(state=state["state"], services=state["services"])
    except httpx.TimeoutException:
        raise OrchestratorError(
            f"the orchestrator at {url} did not answer within {timeout_s:.0f} s (or {space}/{device} did not start "
            "in that time)"
        ) from None
    except httpx.HTTPError as exc:
        raise OrchestratorError(f"cannot reach the orchestrator at {url}: {exc}") from None
    return reply


def unregister(api_url: str, space: str, device: str, admin_token: str | None = None, timeout_s: float = 30.0,
               ca_file: str | Path | None = None) -> None:
    """``DELETE /v1/devices/{space}/{device}``: the orchestrator stops the device's services."""
    url = f"{api_url.rstrip('/')}/v1/devices/{space}/{device}"
    headers = {"Authorization": f"Bearer {admin_token}"} if admin_token else {}
    try:
        response = httpx.delete(url, headers=headers, timeout=timeout_s, verify=client_context(ca_file))
    except httpx.HTTPError as exc:
        raise OrchestratorError(f"cannot reach the orchestrator at {url}: {exc}") from None
    if response.status_code >= 400:
        raise OrchestratorError(
            f"unregistering {space}/{device} refused ({response.status_code}): {_refusal(response, admin_token)}"
        )


def _refusal(response: httpx.Response, bearer: str | None) -> str:
    """The orchestrator's reason for an error reply, readable (FastAPI's 422 detail is a list of errors)."""
    try:
        detail = response.json().get("detail", response.text)
    except (ValueError, AttributeError):
        detail = response.text
    if isinstance(detail, list):
        parts = []
        for error in detail:
            if isinstance(error, dict):
                where = ".".join(str(p) for p in error.get("loc", ()) if p != "body")
                parts.append(f"{where}: {error.get('msg', error)}" if where else str(error.get("msg", error)))
            else:
                parts.append(str(error))
        detail = "; ".join(parts)
    if response.status_code == 401:
        given = "a wrong or revoked key" if bearer else "no key"
        detail = f"{detail} (sent {given}: the space's application key, or the orchestrator's ARCOORD_ADMIN_TOKEN, " \
                 "is needed)"
    return str(detail)


@dataclass(frozen=True)
class FrameTimes:
    """When the device captured, encoded and sent a frame (device clock, ns)."""

    capture_ns: int
    encoded_ns: int | None
    sent_ns: int


@dataclass(frozen=True)
class ReceivedPose:
    """A pose back from the gateway; its trace holds the device hops (capture, encoded, sent, pose_arrived)."""

    selected_pose: bus_pb2.SelectedPose
    arrival_device_ns: int

    @property
    def frame_seq(self) -> int:
        return int(self.selected_pose.header.frame_seq)

    @property
    def latency_ns(self) -> int:
        """Capture to arrival on the device clock: the end-to-end latency."""
        return self.arrival_device_ns - int(self.selected_pose.header.capture_stamp_ns)

    @property
    def pose_valid(self) -> bool:
        return bool(self.selected_pose.pose_valid)

    @property
    def global_valid(self) -> bool:
        """Whether the device is placed in its space: ``T_global_cam`` is meaningful."""
        return bool(self.selected_pose.pose_valid and self.selected_pose.global_valid)

    @property
    def T_local_cam(self) -> np.ndarray | None:
        """The camera in the device's own local frame (4x4), None if the pose is not valid."""
        return pose_matrix(self.selected_pose.T_local_cam) if self.pose_valid else None

    @property
    def T_global_cam(self) -> np.ndarray | None:
        """The camera in the space's frame (4x4), None until the device is aligned."""
        return pose_matrix(self.selected_pose.T_global_cam) if self.global_valid else None


@dataclass
class _AnchorWaiter:
    """One anchor request waiting for its ``anchor_result`` (the anchors of a LIST come in one or more)."""

    kind: str
    anchor_id: str = ""
    done: threading.Event = field(default_factory=threading.Event)
    result: dict | None = None
    anchors: list = field(default_factory=list)


@dataclass
class ClientStats:
    datagrams_sent: int = 0
    frames_sent: int = 0
    poses_received: int = 0
    poses_rejected: int = 0
    pings_answered: int = 0
    keyframe_requests: int = 0
    reconnects: int = 0
    frames_dropped: int = 0  # frames not sent: the session was between connections


class DeviceClient:
    """One device session at a gateway. Use as a context manager, or ``connect()`` then ``close()``.

    Poses go to ``on_pose(ReceivedPose)`` if given, else to a queue read by ``get_pose``;
    ``on_keyframe_request(reason)`` is called from the WebSocket thread (call the encoder's
    ``force_keyframe`` there); other gateway messages go to ``on_message(dict)``.

    ``protocols``: the versions offered in the hello, preferred first (None: none, as clients before version 2);
    ``protocol`` is the one the gateway chose. With version 2, ``anchors`` holds the space's live anchors
    (``on_anchor(Anchor)`` and ``on_anchor_removed(anchor_id, reason)`` are called from the WebSocket thread
    as they change) and ``alignment`` whether the device is placed in the space.

    ``reconnect``: keep the session alive across gateway restarts and network changes (see the module); ``backoff``
    paces the attempts; ``silence_s``: no message from the gateway this long ends the connection;
    ``local_address``: where this device's traffic leaves from (default: the route to the gateway), checked
    every ``WATCH_INTERVAL_S``; the UDP socket is bound to it. A ``wss://`` gateway is verified by ``ca_file``
    (a private CA's certificates), else by the system's trust.
    """

    def __init__(
        self,
        registration,
        clock: DeviceClock | None = None,
        on_pose: Callable[[ReceivedPose], None] | None = None,
        on_keyframe_request: Callable[[str], None] | None = None,
        on_message: Callable[[dict], None] | None = None,
        stream: dict | None = None,
        keepalive_s: float = KEEPALIVE_S,
        protocols: tuple[int, ...] | None = PROTOCOLS,
        on_anchor: Callable[[Anchor], None] | None = None,
        on_anchor_removed: Callable[[str, str], None] | None = None,
        reconnect: bool = True,
        backoff: Backoff = Backoff(),
        silence_s: float = SILENCE_S,
        local_address: Callable[[], str] | None = None,
        ca_file: str | Path | None = None,
    ):
        self.registration = Registration.from_reply(registration)
        self._tls = client_context(ca_file) if self.registration.ws_url.startswith("wss://") else None
        self.reconnect, self.backoff, self.silence_s = reconnect, backoff, silence_s
        self._local_address = local_address
        self.protocols = tuple(protocols) if protocols is not None else None
        self.protocol = 0  # the welcome's, once connected (1 when it says none: a gateway before version 2)
        self.on_anchor, self.on_anchor_removed = on_anchor, on_anchor_removed
        self.clock = clock or DeviceClock()
        self.on_pose, self.on_keyframe_request, self.on_message = on_pose, on_keyframe_request, on_message
        self.stream = stream
        self.keepalive_s = keepalive_s
        self.stats = ClientStats()
        self.welcome: dict | None = None
        self.close_code: int | None = None
        self.close_reason = ""
        self.host = self.registration.device or "device"
        self._poses: queue.Queue[ReceivedPose] = queue.Queue()
        self._frame_times: OrderedDict[int, FrameTimes] = OrderedDict()
        self._previous_imu = wire.as_imu_array(None)
        self._key = wire.DatagramKey(self.registration.session_key)  # this connection's (protocol 3: its own, sealed)
        self._downlink = (self._key, wire.ReplayWindow())  # swapped whole: the UDP thread reads it unlocked
        self._seq = 0
        self._live = threading.Event()  # a connection is welcomed and not yet ended
        self._heard_at = time.monotonic()  # the last message from the gateway (WebSocket or an accepted pose)
        self._bound_host: str | None = None
        self._send_lock = threading.Lock()
        self._ws_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ws = None
        self._sock: socket.socket | None = None
        self._gateway_addr = None
        # the space's anchors, the alignment and the newest poses: written by the WebSocket and UDP threads
        self._state_lock = threading.Lock()
        self._anchors: dict[str, Anchor] = {}
        self._alignment = Alignment()
        self._newest_pose: ReceivedPose | None = None
        self._newest_valid_pose: ReceivedPose | None = None
        self._anchors_synced = threading.Event()
        self.anchors_sync: dict | None = None  # the gateway's anchors_synced message (count, answered)
        self._waiters: dict[str, _AnchorWaiter] = {}
        self._request_ids = itertools.count(1)

    # ------------------------------------------------------------------------------------------ lifecycle

    def connect(self, timeout_s: float = 10.0) -> DeviceClient:
        """Open the WebSocket (hello -> welcome), the UDP socket, and start the threads."""
        r = self.registration
        try:
            info = socket.getaddrinfo(r.udp_host, r.udp_port, type=socket.SOCK_DGRAM)[0]
        except OSError as exc:
            raise ConnectionFailed(f"cannot resolve the gateway's UDP address {r.udp_host}: {exc}") from None
        self._gateway_addr = info[4]
        self._handshake(timeout_s)
        try:
            self._bind_udp()
            self._send_datagram(wire.HELLO, b"")
        except OSError as exc:
            self._ws.close()
            raise ConnectionFailed(f"cannot open a UDP socket to the gateway: {exc}") from None
        for name, target in (("ws", self._ws_loop), ("udp", self._udp_loop)):
            thread = threading.Thread(target=target, name=f"device-{name}-{self.host}", daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def _handshake(self, timeout_s: float) -> None:
        """Open a WebSocket, hello, welcome: the connection is live, its datagram state set from the welcome."""
        r = self.registration
        try:
            # entered as a context manager (what websockets asks for); left in close()
            ws = ws_connect(
                r.ws_url, open_timeout=timeout_s, close_timeout=WS_CLOSE_TIMEOUT_S, max_size=MAX_WS_MESSAGE_BYTES,
                compression=None, ssl=self._tls,
            ).__enter__()
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:  # ssl.SSLError: an OSError
            raise ConnectionFailed(f"cannot open the gateway WebSocket {r.ws_url}: {exc}") from None
        hello = {"type": "hello", "token": r.token}
        if self.protocols is not None:
            hello["protocols"] = list(self.protocols)
        try:
            ws.send(json.dumps(hello))
            welcome = json.loads(ws.recv(timeout=timeout_s))
        except ConnectionClosed as exc:
            code, reason = _close_info(exc)
            if code == 4401:
                raise AuthError(f"gateway closed the session ({code}): {reason}") from None
            raise ConnectionFailed(f"gateway closed the session ({code}): {reason}", code, reason) from None
        except (TimeoutError, ValueError) as exc:
            ws.close()
            raise ConnectionFailed(f"no welcome from {r.ws_url} within {timeout_s} s ({exc})") from None
        try:
            if not isinstance(welcome, dict) or welcome.get("type") != "welcome" or welcome.get("session_id") != \
                    r.session_id:
                raise WireError(f"expected a welcome for session {r.session_id}, got {welcome!r:.200}")
            protocol = welcome.get("protocol", 1)
            if protocol not in (self.protocols or (1,)):
                raise WireError(f"the gateway chose protocol {protocol!r}, which this client did not offer")
            key = self._connection_key(welcome, protocol)
        except WireError:
            ws.close()
            raise
        self.protocol = protocol
        self.welcome = welcome
        self.host = self.registration.device or str(welcome.get("device") or self.host)
        next_down = int(welcome.get("next_downlink_seq", 1)) - 1
        with self._send_lock:
            if protocol >= CONNECTION_KEY_PROTOCOL:  # new key, new counters: nothing of before verifies now
                self._seq, replay = int(welcome.get("next_uplink_seq", 1)) - 1, wire.ReplayWindow()
            else:  # a session reconnecting continues its datagram numbers where the gateway says
                self._seq, replay = max(self._seq, int(welcome.get("next_uplink_seq", 1)) - 1), self._downlink[1]
            replay.start_after(next_down)
            self._key, self._downlink = key, (key, replay)
            self._ws = ws
        self._anchors_synced.clear()
        self._heard_at = time.monotonic()
        self._live.set()
        if self.stream:
            self.send_stream(**self.stream)

    def _connection_key(self, welcome: dict, protocol: int) -> wire.DatagramKey:
        if protocol < CONNECTION_KEY_PROTOCOL:
            return wire.DatagramKey(self.registration.session_key)
        try:
            nonce = base64.b64decode(welcome["connection_nonce"], validate=True)
        except (KeyError, TypeError, ValueError, binascii.Error):
            raise WireError("a version 3 welcome needs connection_nonce, base64") from None
        if len(nonce) != CONNECTION_NONCE_BYTES:
            raise WireError(f"connection_nonce has {len(nonce)} bytes, expected {CONNECTION_NONCE_BYTES}")
        return wire.DatagramKey(connection_key(self.registration.session_key, nonce), sealed=True)

    def _current_local_address(self) -> str:
        return self._local_address() if self._local_address is not None else route_address(self._gateway_addr)

    def _bind_udp(self) -> None:
        """A UDP socket on the current local address (replacing the old one: its address is gone)."""
        host = self._current_local_address()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((host, 0))
        except OSError:
            sock.close()
            raise
        sock.settimeout(0.2)
        with self._send_lock:
            old, self._sock, self._bound_host = self._sock, sock, host
        if old is not None:
            old.close()

    def close(self) -> None:
        self._stop.set()
        self._live.clear()
        ws = self._ws
        if ws is not None:
            try:
                ws.close()
            except Exception:  # already gone
                pass
        for thread in self._threads:
            thread.join(5.0)
        self._threads = []
        with self._send_lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> DeviceClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def udp_address(self) -> tuple | None:
        """The local address of the client's UDP socket (where poses arrive)."""
        return self._sock.getsockname() if self._sock is not None else None

    @property
    def connected(self) -> bool:
        """A connection is live now (False while reconnecting, and once the session ended)."""
        return self._live.is_set() and self.close_code is None and not self._stop.is_set()

    def wait_connected(self, timeout_s: float | None = None) -> bool:
        """Wait until a connection is live (False after ``timeout_s``, or at once if the session ended)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while self.close_code is None and not self._stop.is_set():
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return False
            if self._live.wait(0.1 if left is None else min(0.1, left)):
                return self.connected
        return False

    # ------------------------------------------------------------------------------------------ sending

    def send_stream(self, width: int, height: int, rate_hz: float) -> None:
        self.stream = {"width": int(width), "height": int(height), "rate_hz": float(rate_hz)}
        self._ws_send({"type": "stream", **self.stream})

    def send_frame(
        self,
        frame_seq: int,
        capture_stamp_ns: int,
        access_unit: bytes,
        keyframe: bool,
        imu=None,
        encoded_ns: int | None = None,
    ) -> int:
        """Send one access unit with the IMU samples since the previous frame; the device time it was sent.

        ``imu``: ``wire.IMU_DTYPE`` array, or anything with stamps_ns / gyro_rad_s / accel_m_s2, or None.
        """
        current = wire.as_imu_array(imu)
        bodies = wire.video_bodies(frame_seq, capture_stamp_ns, keyframe, access_unit, current, self._previous_imu)
        # the IMU goes with the next frame sent, whether or not this one gets out
        self._previous_imu = current
        try:
            for body in bodies[:-1]:
                self._send_datagram(wire.VIDEO, body)
            # stamped and kept as the last fragment goes: its pose can come back before this thread runs again
            sent_ns = self.clock.now_ns()
            self._frame_times[frame_seq] = FrameTimes(int(capture_stamp_ns), encoded_ns, sent_ns)
            self._send_datagram(wire.VIDEO, bodies[-1])
        except _Reconnecting:
            self.stats.frames_dropped += 1
            return self.clock.now_ns()
        except OSError as exc:  # the local address went away under the socket: the WebSocket thread rebinds it
            log.debug("%s: frame %d not sent: %s", self.host, frame_seq, exc)
            self.stats.frames_dropped += 1
            return self.clock.now_ns()
        while len(self._frame_times) > FRAME_TIMES_KEPT:
            self._frame_times.popitem(last=False)
        self.stats.frames_sent += 1
        return sent_ns

    def frame_times(self, frame_seq: int) -> FrameTimes | None:
        return self._frame_times.get(frame_seq)

    def _send_datagram(self, type_: int, body: bytes) -> None:
        r = self.registration
        with self._send_lock:
            if self._sock is None:
                raise ConnectionFailed("the client is not connected")
            if self.close_code is not None:
                raise ConnectionFailed(
                    f"the gateway closed the session ({self.close_code}): {self.close_reason}", self.close_code,
                    self.close_reason,
                )
            if not self._live.is_set():
                raise _Reconnecting("the session is between connections")
            self._seq += 1
            self._sock.sendto(self._key.encode(type_, r.session_id, self._seq, body), self._gateway_addr)
            self.stats.datagrams_sent += 1

    def _ws_send(self, message: dict) -> None:
        with self._ws_lock:
            ws = self._ws
            if ws is None:
                raise ConnectionClosed(None, None)
            ws.send(json.dumps(message))

    # ------------------------------------------------------------------------------------------ anchors (v2)

    @property
    def alignment(self) -> Alignment:
        with self._state_lock:
            return self._alignment

    @property
    def anchors(self) -> dict[str, Anchor]:
        """The space's live anchors by id (a copy)."""
        with self._state_lock:
            return dict(self._anchors)

    @property
    def newest_pose(self) -> ReceivedPose | None:
        """The received pose of the highest frame number (poses may arrive out of order)."""
        with self._state_lock:
            return self._newest_pose

    def wait_anchors_synced(self, timeout_s: float | None = None) -> bool:
        """Whether the gateway sent every anchor live when the session started (within ``timeout_s``)."""
        if self.protocol < ANCHOR_PROTOCOL:
            return False
        return self._anchors_synced.wait(timeout_s)

    def anchor_in_local(self, anchor_id: str) -> np.ndarray | None:
        """T_local_anchor (4x4) of a live anchor, through the newest pose: where to draw it beside that pose.

        None when the newest pose is not placed in the space (the device is not aligned): no pose rather than a
        wrong one. ``AnchorError`` ``not_found`` if the anchor is not live.
        """
        with self._state_lock:
            anchor, pose = self._anchors.get(anchor_id), self._newest_pose
        if anchor is None:
            raise AnchorError("not_found", f"anchor {anchor_id!r} is not live in this space")
        if pose is None or not pose.global_valid:
            return None
        return local_from_global(pose.T_local_cam, pose.T_global_cam, anchor.T_global_anchor)

    def host_anchor(self, T_local_anchor: np.ndarray, payload: bytes = b"", ttl_s: float = 0.0,
                    anchor_id: str | None = None, attributes: dict[str, str] | None = None,
                    timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> Anchor:
        """Host an anchor at a pose in the device's local frame, placed by the newest valid pose received.

        ``ttl_s`` 0: the space's default lifetime; ``anchor_id`` None: the global map makes one.
        ``AnchorError`` ``not_placed`` (nothing sent) before any valid pose arrived.
        """
        frame_seq, T_cam_anchor = self._in_newest_camera(T_local_anchor)
        return self.host_anchor_at(frame_seq, T_cam_anchor, payload, ttl_s, anchor_id, attributes, timeout_s)

    def host_anchor_at(self, frame_seq: int, T_cam_anchor: np.ndarray, payload: bytes = b"", ttl_s: float = 0.0,
                       anchor_id: str | None = None, attributes: dict[str, str] | None = None,
                       timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> Anchor:
        """Host an anchor relative to the camera of frame ``frame_seq`` (a frame this device sent)."""
        fields = {"frame_seq": int(frame_seq), "T_cam_anchor": pose_json(T_cam_anchor),
                  "payload_b64": base64.b64encode(bytes(payload)).decode(), "ttl_s": float(ttl_s)}
        if anchor_id is not None:
            fields["anchor_id"] = anchor_id
        if attributes is not None:
            fields["attributes"] = dict(attributes)
        return self._anchor_of(self._request("anchor_host", fields, timeout_s))

    def resolve_anchor(self, anchor_id: str, timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> Anchor:
        return self._anchor_of(self._request("anchor_resolve", {"anchor_id": anchor_id}, timeout_s))

    def update_anchor(self, anchor_id: str, if_match: str | None = None, T_local_anchor: np.ndarray | None = None,
                      payload: bytes | None = None, ttl_s: float | None = None,
                      attributes: dict[str, str] | None = None, replace_attributes: bool = False,
                      timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> Anchor:
        """Change what is given (None: unchanged); ``if_match``: the etag the anchor must still have.

        ``attributes`` are merged into the anchor's unless ``replace_attributes``.
        """
        fields: dict = {"anchor_id": anchor_id}
        if if_match is not None:
            fields["if_match"] = if_match
        if T_local_anchor is not None:
            frame_seq, T_cam_anchor = self._in_newest_camera(T_local_anchor)
            fields.update(frame_seq=frame_seq, T_cam_anchor=pose_json(T_cam_anchor))
        if payload is not None:
            fields["payload_b64"] = base64.b64encode(bytes(payload)).decode()
        if ttl_s is not None:
            fields["ttl_s"] = float(ttl_s)
        if attributes is not None:
            fields.update(attributes=dict(attributes), replace_attributes=bool(replace_attributes))
        return self._anchor_of(self._request("anchor_update", fields, timeout_s))

    def delete_anchor(self, anchor_id: str, if_match: str | None = None,
                      timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> None:
        fields = {"anchor_id": anchor_id} if if_match is None else {"anchor_id": anchor_id, "if_match": if_match}
        self._request("anchor_delete", fields, timeout_s)

    def list_anchors(self, timeout_s: float = ANCHOR_REQUEST_TIMEOUT_S) -> list[Anchor]:
        """Every live anchor of the space, as the global map holds them now."""
        result = self._request("anchor_list", {}, timeout_s)
        return [Anchor.from_json(a) for a in result["anchors"]]

    def _in_newest_camera(self, T_local_anchor: np.ndarray) -> tuple[int, np.ndarray]:
        with self._state_lock:
            pose = self._newest_valid_pose
        if pose is None:
            raise AnchorError("not_placed", "no valid pose received yet: nothing to place the anchor by")
        return pose.frame_seq, cam_from_local(pose.T_local_cam, T_local_anchor)

    @staticmethod
    def _anchor_of(result: dict) -> Anchor:
        if not isinstance(result.get("anchor"), dict):
            raise WireError(f"the gateway's {result.get('status')} answer holds no anchor")
        return Anchor.from_json(result["anchor"])

    def _request(self, kind: str, fields: dict, timeout_s: float) -> dict:
        """Send an anchor request and wait for its result; the result if ``ok``, else ``AnchorError``."""
        if self.protocol < ANCHOR_PROTOCOL:
            raise AnchorError(UNSUPPORTED, f"the gateway speaks protocol {self.protocol}: no anchors")
        request_id = f"r{next(self._request_ids)}"
        waiter = _AnchorWaiter(kind, str(fields.get("anchor_id", "")))
        with self._state_lock:
            self._waiters[request_id] = waiter
        try:
            try:
                self._ws_send({"type": kind, "request_id": request_id, **fields})
            except ConnectionClosed:
                raise ConnectionFailed(
                    f"the gateway closed the session ({self.close_code}): {self.close_reason}", self.close_code,
                    self.close_reason,
                ) from None
            if not waiter.done.wait(timeout_s):
                raise AnchorError(TIMEOUT, f"no answer to {kind} within {timeout_s:g} s")
        finally:
            with self._state_lock:
                self._waiters.pop(request_id, None)
        result = waiter.result
        if result is None:
            raise ConnectionFailed(
                f"the gateway closed the session ({self.close_code}) before answering {kind}: {self.close_reason}",
                self.close_code, self.close_reason,
            )
        if result["status"] != "ok":
            raise AnchorError(str(result["status"]), str(result.get("message", "")))
        return {**result, "anchors": waiter.anchors}

    def _on_anchor_message(self, kind: str, message: dict) -> None:
        """An alignment or anchor message of the gateway (the WebSocket thread)."""
        if kind == "alignment":
            alignment = Alignment(bool(message["aligned"]), int(message["version"]), float(message["error_m"]))
            with self._state_lock:
                self._alignment = alignment
        elif kind == "anchor":
            self._apply_anchor(Anchor.from_json(message["anchor"]))
        elif kind == "anchor_removed":
            self._remove_anchor(str(message["anchor_id"]), str(message.get("reason", "deleted")))
        elif kind == "anchors_synced":
            self.anchors_sync = message
            self._anchors_synced.set()
        elif kind == "anchor_result":
            self._on_result(message)

    def _on_result(self, message: dict) -> None:
        with self._state_lock:
            waiter = self._waiters.get(message.get("request_id"))
        if waiter is None:
            log.debug("%s: anchor result for no waiting request: %.100r", self.host, message)
            return
        waiter.anchors.extend(message.get("anchors") or [])
        if message.get("more"):
            return
        try:
            if message.get("status") == "ok":  # the anchors as the caller will see them, before the stream says so
                if waiter.kind == "anchor_delete":
                    self._remove_anchor(waiter.anchor_id, "deleted")
                elif isinstance(message.get("anchor"), dict):
                    self._apply_anchor(Anchor.from_json(message["anchor"]))
        finally:  # a malformed anchor is the caller's error to see (from _anchor_of), not a hang
            waiter.result = message
            waiter.done.set()

    def _apply_anchor(self, anchor: Anchor) -> None:
        with self._state_lock:
            held = self._anchors.get(anchor.anchor_id)
            if held is not None and (anchor.version < held.version or
                                     (anchor.version, anchor.etag) == (held.version, held.etag)):
                return  # older than what is held (a result may overtake the stream), or the same
            self._anchors[anchor.anchor_id] = anchor
        if self.on_anchor is not None:
            self.on_anchor(anchor)

    def _remove_anchor(self, anchor_id: str, reason: str) -> None:
        with self._state_lock:
            held = self._anchors.pop(anchor_id, None)
        if held is not None and self.on_anchor_removed is not None:
            self.on_anchor_removed(anchor_id, reason)

    # ------------------------------------------------------------------------------------------ receiving

    def get_pose(self, timeout_s: float | None = None) -> ReceivedPose | None:
        """The next pose (when no ``on_pose`` callback is set), None after ``timeout_s``."""
        try:
            return self._poses.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _ws_loop(self) -> None:
        """Serve connection after connection until the session ends (a final close, ``close()``)."""
        while not self._stop.is_set():
            code, reason = self._serve_connection()
            self._live.clear()
            with self._state_lock:  # no answer can come now: wake the requests waiting (result None)
                waiting = list(self._waiters.values())
            for waiter in waiting:
                waiter.done.set()
            if self._stop.is_set():
                return
            if not self.reconnect or is_final(code):
                self.close_code, self.close_reason = code if code is not None else 1006, reason
                log.warning("%s: gateway closed the session (%s): %s%s", self.host, code, reason,
                            f" ({FINAL_CLOSES[code]})" if code in FINAL_CLOSES else "")
                return
            log.warning("%s: connection to the gateway ended (%s: %s): reconnecting", self.host, code, reason)
            self._reconnect()
            if self.close_code is not None:
                return

    def _serve_connection(self) -> tuple[int | None, str]:
        """Read the live WebSocket until its connection ends; (close code or None, why)."""
        ws = self._ws
        watched_at = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now - watched_at >= WATCH_INTERVAL_S:
                watched_at = now
                ended = self._check_liveness(now)
                if ended is not None:
                    with contextlib.suppress(Exception):
                        ws.close()
                    return None, ended
            try:
                text = ws.recv(timeout=WATCH_INTERVAL_S)
            except TimeoutError:
                continue
            except ConnectionClosed as exc:
                return _close_info(exc) if exc.rcvd is not None else (None, "connection lost")
            self._heard_at = time.monotonic()
            self._on_ws_message(text)
        return None, "closed by the client"

    def _check_liveness(self, now: float) -> str | None:
        """Why the live connection must be given up (silence, a new local address), or None."""
        if now - self._heard_at > self.silence_s:
            return f"nothing from the gateway for {now - self._heard_at:.1f} s"
        try:
            address = self._current_local_address()
        except OSError:  # no route to the gateway just now: the silence check decides
            return None
        if address != self._bound_host:
            return f"the local address changed from {self._bound_host} to {address}"
        return None

    def _reconnect(self) -> None:
        """Open a new connection with backoff, until one is welcomed, a final refusal, or ``close()``."""
        rng = random.Random()
        for attempt in itertools.count():
            if self._stop.wait(self.backoff.delay_s(attempt, rng.random())):
                return
            try:
                if self._current_local_address() != self._bound_host:
                    self._bind_udp()
                self._handshake(RECONNECT_OPEN_TIMEOUT_S)
            except AuthError as exc:
                self.close_code, self.close_reason = 4401, str(exc)
                log.warning("%s: reconnecting refused: %s (%s)", self.host, exc, FINAL_CLOSES[4401])
                return
            except ConnectionFailed as exc:
                if is_final(exc.code):
                    self.close_code, self.close_reason = exc.code, exc.reason
                    log.warning("%s: reconnecting refused (%s): %s", self.host, exc.code, exc.reason)
                    return
                log.debug("%s: reconnect attempt %d failed: %s", self.host, attempt + 1, exc)
                continue
            except (OSError, WireError) as exc:
                log.debug("%s: reconnect attempt %d failed: %s", self.host, attempt + 1, exc)
                continue
            self.stats.reconnects += 1
            log.info("%s: reconnected (attempt %d, protocol %d)", self.host, attempt + 1, self.protocol)
            with contextlib.suppress(OSError, ConnectionFailed):
                self._send_datagram(wire.HELLO, b"")
            if self.on_keyframe_request is not None:  # P-frames refer to frames the pipeline may never have seen
                self.on_keyframe_request("reconnected")
            return

    def _on_ws_message(self, text) -> None:
        device_ns = self.clock.now_ns()
        try:
            message = json.loads(text)
            kind = message["type"]
        except (ValueError, KeyError, TypeError):
            log.warning("%s: unreadable message from the gateway: %.100r", self.host, text)
            return
        try:
            if kind == "ping":
                self._ws_send({"type": "pong", "server_ns": message["server_ns"], "device_ns": device_ns})
                self.stats.pings_answered += 1
            elif kind == "keyframe_request":
                self.stats.keyframe_requests += 1
                if self.on_keyframe_request is not None:
                    self.on_keyframe_request(str(message.get("reason", "")))
            elif kind in _ANCHOR_MESSAGES and self.protocol >= ANCHOR_PROTOCOL:
                self._on_anchor_message(kind, message)
            elif self.on_message is not None:
                self.on_message(message)
        except ConnectionClosed:
            pass  # the next recv reports it
        except Exception:
            log.exception("%s: handling %s failed", self.host, kind)

    def _udp_loop(self) -> None:
        r = self.registration
        last_hello = time.monotonic()
        while not self._stop.is_set():
            if time.monotonic() - last_hello >= self.keepalive_s:
                last_hello = time.monotonic()
                try:
                    self._send_datagram(wire.HELLO, b"")
                except (OSError, ConnectionFailed):
                    pass
            sock = self._sock
            if sock is None:
                return
            try:
                data = sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:  # closed: by close(), or replaced by a socket on a new local address
                if self._stop.is_set():
                    return
                time.sleep(0.01)
                continue
            arrival_ns = self.clock.now_ns()
            key, replay = self._downlink
            try:
                datagram = key.decode(data, wire.DOWNLINK_TYPES)
                if datagram.session_id != r.session_id:
                    raise WireError(f"datagram for session {datagram.session_id}")
                replay.accept(datagram.seq)
                pose = bus_pb2.SelectedPose()
                pose.ParseFromString(datagram.body)
            except Exception as exc:  # WireError, AuthError, protobuf DecodeError: never the caller's problem
                self.stats.poses_rejected += 1
                log.debug("%s: datagram rejected: %s", self.host, exc)
                continue
            self._heard_at = time.monotonic()
            self._deliver(pose, arrival_ns)

    def _deliver(self, pose: bus_pb2.SelectedPose, arrival_ns: int) -> None:
        times = self._frame_times.get(int(pose.header.frame_seq))
        if times is not None:
            hops = list(pose.header.trace)
            at = next((i + 1 for i, h in enumerate(hops) if h.service == DEVICE_SERVICE and h.event == "capture"), 0)
            mine = [("sent", times.sent_ns)]
            if times.encoded_ns is not None:
                mine.insert(0, ("encoded", times.encoded_ns))
            inserted = [bus_pb2.Hop(service=DEVICE_SERVICE, event=e, stamp_ns=t, host=self.host) for e, t in mine]
            del pose.header.trace[:]
            pose.header.trace.extend(hops[:at] + inserted + hops[at:])
        pose.header.trace.add(service=DEVICE_SERVICE, event="pose_arrived", stamp_ns=arrival_ns, host=self.host)
        self.stats.poses_received += 1
        received = ReceivedPose(pose, arrival_ns)
        with self._state_lock:
            newest = self._newest_pose
            if newest is None or received.frame_seq >= newest.frame_seq:
                self._newest_pose = received
                self._alignment = Alignment(bool(pose.global_valid), int(pose.alignment_version),
                                            float(pose.global_error_m))
            valid = self._newest_valid_pose
            if received.pose_valid and (valid is None or received.frame_seq >= valid.frame_seq):
                self._newest_valid_pose = received
        if self.on_pose is not None:
            try:
                self.on_pose(received)
            except Exception:
                log.exception("%s: on_pose failed", self.host)
        else:
            self._poses.put(received)


_ANCHOR_MESSAGES = ("alignment", "anchor", "anchor_removed", "anchors_synced", "anchor_result")


def _close_info(exc: ConnectionClosed) -> tuple[int, str]:
    frame = exc.rcvd or exc.sent
    return (frame.code, frame.reason) if frame is not None else (1006, "connection lost")

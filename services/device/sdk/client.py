"""The device side of the gateway protocol (PROTOCOL.md): registration, WebSocket control, UDP frames and poses.

``DeviceClient`` is blocking and thread-based: ``connect()`` returns once the gateway welcomed the
session; a WebSocket thread answers clock pings (with the device clock) and forwards keyframe requests;
a UDP thread receives POSE datagrams (MAC and replay checked) and sends the HELLO keepalive.
``send_frame`` may be called from any one thread.

The device clock is injectable (``DeviceClock``: an offset and a drift over ``time.monotonic_ns``), so a
simulator can show the gateway estimating it.
"""

from __future__ import annotations

import base64
import json
import logging
import queue
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import httpx
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import connect as ws_connect

from arcoord.common import wire
from arcoord.common.errors import ArcoordError, AuthError, OrchestratorError, WireError
from arcoord.common.pb import bus_pb2

log = logging.getLogger(__name__)

DEVICE_SERVICE = "device"
KEEPALIVE_S = 2.0
MAX_WS_MESSAGE_BYTES = 65536
FRAME_TIMES_KEPT = 1024


class ConnectionFailed(ArcoordError):
    """The gateway cannot be reached, or closed the session (``code`` and ``reason`` say why)."""

    def __init__(self, message: str, code: int | None = None, reason: str = ""):
        super().__init__(message)
        self.code, self.reason = code, reason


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


# How long ``register`` waits for the orchestrator's reply: it answers once the device's services all report
# SERVING, which it allows up to its ARCOORD_START_TIMEOUT_S (60 s by default), plus a margin.
REGISTER_TIMEOUT_S = 90.0
REGISTER_CONNECT_TIMEOUT_S = 10.0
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
) -> dict:
    """Admit a device at the orchestrator (``POST {api_url}/v1/devices``); the reply dict for ``DeviceClient``.

    ``calibration``: a ``DeviceCalibration`` or its dict; ``engines``: a preset name (None: the
    orchestrator's default); ``video``: {width, height, rate_hz, codec} (default: the calibration's camera
    at its rate, H.264); ``admin_token``: the orchestrator's ARCOORD_ADMIN_TOKEN, sent as a bearer token
    (None or "": none sent, for an orchestrator whose API is open). The orchestrator replies once the
    device's services run, which takes seconds (up to its start timeout): ``timeout_s`` waits longer.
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
    headers = {"Authorization": f"Bearer {admin_token}"} if admin_token else {}
    url = api_url.rstrip("/") + "/v1/devices"
    timeout = httpx.Timeout(timeout_s, connect=min(timeout_s, REGISTER_CONNECT_TIMEOUT_S))
    try:
        response = httpx.post(url, json=body, headers=headers, timeout=timeout)
    except httpx.TimeoutException:
        raise OrchestratorError(f"the orchestrator at {url} did not answer within {timeout_s:.0f} s") from None
    except httpx.HTTPError as exc:
        raise OrchestratorError(f"cannot reach the orchestrator at {url}: {exc}") from None
    if response.status_code >= 400:
        raise OrchestratorError(
            f"registration of {space}/{device} refused ({response.status_code}): {_refusal(response, admin_token)}"
        )
    return response.json()


def unregister(api_url: str, space: str, device: str, admin_token: str | None = None, timeout_s: float = 30.0) -> None:
    """``DELETE /v1/devices/{space}/{device}``: the orchestrator stops the device's services."""
    url = f"{api_url.rstrip('/')}/v1/devices/{space}/{device}"
    headers = {"Authorization": f"Bearer {admin_token}"} if admin_token else {}
    try:
        response = httpx.delete(url, headers=headers, timeout=timeout_s)
    except httpx.HTTPError as exc:
        raise OrchestratorError(f"cannot reach the orchestrator at {url}: {exc}") from None
    if response.status_code >= 400:
        raise OrchestratorError(
            f"unregistering {space}/{device} refused ({response.status_code}): {_refusal(response, admin_token)}"
        )


def _refusal(response: httpx.Response, admin_token: str | None) -> str:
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
        given = "a wrong admin token" if admin_token else "no admin token"
        detail = f"{detail} (sent {given}: the orchestrator's ARCOORD_ADMIN_TOKEN is needed)"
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


@dataclass
class ClientStats:
    datagrams_sent: int = 0
    frames_sent: int = 0
    poses_received: int = 0
    poses_rejected: int = 0
    pings_answered: int = 0
    keyframe_requests: int = 0


class DeviceClient:
    """One device session at a gateway. Use as a context manager, or ``connect()`` then ``close()``.

    Poses go to ``on_pose(ReceivedPose)`` if given, else to a queue read by ``get_pose``;
    ``on_keyframe_request(reason)`` is called from the WebSocket thread (call the encoder's
    ``force_keyframe`` there); other gateway messages go to ``on_message(dict)``.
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
    ):
        self.registration = Registration.from_reply(registration)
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
        self._replay = wire.ReplayWindow()
        self._seq = 0
        self._send_lock = threading.Lock()
        self._ws_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ws = None
        self._sock: socket.socket | None = None
        self._gateway_addr = None

    # ------------------------------------------------------------------------------------------ lifecycle

    def connect(self, timeout_s: float = 10.0) -> DeviceClient:
        """Open the WebSocket (hello -> welcome), the UDP socket, and start the threads."""
        r = self.registration
        try:
            # entered as a context manager (what websockets asks for); left in close()
            self._ws = ws_connect(
                r.ws_url, open_timeout=timeout_s, max_size=MAX_WS_MESSAGE_BYTES, compression=None
            ).__enter__()
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise ConnectionFailed(f"cannot open the gateway WebSocket {r.ws_url}: {exc}") from None
        try:
            self._ws_send({"type": "hello", "token": r.token})
            welcome = json.loads(self._ws.recv(timeout=timeout_s))
        except ConnectionClosed as exc:
            self._ws = None
            code, reason = _close_info(exc)
            error = AuthError if code == 4401 else ConnectionFailed
            raise error(f"gateway closed the session ({code}): {reason}") from None
        except TimeoutError:
            self._ws.close()
            raise ConnectionFailed(f"no welcome from {r.ws_url} within {timeout_s} s") from None
        if welcome.get("type") != "welcome" or welcome.get("session_id") != r.session_id:
            self._ws.close()
            raise WireError(f"expected a welcome for session {r.session_id}, got {welcome!r:.200}")
        self.welcome = welcome
        self.host = self.registration.device or str(welcome.get("device") or self.host)
        # a session reconnecting continues its datagram numbers where the gateway says
        with self._send_lock:
            self._seq = max(self._seq, int(welcome.get("next_uplink_seq", 1)) - 1)
        self._replay.start_after(int(welcome.get("next_downlink_seq", 1)) - 1)
        if self.stream:
            self.send_stream(**self.stream)
        try:
            info = socket.getaddrinfo(r.udp_host, r.udp_port, type=socket.SOCK_DGRAM)[0]
        except OSError as exc:
            self._ws.close()
            raise ConnectionFailed(f"cannot resolve the gateway's UDP address {r.udp_host}: {exc}") from None
        self._gateway_addr = info[4]
        self._sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self._sock.bind(("::", 0) if info[0] == socket.AF_INET6 else ("0.0.0.0", 0))
        self._sock.settimeout(0.2)
        self._send_datagram(wire.HELLO, b"")
        for name, target in (("ws", self._ws_loop), ("udp", self._udp_loop)):
            thread = threading.Thread(target=target, name=f"device-{name}-{self.host}", daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # already gone
                pass
        for thread in self._threads:
            thread.join(5.0)
        self._threads = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None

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
        return self.welcome is not None and self.close_code is None and not self._stop.is_set()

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
        for body in bodies:
            self._send_datagram(wire.VIDEO, body)
        sent_ns = self.clock.now_ns()
        self._previous_imu = current
        self._frame_times[frame_seq] = FrameTimes(int(capture_stamp_ns), encoded_ns, sent_ns)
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
            self._seq += 1
            self._sock.sendto(wire.encode(type_, r.session_id, self._seq, body, r.session_key), self._gateway_addr)
            self.stats.datagrams_sent += 1

    def _ws_send(self, message: dict) -> None:
        with self._ws_lock:
            self._ws.send(json.dumps(message))

    # ------------------------------------------------------------------------------------------ receiving

    def get_pose(self, timeout_s: float | None = None) -> ReceivedPose | None:
        """The next pose (when no ``on_pose`` callback is set), None after ``timeout_s``."""
        try:
            return self._poses.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def _ws_loop(self) -> None:
        while not self._stop.is_set():
            try:
                text = self._ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed as exc:
                self.close_code, self.close_reason = _close_info(exc)
                if not self._stop.is_set():
                    log.warning("%s: gateway closed the session (%s): %s", self.host, *_close_info(exc))
                return
            device_ns = self.clock.now_ns()
            try:
                message = json.loads(text)
                kind = message["type"]
            except (ValueError, KeyError, TypeError):
                log.warning("%s: unreadable message from the gateway: %.100r", self.host, text)
                continue
            try:
                if kind == "ping":
                    self._ws_send({"type": "pong", "server_ns": message["server_ns"], "device_ns": device_ns})
                    self.stats.pings_answered += 1
                elif kind == "keyframe_request":
                    self.stats.keyframe_requests += 1
                    if self.on_keyframe_request is not None:
                        self.on_keyframe_request(str(message.get("reason", "")))
                elif self.on_message is not None:
                    self.on_message(message)
            except ConnectionClosed:
                continue  # the next recv reports it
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
            try:
                data = self._sock.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            arrival_ns = self.clock.now_ns()
            try:
                datagram = wire.decode(data, r.session_key, wire.DOWNLINK_TYPES)
                if datagram.session_id != r.session_id:
                    raise WireError(f"datagram for session {datagram.session_id}")
                self._replay.accept(datagram.seq)
                pose = bus_pb2.SelectedPose()
                pose.ParseFromString(datagram.body)
            except Exception as exc:  # WireError, AuthError, protobuf DecodeError: never the caller's problem
                self.stats.poses_rejected += 1
                log.debug("%s: datagram rejected: %s", self.host, exc)
                continue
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
        if self.on_pose is not None:
            try:
                self.on_pose(received)
            except Exception:
                log.exception("%s: on_pose failed", self.host)
        else:
            self._poses.put(received)


def _close_info(exc: ConnectionClosed) -> tuple[int, str]:
    frame = exc.rcvd or exc.sent
    return (frame.code, frame.reason) if frame is not None else (1006, "connection lost")

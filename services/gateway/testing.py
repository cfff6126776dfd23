"""Real parts for tests of the gateway and of what talks to it: a loopback bus, a running gateway, a
registration reply as the orchestrator gives it, a device written from PROTOCOL.md alone, and a stand-in for a
space's global map on the bus. Imported by the conftests and tests of the gateway, SDK and simulator.
"""

from __future__ import annotations

import base64
import contextlib
import json
import secrets
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterator

import numpy as np
import zenoh
from websockets.sync.client import connect as ws_connect

from arcoord.common import keys, wire
from arcoord.common.admission import AdmissionBoard
from arcoord.common.auth import connection_key, issue_session
from arcoord.common.bus import client_settings, open_session, router_settings
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.gateway.service import GatewayRunner
from arcoord.gateway.settings import GatewaySettings

TEST_SECRET = secrets.token_hex(32)  # random per test run, as the settings want a strong secret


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


_BOARDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # running gateway -> its stand-in admissions


@contextlib.contextmanager
def running_gateway(
    session: zenoh.Session, endpoint: str, admissions: bool = True, **overrides
) -> Iterator[GatewayRunner]:
    """A gateway, and (``admissions``) the orchestrator's ``AdmissionBoard`` on the same bus, which
    ``registration_reply`` admits its devices to (a test with a real orchestrator passes False)."""
    board = AdmissionBoard(session) if admissions else None
    runner = GatewayRunner(gateway_settings(endpoint, **overrides), session).start()
    if board is not None:
        _BOARDS[runner] = board
    try:
        yield runner
    finally:
        runner.stop()
        if board is not None:
            board.close()


class RestartableGateway:
    """Gateways one after another on the same ports and bus (``stop()``, ``start()``: a restart), admitting the
    devices of ``reply`` through one stand-in orchestrator; ``runner`` is the running one."""

    def __init__(self, session: zenoh.Session, endpoint: str):
        self.session, self.endpoint = session, endpoint
        self.udp_port, self.http_port = free_port("udp"), free_port()
        self.board = AdmissionBoard(session)
        self.runner: GatewayRunner | None = None
        self._running = None

    def start(self) -> GatewayRunner:
        self._running = running_gateway(self.session, self.endpoint, admissions=False, udp_port=self.udp_port,
                                        http_port=self.http_port)  # fmt: skip
        self.runner = self._running.__enter__()
        return self.runner

    def stop(self) -> None:
        """A clean stop: the WebSockets are closed with 1012."""
        running, self.runner, self._running = self._running, None, None
        if running is not None:
            running.__exit__(None, None, None)

    def reply(self, space: str, device: str) -> dict:
        return registration_reply(None, space, device, udp_port=self.udp_port, admissions=self.board,
                                  ws_url=f"ws://127.0.0.1:{self.http_port}/v1/ws")  # fmt: skip

    def __enter__(self) -> RestartableGateway:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        self.board.close()


def registration_reply(
    runner: GatewayRunner | None, space: str, device: str, ttl_s: float = 3600, secret: str = TEST_SECRET,
    udp_port: int = 0, ws_url: str = "", admissions: AdmissionBoard | None = None,
) -> dict:
    """The orchestrator's ``POST /v1/devices`` reply for a device at ``runner``'s gateway (or the given ports),
    admitted as the orchestrator does to ``admissions`` (by default the board ``running_gateway`` runs beside
    ``runner``): the device's other sessions are revoked."""
    grant = issue_session(secret, space, device, ttl_s)
    board = admissions or (_BOARDS.get(runner) if runner is not None else None)
    if board is not None:
        board.admit(space, device, grant.session_id, grant.expires_at)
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

    It never answers pings; ``control_messages`` and ``next_message`` read what else the gateway sends on the
    WebSocket. ``protocols``: the hello's (None: none, as a client before version 2). ``key`` is the session key;
    ``datagram_key`` what protects this connection's datagrams (version 3: sealed under the connection's key).
    """

    def __init__(self, reply: dict, protocols: list | None = None):
        self.reply = reply
        self.sid = reply["session_id"]
        self.key = base64.b64decode(reply["session_key"])
        self.addr = (reply["udp"]["host"], reply["udp"]["port"])
        self.ws = ws_connect(reply["ws_url"], max_size=None).__enter__()
        hello = {"type": "hello", "token": reply["token"]}
        if protocols is not None:
            hello["protocols"] = protocols
        self.ws.send(json.dumps(hello))
        self.welcome = json.loads(self.ws.recv(timeout=5))
        nonce = self.welcome.get("connection_nonce")
        self.datagram_key = (
            wire.DatagramKey(connection_key(self.key, base64.b64decode(nonce)), sealed=True) if nonce is not None
            else wire.DatagramKey(self.key)
        )
        self.skipped: list[dict] = []  # messages next_message read past
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.seq = 0

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def datagram(self, type_: int, body: bytes, seq: int | None = None, key=None) -> bytes:
        """One datagram under ``key``: a ``wire.DatagramKey``, bytes (MACed under them), None (``datagram_key``)."""
        return _datagram_key(key, self.datagram_key).encode(type_, self.sid, self.next_seq() if seq is None else seq,
                                                            body)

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

    def poses(self, timeout_s: float = 1.0, key=None) -> list:
        """POSE datagrams received within ``timeout_s``, which must open with ``key`` (as ``datagram``)."""
        deadline, poses = time.monotonic() + timeout_s, []
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(2048)
            except TimeoutError:
                continue
            datagram = _datagram_key(key, self.datagram_key).decode(data, wire.DOWNLINK_TYPES)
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

    def next_message(self, type_: str, timeout_s: float = 3.0, **match) -> dict:
        """The next WebSocket message of ``type_`` (with the given field values), looking first among those read
        past before (``skipped``); others go to ``skipped``."""
        for i, message in enumerate(self.skipped):
            if message["type"] == type_ and all(message.get(k) == v for k, v in match.items()):
                return self.skipped.pop(i)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                message = json.loads(self.ws.recv(timeout=max(0.01, deadline - time.monotonic())))
            except TimeoutError:
                break
            if message["type"] == type_ and all(message.get(k) == v for k, v in match.items()):
                return message
            if message["type"] != "ping":
                self.skipped.append(message)
        raise AssertionError(f"no {type_} message {match or ''} within {timeout_s} s (skipped {self.skipped!r:.300})")

    def send_json(self, message: dict) -> None:
        self.ws.send(json.dumps(message))

    def close(self) -> None:
        self.ws.close()
        self.sock.close()


def _datagram_key(key, default: wire.DatagramKey) -> wire.DatagramKey:
    if key is None:
        return default
    return key if isinstance(key, wire.DatagramKey) else wire.DatagramKey(bytes(key))


class UdpTap:
    """A UDP hop between one device and the gateway keeping a copy of every datagram, both ways: what anyone on
    the path captures. The device sends to ``port``; poses come back through it."""

    def __init__(self, gateway_addr: tuple[str, int]):
        self.gateway_addr = gateway_addr
        self.captured: list[bytes] = []
        self.captured_downlink: list[bytes] = []
        self._device_addr = None
        self._near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the device's side
        self._near.bind(("127.0.0.1", 0))
        self._far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the gateway's side
        self._far.bind(("127.0.0.1", 0))
        self.port = self._near.getsockname()[1]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="udp-tap", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import selectors

        with selectors.DefaultSelector() as selector:
            selector.register(self._near, selectors.EVENT_READ)
            selector.register(self._far, selectors.EVENT_READ)
            while not self._stop.is_set():
                for event, _ in selector.select(0.1):
                    try:
                        data, addr = event.fileobj.recvfrom(2048)
                        if event.fileobj is self._near:
                            with self._lock:
                                self.captured.append(data)
                            self._device_addr = addr
                            self._far.sendto(data, self.gateway_addr)
                        elif self._device_addr is not None:
                            with self._lock:
                                self.captured_downlink.append(data)
                            self._near.sendto(data, self._device_addr)
                    except OSError:  # ICMP unreachable of a gateway that is down, or the tap closing
                        continue

    def uplink(self) -> list[bytes]:
        with self._lock:
            return list(self.captured)

    def downlink(self) -> list[bytes]:
        with self._lock:
            return list(self.captured_downlink)

    def registration(self, reply: dict) -> dict:
        """``reply`` with the device sending its datagrams through the tap."""
        return {**reply, "udp": {"host": "127.0.0.1", "port": self.port}}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._near.close()
        self._far.close()


class StandInGlobalMap:
    """Stands for one space's global map on the bus, following its documented bus contract (PROTOCOL.md,
    section 8.7); the real global map is tested against the same contract in its own tests.

    * every live anchor is PUT on ``keys.anchor(space, id)`` when hosted, updated or moved, and its key DELETEd
      (attachment ``b"deleted"`` or ``b"expired"``) when it goes;
    * a query on ``keys.anchors(space)`` gets one reply per live anchor;
    * a query on ``keys.anchor_request(space, device)`` with an ``AnchorRequest`` gets one ``AnchorReply``.

    A device's frame is placed in the space by ``place(device, frame_seq, T_global_cam)``; HOST at a frame not
    placed is NOT_PLACED. ``hold = True`` keeps queries unanswered until ``release()`` (a busy or absent map).
    ``requests`` records each request with the device its key named.
    """

    def __init__(self, session: zenoh.Session, space: str, max_anchors: int = 100, max_ttl_s: float = 3600.0):
        self.session, self.space = session, space
        self.max_anchors, self.max_ttl_s = max_anchors, max_ttl_s
        self.anchors: dict[str, bus_pb2.Anchor] = {}
        self.placements: dict[tuple[str, int], np.ndarray] = {}
        self.requests: list[tuple[str, bus_pb2.AnchorRequest]] = []
        self.hold = False
        self.held: list = []
        self._made = 0
        self._lock = threading.RLock()
        self._queryables = [
            session.declare_queryable(keys.anchors(space), self._on_snapshot_query),
            session.declare_queryable(keys.anchor_requests(space), self._on_request_query),
        ]
        time.sleep(0.2)  # let the declarations reach the router

    def close(self) -> None:
        self.release(answer=False)
        for queryable in self._queryables:
            queryable.undeclare()

    def __enter__(self) -> StandInGlobalMap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # what the map does by itself (the admin API, an optimisation, time)

    def place(self, device: str, frame_seq: int, T_global_cam: np.ndarray) -> None:
        with self._lock:
            self.placements[(device, int(frame_seq))] = np.asarray(T_global_cam, dtype=float)

    def host(self, anchor_id: str, T_global_anchor: np.ndarray, payload: bytes = b"", attributes=None,
             created_by: str = "") -> bus_pb2.Anchor:
        with self._lock:
            anchor = bus_pb2.Anchor(space=self.space, anchor_id=anchor_id, created_by=created_by, payload=payload,
                                    version=1, etag=f"{anchor_id}-1", updated_unix_ms=int(time.time() * 1000))
            anchor.attributes.update(attributes or {})
            set_pose(anchor.T_global_anchor, T_global_anchor)
            self.anchors[anchor_id] = anchor
        self._publish(anchor)
        return anchor

    def move(self, anchor_id: str, T_global_anchor: np.ndarray) -> bus_pb2.Anchor:
        with self._lock:
            anchor = self.anchors[anchor_id]
            set_pose(anchor.T_global_anchor, T_global_anchor)
            self._bump(anchor)
        self._publish(anchor)
        return anchor

    def remove(self, anchor_id: str, reason: str = "deleted") -> None:
        with self._lock:
            del self.anchors[anchor_id]
        self.session.delete(keys.anchor(self.space, anchor_id), attachment=reason.encode())

    def release(self, answer: bool = True) -> None:
        """Answer (or, ``answer=False``, drop unanswered) every query held so far."""
        with self._lock:
            held, self.held = self.held, []
        for query, handle in held:
            if answer:
                handle(query)
            query.drop()

    # the bus side

    def _publish(self, anchor: bus_pb2.Anchor) -> None:
        self.session.put(keys.anchor(self.space, anchor.anchor_id), anchor.SerializeToString())

    def _bump(self, anchor: bus_pb2.Anchor) -> None:
        anchor.version += 1
        anchor.etag = f"{anchor.anchor_id}-{anchor.version}"
        anchor.updated_unix_ms = int(time.time() * 1000)

    def _on_snapshot_query(self, query: zenoh.Query) -> None:
        self._maybe_hold(query, self._answer_snapshot)

    def _on_request_query(self, query: zenoh.Query) -> None:
        self._maybe_hold(query, self._answer_request)

    def _maybe_hold(self, query, handle) -> None:
        with self._lock:
            if self.hold:
                self.held.append((query, handle))
                return
        handle(query)

    def _answer_snapshot(self, query: zenoh.Query) -> None:
        with self._lock:
            live = list(self.anchors.values())
        for anchor in live:
            query.reply(keys.anchor(self.space, anchor.anchor_id), anchor.SerializeToString())

    def _answer_request(self, query: zenoh.Query) -> None:
        request = bus_pb2.AnchorRequest.FromString(query.payload.to_bytes() if query.payload is not None else b"")
        device = str(query.key_expr).rsplit("/", 1)[1]
        with self._lock:
            self.requests.append((device, request))
            reply, published, deleted = self._handle(device, request)
        for anchor in published:
            self._publish(anchor)
        for anchor_id in deleted:
            self.session.delete(keys.anchor(self.space, anchor_id), attachment=b"deleted")
        query.reply(query.key_expr, reply.SerializeToString())

    def _handle(self, device: str, request: bus_pb2.AnchorRequest):
        """(reply, anchors to PUT, ids to DELETE) of one request, under the lock."""
        if (request.space, request.device) != (self.space, device):
            return _refused(bus_pb2.ANCHOR_STATUS_INVALID, "the request names another space or device than its key")
        if request.ttl_s > self.max_ttl_s:
            return _refused(bus_pb2.ANCHOR_STATUS_INVALID, f"ttl_s over this space's maximum of {self.max_ttl_s:g} s")
        anchor = self.anchors.get(request.anchor_id)
        op = request.op
        if op == bus_pb2.ANCHOR_OP_LIST:
            return bus_pb2.AnchorReply(anchors=list(self.anchors.values())), [], []
        if op == bus_pb2.ANCHOR_OP_HOST:
            if anchor is not None:
                return _refused(bus_pb2.ANCHOR_STATUS_CONFLICT, f"anchor {request.anchor_id!r} exists")
            if len(self.anchors) >= self.max_anchors:
                return _refused(bus_pb2.ANCHOR_STATUS_QUOTA, f"the space holds {self.max_anchors} anchors")
            T_global_cam = self.placements.get((device, request.frame_seq))
            if T_global_cam is None:
                return _refused(bus_pb2.ANCHOR_STATUS_NOT_PLACED, f"frame {request.frame_seq} of {device} not placed")
            if not request.anchor_id:
                self._made += 1
            anchor = bus_pb2.Anchor(space=self.space, anchor_id=request.anchor_id or f"made-{self._made}",
                                    created_by=device, payload=request.payload, version=0)
            anchor.attributes.update(request.attributes)
            set_pose(anchor.T_global_anchor, T_global_cam @ pose_matrix(request.T_cam_anchor))
            self._bump(anchor)
            if request.ttl_s:
                anchor.expires_unix_ms = anchor.updated_unix_ms + int(request.ttl_s * 1000)
            self.anchors[anchor.anchor_id] = anchor
            return bus_pb2.AnchorReply(anchors=[anchor]), [anchor], []
        if anchor is None:
            return _refused(bus_pb2.ANCHOR_STATUS_NOT_FOUND, f"no anchor {request.anchor_id!r}")
        if request.if_match and request.if_match != anchor.etag:
            return _refused(bus_pb2.ANCHOR_STATUS_CONFLICT, f"etag is {anchor.etag!r}, not {request.if_match!r}")
        if op == bus_pb2.ANCHOR_OP_RESOLVE:
            return bus_pb2.AnchorReply(anchors=[anchor]), [], []
        if op == bus_pb2.ANCHOR_OP_DELETE:
            del self.anchors[anchor.anchor_id]
            return bus_pb2.AnchorReply(), [], [anchor.anchor_id]
        if request.HasField("T_cam_anchor"):
            T_global_cam = self.placements.get((device, request.frame_seq))
            if T_global_cam is None:
                return _refused(bus_pb2.ANCHOR_STATUS_NOT_PLACED, f"frame {request.frame_seq} of {device} not placed")
            set_pose(anchor.T_global_anchor, T_global_cam @ pose_matrix(request.T_cam_anchor))
        if request.HasField("payload"):
            anchor.payload = request.payload
        if request.replace_attributes:
            anchor.attributes.clear()
        anchor.attributes.update(request.attributes)
        self._bump(anchor)
        if request.ttl_s:
            anchor.expires_unix_ms = anchor.updated_unix_ms + int(request.ttl_s * 1000)
        return bus_pb2.AnchorReply(anchors=[anchor]), [anchor], []


def _refused(status: int, message: str):
    return bus_pb2.AnchorReply(status=status, message=message), [], []


def publish_selected_pose(session: zenoh.Session, space: str, device: str, frame_seq: int,
                          T_local_cam: np.ndarray | None = None, T_global_cam: np.ndarray | None = None,
                          alignment_version: int = 0, global_error_m: float = 0.0) -> bus_pb2.SelectedPose:
    """Publish a selector's pose of a device's frame (valid when ``T_local_cam`` is given, aligned with
    ``T_global_cam``), as the selector does on ``keys.selected_pose``."""
    pose = bus_pb2.SelectedPose(source="test", pose_valid=T_local_cam is not None,
                                global_valid=T_global_cam is not None, alignment_version=alignment_version,
                                global_error_m=global_error_m)
    pose.header.space, pose.header.device, pose.header.frame_seq = space, device, frame_seq
    if T_local_cam is not None:
        set_pose(pose.T_local_cam, T_local_cam)
    if T_global_cam is not None:
        set_pose(pose.T_global_cam, T_global_cam)
    session.put(keys.selected_pose(space, device), pose.SerializeToString())
    return pose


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


@contextlib.contextmanager
def global_maps(bus) -> Iterator[Callable[..., StandInGlobalMap]]:
    """A maker of ``StandInGlobalMap(bus, space, ...)`` stand-ins; every one made is closed on exit."""
    made: list[StandInGlobalMap] = []

    def make(space: str, **kwargs) -> StandInGlobalMap:
        made.append(StandInGlobalMap(bus, space, **kwargs))
        return made[-1]

    try:
        yield make
    finally:
        for m in made:
            m.close()

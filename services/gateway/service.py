"""The gateway's module wrapper: device sessions, the UDP endpoint, bus publishing and the pose downlink.

Everything runs on one asyncio loop (the WebSocket server of ``app.py``, the UDP endpoint, session
state); Zenoh callbacks arrive on Zenoh's threads and are handed to the loop with
``call_soon_threadsafe``. Per device and authenticated datagram: replay check, reassembly, then
``ImuBatch`` (new samples) before ``VideoPacket`` on that device's keys. Poses and keyframe requests
from the bus go to their own device only (looked up by the space and device of their key).

Protocol version 2 adds the space's anchors and the device's alignment: every anchor PUT and DELETE of a
space (one subscription for all) goes to that space's version 2 devices only; a device's anchor requests
become Zenoh queries to its space's global map, on a key naming the session's space and device, whose
answers Zenoh's callback threads hand back to the loop (nothing waits on the loop).

A token is admitted only while it is its device's current registration: each hello asks the orchestrator
(a Zenoh query of the device's admission key), and the orchestrator's announcements on those keys close, at
once, every session of a device unregistered or registered again (``arcoord.common.admission``).

``main(settings, session)`` runs it until SIGTERM/SIGINT; ``GatewayRunner`` runs it in a thread of
another process (tests, ``arcoord up``).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import signal
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import uvicorn
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from arcoord.common import admission, keys, wire
from arcoord.common.auth import Claims, TokenRejected, connection_key, new_connection_nonce, session_key, verify_token
from arcoord.common.bus import parse, realtime_publisher
from arcoord.common.clock import ClockModel
from arcoord.common.errors import ArcoordError, AuthError, BusError, KeyExprError, WireError
from arcoord.common.net import bind_socket
from arcoord.common.pb import bus_pb2
from arcoord.common.ratelimit import TokenBucket
from arcoord.common.telemetry import RateLimitedLog, setup_logging, stamp, start_metrics
from arcoord.common.tls import uvicorn_options
from arcoord.gateway import anchors
from arcoord.gateway.outbox import Outbox
from arcoord.gateway.protocol import ANCHOR_PROTOCOL, CONNECTION_KEY_PROTOCOL, AlignmentState, ControlRefused
from arcoord.gateway.settings import GatewaySettings

log = logging.getLogger(__name__)

SERVICE = "gateway"
DEVICE_SERVICE = "device"
OUTBOX_SIZE = 64  # control messages queued for one device's WebSocket; more are dropped (and counted)
REQUEST_GRACE_S = 1.0  # after its timeout, a query Zenoh never reported the end of is answered "unavailable"
UDP_RECEIVE_BUFFER_BYTES = 8 << 20  # asked for; the kernel caps it at net.core.rmem_max
KEYFRAME_REQUEST_INTERVAL_NS = 500_000_000  # after a lost frame, ask for an IDR at most this often

_per_device = ["space", "device"]
DATAGRAMS_RECEIVED = Counter("arcoord_gateway_datagrams_received_total", "UDP datagrams received (all)")
DATAGRAMS_REJECTED = Counter(
    "arcoord_gateway_datagrams_rejected_total", "UDP datagrams rejected, by reason", ["reason"]
)
FRAMES_REASSEMBLED = Counter("arcoord_gateway_frames_reassembled_total", "Access units completed", _per_device)
FRAMES_LOST = Counter("arcoord_gateway_frames_lost_total", "Access units dropped incomplete", _per_device)
FRAGMENTS_LOST = Counter("arcoord_gateway_fragments_lost_total", "Uplink datagrams that never came", _per_device)
IMU_PUBLISHED = Counter("arcoord_gateway_imu_samples_published_total", "IMU samples published", _per_device)
POSES_SENT = Counter("arcoord_gateway_poses_sent_total", "POSE datagrams sent", _per_device)
POSES_DROPPED = Counter(
    "arcoord_gateway_poses_dropped_total",
    "Poses not sent, by reason (no_session: the device is not connected to this gateway)",
    ["reason"],
)
POSE_LATENCY = Histogram(
    "arcoord_gateway_pose_latency_seconds",
    "Capture of a frame (the device's stamp on the gateway clock, by the clock model) to its pose being sent",
    _per_device,
    buckets=(0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0),
)
POSE_TRACES_SHORTENED = Counter(
    "arcoord_gateway_pose_traces_shortened_total", "Poses whose trace was cut to fit a datagram", _per_device
)
KEYFRAME_REQUESTS = Counter(
    "arcoord_gateway_keyframe_requests_sent_total", "Keyframe requests sent to devices", _per_device
)
WS_REJECTED = Counter("arcoord_gateway_ws_messages_rejected_total", "WebSocket messages rejected", ["reason"])
WS_MESSAGES_DROPPED = Counter(
    "arcoord_gateway_ws_messages_dropped_total",
    "Messages to devices not sent, by reason (too_large: over the message limit; not_json: NaN or infinity)",
    ["reason"],
)
TOKENS_REJECTED = Counter("arcoord_gateway_tokens_rejected_total", "Tokens rejected, by reason", ["reason"])
CONTROL_DROPPED = Counter(
    "arcoord_gateway_control_messages_dropped_total", "Control messages dropped (device outbox full)", _per_device
)
RATE_LIMITED = Counter(
    "arcoord_gateway_rate_limited_total",
    "A device's authenticated datagrams and control messages over its session's rate limit, dropped, by kind",
    ["space", "device", "kind"],
)
SESSIONS = Gauge("arcoord_gateway_sessions", "Devices connected")
DETACHED_SESSIONS = Gauge(
    "arcoord_gateway_detached_sessions", "Sessions kept without a connection (replay state, until the token expires)"
)
SESSIONS_REVOKED = Counter(
    "arcoord_gateway_sessions_revoked_total",
    "Sessions closed or forgotten because their device was unregistered or registered again",
)
ADMISSIONS_DROPPED = Counter(
    "arcoord_gateway_admissions_dropped_total", "Admission records from the bus not usable (malformed)"
)
SESSIONS_EVICTED = Counter(
    "arcoord_gateway_detached_sessions_evicted_total",
    "Detached sessions forgotten before their token expired: the oldest, beyond ARCOORD_MAX_DETACHED_SESSIONS",
)
CLOCK_OFFSET = Gauge("arcoord_gateway_clock_offset_ns", "Device minus gateway clock", _per_device)
CLOCK_DRIFT = Gauge("arcoord_gateway_clock_drift_ppm", "Device clock drift against the gateway's", _per_device)
CLOCK_RTT = Gauge("arcoord_gateway_clock_rtt_ns", "Smallest ping round trip kept", _per_device)
_CLOCK_GAUGES = (CLOCK_OFFSET, CLOCK_DRIFT, CLOCK_RTT)
ANCHORS_FORWARDED = Counter(
    "arcoord_gateway_anchors_forwarded_total",
    "Anchor messages sent to devices, by kind (anchor: hosted, updated or moved; anchor_removed)", ["space", "kind"],
)
ANCHORS_DROPPED = Counter(
    "arcoord_gateway_anchors_dropped_total", "Anchors from the bus not shown to devices, by reason", ["reason"]
)
ANCHOR_REQUESTS = Counter(
    "arcoord_gateway_anchor_requests_total", "Devices' anchor requests answered, by op and status", ["op", "status"]
)
ANCHOR_REQUESTS_REFUSED = Counter(
    "arcoord_gateway_anchor_requests_refused_total",
    "Anchor requests answered without asking the global map, by reason (invalid, busy) and the field at fault",
    ["reason", "field"],
)
ANCHOR_REQUEST_LATENCY = Histogram(
    "arcoord_gateway_anchor_request_seconds", "An anchor request's query to the global map, sent to answered", ["op"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0),
)


class UnknownSession(AuthError):
    reason = "unknown_session"


class AdmissionUnavailable(AuthError):
    """No orchestrator answered whether a token's session is its device's current one (close 1013)."""

    reason = "admission_unavailable"


# Announced sessions remembered: needed only between a hello's query and its attach, so the oldest may go.
MAX_ADMISSIONS_KEPT = 65536


@dataclass
class DeviceSession:
    """One device's state, kept per session id for the token's lifetime (so reconnects keep replay state).

    ``key``, ``replay`` and ``down_seq`` are the live connection's datagram state: the session key's, which
    a version 1 or 2 connection continues (MACed), or a version 3 connection's own (sealed), fresh with every
    connection.
    """

    claims: Claims
    session_key: bytes
    clock: ClockModel
    key: wire.DatagramKey | None = None
    nonce: bytes = b""  # the version 3 connection's (told in its welcome); b"" for older versions
    replay: wire.ReplayWindow = field(default_factory=wire.ReplayWindow)
    reassembler: wire.Reassembler = field(default_factory=wire.Reassembler)
    addr: tuple | None = None  # the device's UDP address: where the last authenticated datagram came from
    down_seq: int = 0
    stream: dict = field(default_factory=dict)  # width, height, rate_hz of the device's "stream" message
    outbox: Outbox | None = None  # messages to the device's WebSocket, None while detached
    protocol: int = 1  # the version the connection's hello negotiated
    connection: int = 0  # which WebSocket connection owns it (a newer one replaces an older)
    attached_at: float = 0.0
    pings: dict[int, None] = field(default_factory=dict)  # server_ns of recent pings (ordered)
    last_keyframe_request_ns: int = 0
    legacy: tuple | None = None  # (replay, down_seq) of the session key while a version 3 connection is live
    # Per session, not per connection: reconnecting does not refill them.
    datagram_bucket: TokenBucket | None = None
    control_bucket: TokenBucket | None = None
    publishers: tuple = ()
    alignment: AlignmentState = field(default_factory=AlignmentState)  # as the device's newest pose says
    newest_frame_seq: int = -1  # of the poses of this connection (a new connection may restart its frame numbers)
    requests: dict[str, PendingRequest] = field(default_factory=dict)  # outstanding anchor requests by request_id
    # While the late-join snapshot of anchors runs: ids the live stream told of since, which the snapshot
    # (possibly older) must not overwrite; None otherwise.
    live_anchor_ids: set[str] | None = None

    @property
    def space(self) -> str:
        return self.claims.space

    @property
    def device(self) -> str:
        return self.claims.device

    @property
    def sid(self) -> int:
        return self.claims.sid

    @property
    def attached(self) -> bool:
        return self.outbox is not None

    def send(self, message: dict) -> bool:
        """Queue a control message for the device's WebSocket; False if detached or its outbox is full."""
        if self.outbox is None:
            return False
        try:
            self.outbox.put_nowait(message)
            return True
        except asyncio.QueueFull:
            CONTROL_DROPPED.labels(self.space, self.device).inc()
            return False

    def send_state(self, key: str, message: dict) -> bool:
        """Queue the newest state of ``key`` (an anchor, the alignment); False if detached."""
        if self.outbox is None:
            return False
        self.outbox.put_state(key, message)
        return True

    def send_result(self, message: dict) -> bool:
        if self.outbox is None:
            return False
        self.outbox.put_result(message)
        return True


@dataclass
class _Snapshot:
    """The late-join snapshot of a space's anchors one query gathers: filled on its Zenoh thread, then read."""

    space: str
    anchors: dict[str, tuple[int, dict]] = field(default_factory=dict)  # id -> (version, its anchor message)
    answered: bool = True  # False: no global map on the bus, a timeout or an error reply (Zenoh's thread sets it)


@dataclass
class PendingRequest:
    """An anchor request sent to the global map and not answered yet."""

    request_id: str
    op: int
    connection: int  # the WebSocket connection it came on: a later one does not get its answer
    sent_at: float  # time.monotonic()


class Gateway:
    """Sessions, UDP and the bus; ``app.create_app(gateway)`` adds the WebSocket and HTTP side."""

    def __init__(self, settings: GatewaySettings, session: zenoh.Session):
        self.settings = settings
        self.bus = session
        self._sessions: dict[int, DeviceSession] = {}
        self._detached: OrderedDict[int, None] = OrderedDict()  # sids of the detached sessions, oldest first
        # (space, device) -> the session id the orchestrator last announced (0: not registered), newest last
        self._announced: OrderedDict[tuple[str, str], int] = OrderedDict()
        self._by_device: dict[tuple[str, str], DeviceSession] = {}
        self._by_space: dict[str, dict[str, DeviceSession]] = {}  # the attached sessions of each space, by device
        self._connections = 0
        self._bad = RateLimitedLog(log)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._subscribers: list = []
        self.udp_port = 0

    # ------------------------------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Bind the UDP endpoint and subscribe to every device's poses and keyframe requests."""
        self._loop = asyncio.get_running_loop()
        sock = _bind(socket.SOCK_DGRAM, self.settings.host, self.settings.udp_port)
        self._transport, _ = await self._loop.create_datagram_endpoint(lambda: _UdpProtocol(self), sock=sock)
        self.udp_port = sock.getsockname()[1]
        self._subscribers = [
            self.bus.declare_subscriber(keys.ALL_SELECTED_POSES, self._on_pose_sample),
            self.bus.declare_subscriber(keys.ALL_KEYFRAME_REQUESTS, self._on_keyframe_request_sample),
            self.bus.declare_subscriber(keys.ALL_ANCHORS, self._on_anchor_sample),
            self.bus.declare_subscriber(keys.ALL_ADMISSIONS, self._on_admission_sample),
        ]
        log.info("gateway: UDP on %s:%d", self.settings.host, self.udp_port)

    def close(self) -> None:
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except zenoh.ZError:
                pass
        self._subscribers = []
        for session in list(self._sessions.values()):
            self._release(session)
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def public_host(self) -> str:
        return self.settings.public_host or self.settings.host

    @property
    def devices_connected(self) -> int:
        return len(self._by_device)

    def session(self, sid: int) -> DeviceSession | None:
        return self._sessions.get(sid)

    def device_session(self, space: str, device: str) -> DeviceSession | None:
        """The attached session of a device, if any."""
        return self._by_device.get((space, device))

    # ------------------------------------------------------------------------------------------ WebSocket side

    def authenticate(self, token) -> Claims:
        """The token's claims; ``TokenRejected`` (counted by reason) if it does not verify."""
        try:
            return verify_token(self.settings.token_secret, token)
        except TokenRejected as exc:
            TOKENS_REJECTED.labels(exc.reason).inc()
            raise

    async def check_admission(self, claims: Claims) -> None:
        """Return if ``claims`` are of their device's current registration, as the orchestrator answers;
        ``TokenRejected("revoked")`` if not, ``AdmissionUnavailable`` if no orchestrator answers."""
        space, device = claims.space, claims.device
        answered = asyncio.get_running_loop().create_future()
        replies: list = []

        def end() -> None:  # a Zenoh thread, once the query is over
            self._call_soon(lambda: answered.done() or answered.set_result(None))

        timeout_s = self.settings.admission_timeout_s
        try:
            self.bus.get(  # every answer (by default Zenoh keeps one reply per key)
                keys.admission(space, device), zenoh.handlers.Callback(replies.append, end), timeout=timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            await asyncio.wait_for(answered, timeout_s + REQUEST_GRACE_S)
        except (zenoh.ZError, TimeoutError) as exc:
            raise AdmissionUnavailable(f"the admission query of {space}/{device} failed: {exc}") from None
        current = set()
        for reply in replies:
            if reply.ok is not None:
                try:
                    current.add(admission.decode(reply.ok).session_id)
                except BusError as exc:
                    ADMISSIONS_DROPPED.inc()
                    self._bad.warning("admission:malformed", "admission reply dropped: %s", exc)
        if not current:
            raise AdmissionUnavailable(f"no orchestrator answered whether {space}/{device} is registered")
        # An announcement newer than the answer may have come meanwhile (the attach follows without a wait).
        announced = self._announced.get((space, device), claims.sid)
        if claims.sid not in current or announced != claims.sid:
            TOKENS_REJECTED.labels("revoked").inc()
            raise TokenRejected("revoked", "token revoked: its device was unregistered or registered again")

    def _on_admission_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread
        try:
            record = admission.decode(sample)
        except BusError as exc:
            ADMISSIONS_DROPPED.inc()
            self._bad.warning("admission:malformed", "admission on %s dropped: %s", sample.key_expr, exc)
            return
        self._call_soon(self._admission_changed, record.space, record.device, record.session_id)

    def _admission_changed(self, space: str, device: str, session_id: int) -> None:
        """The orchestrator announced the device's current session (0: none): every other one of it goes."""
        self._announced[(space, device)] = session_id
        self._announced.move_to_end((space, device))
        while len(self._announced) > MAX_ADMISSIONS_KEPT:
            self._announced.popitem(last=False)
        stale = [s for s in self._sessions.values() if (s.space, s.device) == (space, device) and s.sid != session_id]
        for session in stale:
            if session.attached:
                session.send({"type": "_close", "code": 4401, "reason": "token revoked: the device was "
                              "unregistered or registered again"})
                self._release(session)
            del self._sessions[session.sid]
            self._detached.pop(session.sid, None)
            SESSIONS_REVOKED.inc()
            log.info("device %s/%s: session %d revoked by the orchestrator", space, device, session.sid)
        DETACHED_SESSIONS.set(len(self._detached))

    def attach(self, claims: Claims, protocol: int = 1) -> tuple[DeviceSession, int]:
        """Make ``claims``' session live for a new WebSocket connection speaking ``protocol``; (session, connection id).

        An older connection of the same session or device is told to close (4409).
        """
        self._prune()
        self._connections += 1
        connection = self._connections
        old = self._by_device.get((claims.space, claims.device))
        if old is not None:
            old.send({"type": "_close", "code": 4409, "reason": "replaced by a newer connection"})
            self._release(old)
        session = self._sessions.get(claims.sid)
        if session is None or (session.space, session.device) != (claims.space, claims.device):
            s = self.settings
            session = DeviceSession(
                claims, session_key(s.token_secret, claims.sid), ClockModel(window_ns=int(s.clock_window_s * 1e9)),
                datagram_bucket=TokenBucket(s.datagram_rate_hz, s.datagram_burst),
                control_bucket=TokenBucket(s.control_rate_hz, s.control_burst),
            )
            if old is not None:  # the same device's pipeline goes on: its placement in the space too
                session.alignment = old.alignment
            self._sessions[claims.sid] = session
        else:
            if session.attached:
                session.send({"type": "_close", "code": 4409, "reason": "replaced by a newer connection"})
                self._release(session)
            # A new connection may restart its frame numbers; its datagrams continue after the welcome's
            # next_uplink_seq, so the replay window (kept) still refuses everything sent before.
            session.reassembler = wire.Reassembler()
        self._detached.pop(claims.sid, None)
        DETACHED_SESSIONS.set(len(self._detached))
        _key_connection(session, protocol)
        session.claims = claims
        session.outbox = Outbox(OUTBOX_SIZE)
        session.protocol = protocol
        session.requests = {}
        session.live_anchor_ids = None
        session.newest_frame_seq = -1
        session.connection = connection
        session.attached_at = time.monotonic()
        session.pings = {}
        session.publishers = (
            realtime_publisher(self.bus, keys.imu(claims.space, claims.device), lossless=True),
            realtime_publisher(self.bus, keys.video(claims.space, claims.device)),
        )
        self._by_device[(claims.space, claims.device)] = session
        self._by_space.setdefault(claims.space, {})[claims.device] = session
        SESSIONS.set(len(self._by_device))
        log.info("device %s/%s connected (session %d, protocol %d)", claims.space, claims.device, claims.sid, protocol)
        return session, connection

    def detach(self, session: DeviceSession, connection: int) -> None:
        """The WebSocket ``connection`` of ``session`` ended (nothing if a newer one took over)."""
        if session.connection == connection and session.attached:
            self._release(session)
            log.info("device %s/%s disconnected (session %d)", session.space, session.device, session.sid)

    def _release(self, session: DeviceSession) -> None:
        session.outbox = None
        session.requests = {}
        session.live_anchor_ids = None
        # A detached session takes no datagrams and a new connection starts reassembly afresh: its partial
        # frames (up to ~15 MB) go now, its replay state stays for the token's lifetime.
        session.reassembler = wire.Reassembler()
        if self._sessions.get(session.sid) is session:
            self._detached[session.sid] = None
            self._detached.move_to_end(session.sid)
            self._evict_detached()
        for publisher in session.publishers:
            try:
                publisher.undeclare()
            except zenoh.ZError:
                pass
        session.publishers = ()
        if self._by_device.get((session.space, session.device)) is session:
            del self._by_device[(session.space, session.device)]
            devices = self._by_space.get(session.space, {})
            devices.pop(session.device, None)
            if not devices:
                self._by_space.pop(session.space, None)
            for gauge in _CLOCK_GAUGES:
                try:
                    gauge.remove(session.space, session.device)
                except KeyError:
                    pass
        SESSIONS.set(len(self._by_device))

    def _prune(self) -> None:
        now = time.time()
        for sid in [s for s, v in self._sessions.items() if not v.attached and v.claims.expires_at < now]:
            del self._sessions[sid]
            self._detached.pop(sid, None)
        DETACHED_SESSIONS.set(len(self._detached))

    def _evict_detached(self) -> None:
        """Forget the oldest detached sessions beyond the cap (a reconnect of one starts a fresh session)."""
        while len(self._detached) > self.settings.max_detached_sessions:
            sid, _ = self._detached.popitem(last=False)
            evicted = self._sessions.pop(sid)
            SESSIONS_EVICTED.inc()
            self._bad.warning(
                "session_evicted", "session %d of %s/%s forgotten: over %d detached sessions", sid, evicted.space,
                evicted.device, self.settings.max_detached_sessions,
            )
        DETACHED_SESSIONS.set(len(self._detached))

    def allow_control(self, session: DeviceSession, received_ns: int) -> bool:
        """Whether a control message of ``session`` is within its rate limit (else counted, logged: drop it)."""
        if session.control_bucket.take(received_ns / 1e9):
            return True
        WS_REJECTED.labels("rate_limited").inc()
        self._rate_limited(session, "control", self.settings.control_rate_hz, self.settings.control_burst)
        return False

    def _rate_limited(self, session: DeviceSession, kind: str, rate_hz: float, burst: int) -> None:
        RATE_LIMITED.labels(session.space, session.device, kind).inc()
        self._bad.warning(
            f"rate_limited:{kind}:{session.space}/{session.device}", "%s/%s: %s dropped: over its rate limit "
            "(%g a second, bursts of %d)", session.space, session.device, kind, rate_hz, burst,
        )

    def on_control(self, session: DeviceSession, message: dict, received_ns: int) -> None:
        """A control message of a live session (a JSON object with a string ``type``); ``WireError`` when it is
        refused (``ControlRefused`` says why; any other is an invalid message)."""
        kind = message["type"]
        if kind == "pong":
            self.on_pong(session, message, received_ns)
        elif kind == "stream":
            self.on_stream(session, message)
        elif kind == "hello":
            raise ControlRefused("unexpected", "hello after the session started")
        elif kind in anchors.REQUEST_OPS and session.protocol >= ANCHOR_PROTOCOL:
            self.on_anchor_request(session, message)
        else:
            raise ControlRefused("unknown_type", f"unknown message type {kind!r}")

    def on_stream(self, session: DeviceSession, message: dict) -> None:
        try:
            width, height = int(message["width"]), int(message["height"])
            rate_hz = float(message.get("rate_hz", 0.0))
        except (KeyError, TypeError, ValueError, OverflowError):  # OverflowError: a JSON integer beyond a double
            raise WireError("stream message needs integer width and height (and a number rate_hz)") from None
        if not (0 < width <= 8192 and 0 < height <= 8192 and 0 <= rate_hz <= 1000):
            raise WireError(f"stream {width}x{height} at {rate_hz} Hz is out of range")
        session.stream = {"width": width, "height": height, "rate_hz": rate_hz}

    def ping_sent(self, session: DeviceSession, server_ns: int) -> None:
        session.pings[server_ns] = None
        while len(session.pings) > 32:
            session.pings.pop(next(iter(session.pings)))

    def on_pong(self, session: DeviceSession, message: dict, received_ns: int) -> None:
        server_ns, device_ns = message.get("server_ns"), message.get("device_ns")
        if not isinstance(server_ns, int) or not isinstance(device_ns, int) or isinstance(device_ns, bool):
            raise WireError("pong needs integer server_ns and device_ns")
        if server_ns not in session.pings:
            raise WireError(f"pong for server_ns {server_ns}, which was not pinged (or answered already)")
        del session.pings[server_ns]
        clock = session.clock
        clock.add(server_ns, device_ns, received_ns)
        CLOCK_OFFSET.labels(session.space, session.device).set(clock.offset_ns)
        CLOCK_DRIFT.labels(session.space, session.device).set(clock.drift_ppm)
        CLOCK_RTT.labels(session.space, session.device).set(clock.rtt_ns)

    def ping_interval_s(self, session: DeviceSession) -> float:
        fast = time.monotonic() - session.attached_at < self.settings.ping_fast_period_s
        return self.settings.ping_fast_interval_s if fast else self.settings.ping_interval_s

    # ------------------------------------------------------------------------------------------ anchors (v2)

    def sync_anchors(self, session: DeviceSession) -> None:
        """Send a version 2 device every live anchor of its space, then ``anchors_synced`` (the late-join snapshot)."""
        session.live_anchor_ids = set()
        snapshot = _Snapshot(session.space)
        querier = self.bus.declare_querier(
            keys.anchors(session.space), consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.settings.anchor_request_timeout_s,
        )
        end = functools.partial(self._snapshot_end, session, session.connection, snapshot, querier)
        try:
            querier.get(zenoh.handlers.Callback(functools.partial(self._snapshot_reply, snapshot), end))
        except zenoh.ZError as exc:
            self._bad.warning(f"anchors_query:{session.space}", "space %s: anchor snapshot query failed: %s",
                              session.space, exc)
            snapshot.answered = False
            self._snapshot_done(session, session.connection, snapshot, querier)

    def _snapshot_end(self, session: DeviceSession, connection: int, snapshot: _Snapshot, querier) -> None:
        # Whether a global map is on the bus tells an empty space from no map; it is known by the query's end
        # (right after declaring the querier, the router may not have said yet).
        if not snapshot.anchors and not querier.matching_status.matching:
            snapshot.answered = False
        self._call_soon(self._snapshot_done, session, connection, snapshot, querier)

    def _snapshot_reply(self, snapshot: _Snapshot, reply: zenoh.Reply) -> None:  # one Zenoh thread per query
        if reply.ok is None:
            snapshot.answered = False  # Zenoh's timeout, or the global map's error
            return
        try:
            anchor_id, anchor = self._anchor_of(reply.ok, snapshot.space)
        except (KeyExprError, BusError) as exc:
            ANCHORS_DROPPED.labels("malformed").inc()
            self._bad.warning("anchor:malformed", "anchor snapshot reply on %s dropped: %s", reply.ok.key_expr, exc)
            return
        held = snapshot.anchors.get(anchor_id)
        if held is None or anchor.version > held[0]:  # more than one global map answered
            snapshot.anchors[anchor_id] = (anchor.version, anchors.anchor_message(anchor, anchor_id))

    def _snapshot_done(self, session: DeviceSession, connection: int, snapshot: _Snapshot, querier) -> None:
        with contextlib.suppress(zenoh.ZError):
            querier.undeclare()
        if session.connection != connection or not session.attached:
            return
        for anchor_id, (_, message) in snapshot.anchors.items():
            if anchor_id not in session.live_anchor_ids:
                session.send_state(f"anchor/{anchor_id}", message)
        session.live_anchor_ids = None
        session.send_state("anchors_synced", anchors.synced_message(len(snapshot.anchors), snapshot.answered))
        if not snapshot.answered:
            self._bad.warning(f"anchors_unanswered:{session.space}", "space %s: no global map answered the anchor "
                              "snapshot query (none running, or none within %g s)", session.space,
                              self.settings.anchor_request_timeout_s)

    def _anchor_of(self, sample: zenoh.Sample, space: str) -> tuple[str, bus_pb2.Anchor]:
        key_space, topic, anchor_id = keys.parse_map_key(str(sample.key_expr))
        if key_space != space or topic != "anchors":
            raise KeyExprError(f"{sample.key_expr} is not an anchor key of space {space!r}")
        anchor = parse(bus_pb2.Anchor, sample)
        return anchors.checked_anchor(anchor, space, anchor_id), anchor

    def _on_anchor_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread
        try:
            space, _, anchor_id = keys.parse_map_key(str(sample.key_expr))
            if sample.kind == zenoh.SampleKind.DELETE:
                keys.check_id(anchor_id, "anchor")
                attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
                message = anchors.removed_message(anchor_id, anchors.removal_reason(attachment))
            else:
                anchor_id, anchor = self._anchor_of(sample, space)
                message = anchors.anchor_message(anchor, anchor_id)
        except (KeyExprError, BusError) as exc:
            ANCHORS_DROPPED.labels("malformed").inc()
            self._bad.warning("anchor:malformed", "anchor on %s dropped: %s", sample.key_expr, exc)
            return
        self._call_soon(self._forward_anchor, space, anchor_id, message)

    def _forward_anchor(self, space: str, anchor_id: str, message: dict) -> None:
        """To every version 2 device of ``space``: the anchor's newest state (the key's space, nobody else's)."""
        for session in self._by_space.get(space, {}).values():
            if session.protocol < ANCHOR_PROTOCOL:
                continue
            if session.live_anchor_ids is not None:
                session.live_anchor_ids.add(anchor_id)
            session.send_state(f"anchor/{anchor_id}", message)

    def on_anchor_request(self, session: DeviceSession, message: dict) -> None:
        """Check a version 2 device's ``anchor_*`` message and query the global map; the answer comes back later.

        An invalid one is answered at once and raises ``InvalidAnchorRequest`` (the caller counts it).
        """
        op = anchors.REQUEST_OPS.get(message.get("type"), bus_pb2.ANCHOR_OP_UNSPECIFIED)
        try:
            request_id, request = anchors.parse_request(message, session.space, session.device)
            if request_id in session.requests:  # answered with no id: the outstanding one's answer is still to come
                raise anchors.InvalidAnchorRequest("request_id", f"{request_id!r} is already outstanding")
        except anchors.InvalidAnchorRequest as exc:
            ANCHOR_REQUESTS_REFUSED.labels("invalid", exc.field.split(".")[0]).inc()
            self._answer(session, op, [anchors.result_message(exc.request_id, anchors.INVALID, str(exc))])
            raise
        if len(session.requests) >= self.settings.max_outstanding_anchor_requests:
            ANCHOR_REQUESTS_REFUSED.labels(anchors.BUSY, "").inc()
            busy = f"{self.settings.max_outstanding_anchor_requests} requests outstanding"
            self._answer(session, op, [anchors.result_message(request_id, anchors.BUSY, busy)])
            return
        pending = PendingRequest(request_id, op, session.connection, time.monotonic())
        session.requests[request_id] = pending
        replies: list = []  # as in sync_anchors
        done = functools.partial(self._call_soon, self._request_done, session, pending, replies)
        timeout_s = self.settings.anchor_request_timeout_s
        try:
            self.bus.get(
                keys.anchor_request(session.space, session.device), zenoh.handlers.Callback(replies.append, done),
                payload=request.SerializeToString(), timeout=timeout_s,
            )
        except zenoh.ZError as exc:
            del session.requests[request_id]
            self._bad.warning("anchor_request:bus", "anchor request of %s/%s not sent: %s", session.space,
                              session.device, exc)
            self._answer(session, op, [anchors.result_message(request_id, anchors.UNAVAILABLE, f"bus: {exc}")])
            return
        self._loop.call_later(timeout_s + REQUEST_GRACE_S, self._request_done, session, pending, None)

    def _request_done(self, session: DeviceSession, pending: PendingRequest, replies: list | None) -> None:
        if session.requests.get(pending.request_id) is not pending:
            return  # answered already (the grace timer after Zenoh's end, or the end after the timer)
        del session.requests[pending.request_id]
        ANCHOR_REQUEST_LATENCY.labels(anchors.OP_NAMES[pending.op]).observe(time.monotonic() - pending.sent_at)
        results = self._results_of(session, pending, replies or [])
        self._answer(session, pending.op, results, deliver=session.connection == pending.connection)

    def _results_of(self, session: DeviceSession, pending: PendingRequest, replies: list) -> list[dict]:
        request_id = pending.request_id
        answer = next((r.ok for r in replies if r.ok is not None), None)
        if answer is None:
            error = next((r.err for r in replies if r.err is not None), None)
            text = error.payload.to_bytes()[:100].decode("utf-8", "replace") if error is not None else ""
            timeout_s = self.settings.anchor_request_timeout_s
            if error is not None and text != "Timeout":  # Zenoh's own error reply on a timeout says just that
                why = f"the space's global map failed: {text}"
            elif error is None and time.monotonic() - pending.sent_at < timeout_s:
                why = f"no global map of space {session.space!r} is running"
            else:
                why = f"the space's global map did not answer within {timeout_s:g} s"
            return [anchors.result_message(request_id, anchors.UNAVAILABLE, why)]
        try:
            reply = parse(bus_pb2.AnchorReply, answer)
            _, results = anchors.reply_results(
                request_id, pending.op, reply, session.space, self.settings.max_ws_message_bytes
            )
        except BusError as exc:
            self._bad.warning(f"anchor_reply:{session.space}", "anchor reply on %s unusable: %s", answer.key_expr, exc)
            return [anchors.result_message(request_id, anchors.UNAVAILABLE, "the global map's answer was unusable")]
        return results

    def _answer(self, session: DeviceSession, op: int, results: list[dict], deliver: bool = True) -> None:
        ANCHOR_REQUESTS.labels(anchors.OP_NAMES.get(op, "unknown"), results[0]["status"]).inc()
        for result in results if deliver else ():
            session.send_result(result)

    # ------------------------------------------------------------------------------------------ UDP uplink

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        arrival_ns = time.monotonic_ns()
        DATAGRAMS_RECEIVED.inc()
        session = None
        try:
            datagram = wire.peek(data, wire.UPLINK_TYPES)
            session = self._sessions.get(datagram.session_id)
            if session is None or not session.attached:
                raise UnknownSession(f"session {datagram.session_id} is not connected")
            datagram = session.key.decode(data, wire.UPLINK_TYPES)  # version 3: the body decrypted
            session.replay.accept(datagram.seq)
            # After the tag and the window: forged or replayed datagrams cannot spend an honest device's tokens.
            if not session.datagram_bucket.take(arrival_ns / 1e9):
                self._count_losses(session, session.reassembler.note_seq, datagram.seq)  # rate limited, not lost
                DATAGRAMS_REJECTED.labels("rate_limited").inc()
                self._rate_limited(session, "datagram", self.settings.datagram_rate_hz, self.settings.datagram_burst)
                return
            session.addr = addr
            if datagram.type == wire.HELLO:
                self._count_losses(session, session.reassembler.note_seq, datagram.seq)
            else:
                fragment = wire.decode_video_body(datagram.body)
                events = self._count_losses(session, session.reassembler.add, datagram.seq, fragment, arrival_ns)
                for event in events:
                    self._act(session, event, arrival_ns)
        except (WireError, AuthError) as exc:
            reason = getattr(exc, "reason", "malformed")
            DATAGRAMS_REJECTED.labels(reason).inc()
            who = f"{session.space}/{session.device}" if session is not None else f"{addr[0]}:{addr[1]}"
            self._bad.warning(f"{reason}:{who}", "datagram from %s rejected (%s): %s", who, reason, exc)
        except Exception:  # a bug must not stop the endpoint for every other device
            DATAGRAMS_REJECTED.labels("internal").inc()
            if self._bad.warning(f"internal:{addr[0]}", "datagram from %s:%s failed", *addr[:2]):
                log.exception("datagram handling failed")

    def _count_losses(self, session: DeviceSession, call, *args):
        before = session.reassembler.stats.fragments_lost
        result = call(*args)
        lost = session.reassembler.stats.fragments_lost - before
        if lost:
            FRAGMENTS_LOST.labels(session.space, session.device).inc(lost)
        return result

    def _header(self, session: DeviceSession, frame_seq: int, capture_ns: int) -> bus_pb2.Header:
        header = bus_pb2.Header(
            space=session.space, device=session.device, frame_seq=frame_seq, capture_stamp_ns=capture_ns,
            capture_server_ns=session.clock.to_server(capture_ns) if session.clock.ready else 0,
        )
        hop = header.trace.add()
        hop.service, hop.event, hop.stamp_ns, hop.host = DEVICE_SERVICE, "capture", capture_ns, session.device
        return header

    def _act(self, session: DeviceSession, event, arrival_ns: int) -> None:
        imu_publisher, video_publisher = session.publishers
        if isinstance(event, wire.ImuReleased):
            batch = bus_pb2.ImuBatch(header=self._header(session, event.frame_seq, event.capture_stamp_ns))
            stamp(batch.header, SERVICE, "received", arrival_ns)
            for s in event.samples.tolist():
                sample = batch.samples.add(stamp_ns=s[0])
                sample.gyro_rad_s.x, sample.gyro_rad_s.y, sample.gyro_rad_s.z = s[1]
                sample.accel_m_s2.x, sample.accel_m_s2.y, sample.accel_m_s2.z = s[2]
            stamp(batch.header, SERVICE, "published")
            imu_publisher.put(batch.SerializeToString())
            IMU_PUBLISHED.labels(session.space, session.device).inc(len(event.samples))
        elif isinstance(event, wire.FrameCompleted):
            packet = bus_pb2.VideoPacket(
                header=self._header(session, event.frame_seq, event.capture_stamp_ns),
                codec=bus_pb2.CODEC_H264, access_unit=event.access_unit, keyframe=event.keyframe,
                width=session.stream.get("width", 0), height=session.stream.get("height", 0),
            )
            stamp(packet.header, SERVICE, "received", event.first_arrival_ns)
            stamp(packet.header, SERVICE, "reassembled")
            stamp(packet.header, SERVICE, "published")
            video_publisher.put(packet.SerializeToString())
            FRAMES_REASSEMBLED.labels(session.space, session.device).inc()
            if event.keyframe:
                session.last_keyframe_request_ns = 0
        elif isinstance(event, wire.FrameDropped):
            FRAMES_LOST.labels(session.space, session.device).inc()
            self._bad.warning(
                f"frame_lost:{session.space}/{session.device}", "%s/%s: frame %d lost (%s, %d of %d fragments)",
                session.space, session.device, event.frame_seq, event.reason, event.fragments_received,
                event.fragments,
            )
            now = time.monotonic_ns()
            if now - session.last_keyframe_request_ns > KEYFRAME_REQUEST_INTERVAL_NS:
                session.last_keyframe_request_ns = now
                self._request_keyframe(session, "frame_lost", event.frame_seq)

    def _request_keyframe(self, session: DeviceSession, reason: str, frame_seq: int = 0) -> None:
        if session.send({"type": "keyframe_request", "reason": reason, "frame_seq": frame_seq}):
            KEYFRAME_REQUESTS.labels(session.space, session.device).inc()

    # ------------------------------------------------------------------------------------------ downlink

    def _on_pose_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread
        received_ns = time.monotonic_ns()
        try:
            space, device, rest = keys.parse_device_key(str(sample.key_expr))
            pose = parse(bus_pb2.SelectedPose, sample)
        except (KeyExprError, BusError) as exc:
            POSES_DROPPED.labels("malformed").inc()
            self._bad.warning("pose:malformed", "pose on %s dropped: %s", sample.key_expr, exc)
            return
        if rest != "pose":
            return
        self._call_soon(self._send_pose, space, device, pose, received_ns)

    def _on_keyframe_request_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread
        try:
            space, device, _ = keys.parse_device_key(str(sample.key_expr))
            request = parse(bus_pb2.KeyframeRequest, sample)
        except (KeyExprError, BusError) as exc:
            self._bad.warning("keyframe_request:malformed", "keyframe request on %s dropped: %s", sample.key_expr, exc)
            return
        self._call_soon(self._forward_keyframe_request, space, device, request)

    def _call_soon(self, callback, *args) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(callback, *args)
        except RuntimeError:  # the loop closed meanwhile
            pass

    def _forward_keyframe_request(self, space: str, device: str, request: bus_pb2.KeyframeRequest) -> None:
        session = self._by_device.get((space, device))
        if session is not None:
            self._request_keyframe(session, request.reason or "requested", request.header.frame_seq)

    def _send_pose(self, space: str, device: str, pose: bus_pb2.SelectedPose, received_ns: int) -> None:
        session = self._by_device.get((space, device))
        if session is None:
            POSES_DROPPED.labels("no_session").inc()
            return
        if pose.header.device and (pose.header.space, pose.header.device) != (space, device):
            POSES_DROPPED.labels("mismatch").inc()
            self._bad.warning(
                f"pose_mismatch:{space}/{device}", "pose for %s/%s on %s/%s's key dropped",
                pose.header.space, pose.header.device, space, device,
            )
            return
        if pose.header.frame_seq >= session.newest_frame_seq:  # the newest frame's pose, as the SDK shows anchors by
            session.newest_frame_seq = pose.header.frame_seq
            self._note_alignment(session, AlignmentState.of_pose(pose))
        if session.addr is None or self._transport is None:
            POSES_DROPPED.labels("no_address").inc()
            return
        stamp(pose.header, SERVICE, "pose_received", received_ns)
        sent_ns = stamp(pose.header, SERVICE, "pose_sent")
        body = pose.SerializeToString()
        if len(body) > wire.BODY_ROOM:
            body = _shortened(pose)
            POSE_TRACES_SHORTENED.labels(space, device).inc()
        session.down_seq += 1
        try:
            datagram = session.key.encode(wire.POSE, session.sid, session.down_seq, body)
        except WireError as exc:
            POSES_DROPPED.labels("too_large").inc()
            self._bad.warning(f"pose_too_large:{space}/{device}", "%s/%s: pose dropped: %s", space, device, exc)
            return
        capture_ns = pose.header.capture_server_ns  # 0: the clock model had no estimate yet at the capture
        if capture_ns and sent_ns >= capture_ns:  # (earlier would be a clock model error: not a latency)
            POSE_LATENCY.labels(space, device).observe((sent_ns - capture_ns) / 1e9)  # before the device can see it
        self._transport.sendto(datagram, session.addr)
        POSES_SENT.labels(space, device).inc()

    def _note_alignment(self, session: DeviceSession, state: AlignmentState) -> None:
        """Keep the device's alignment as its poses say; tell a version 2 device when it changes."""
        changed = state.differs(session.alignment)
        session.alignment = state
        if changed and session.protocol >= ANCHOR_PROTOCOL:
            session.send_state("alignment", state.message())


def _key_connection(session: DeviceSession, protocol: int) -> None:
    """The datagram state of a new connection speaking ``protocol`` (``session.protocol``: the previous one's).

    Version 3 numbers its datagrams from 1 and seals them under a key of its own, so nothing sent on an earlier
    connection, or to a gateway since restarted (which knew none of its counters), opens. Older versions continue
    the session key's MACed counters, kept aside meanwhile.
    """
    if session.legacy is None or session.protocol < CONNECTION_KEY_PROTOCOL:
        session.legacy = (session.replay, session.down_seq)
    if protocol >= CONNECTION_KEY_PROTOCOL:
        session.nonce = new_connection_nonce()
        session.key = wire.DatagramKey(connection_key(session.session_key, session.nonce), sealed=True)
        session.replay, session.down_seq = wire.ReplayWindow(), 0
    else:
        session.nonce, session.key = b"", wire.DatagramKey(session.session_key)
        session.replay, session.down_seq = session.legacy


def _shortened(pose: bus_pb2.SelectedPose) -> bytes:
    """The pose with a trace that fits a datagram: hosts left out, then only the device's and gateway's hops."""
    room = wire.BODY_ROOM
    short = bus_pb2.SelectedPose()
    short.CopyFrom(pose)
    for hop in short.header.trace:
        hop.host = ""
    body = short.SerializeToString()
    if len(body) <= room:
        return body
    kept = [h for h in short.header.trace if h.service in (DEVICE_SERVICE, SERVICE)]
    del short.header.trace[:]
    short.header.trace.extend(kept)
    return short.SerializeToString()


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, gateway: Gateway):
        self.gateway = gateway

    def datagram_received(self, data: bytes, addr) -> None:
        self.gateway.datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable after a device left
        log.debug("UDP error: %s", exc)


def _bind(kind: int, host: str, port: int) -> socket.socket:
    try:
        sock = bind_socket(kind, host, port)
    except OSError as exc:
        what = "UDP" if kind == socket.SOCK_DGRAM else "HTTP"
        raise ArcoordError(f"gateway: cannot bind {what} {host}:{port}: {exc}") from None
    if kind == socket.SOCK_DGRAM:  # a keyframe is a burst of ~100 datagrams per device: room for many devices' bursts
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
    else:  # accepted connections inherit it: a clock ping behind two small messages is not held for a delayed ACK
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setblocking(False)
    return sock


# ---------------------------------------------------------------------------------------------- running


class GatewayRunner:
    """The gateway on its own asyncio loop in a thread: ``start()`` returns once both ports accept.

    Ports 0 in the settings are replaced by free ones: read ``udp_port``, ``http_port``, ``ws_url``.
    """

    def __init__(self, settings: GatewaySettings, session: zenoh.Session):
        self.settings = settings
        self.session = session
        self.gateway: Gateway | None = None
        self.udp_port = 0
        self.http_port = 0
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: uvicorn.Server | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None

    @property
    def ws_url(self) -> str:
        scheme = "wss" if self.settings.tls else "ws"
        return f"{scheme}://{_url_host(self.settings.public_host or self.settings.host)}:{self.http_port}/v1/ws"

    @property
    def http_url(self) -> str:
        scheme = "https" if self.settings.tls else "http"
        return f"{scheme}://{_url_host(self.settings.public_host or self.settings.host)}:{self.http_port}"

    def start(self, timeout_s: float = 15.0) -> GatewayRunner:
        self._thread = threading.Thread(target=self._run, name="gateway", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout_s):
            self.stop()
            raise ArcoordError(f"gateway did not start within {timeout_s} s")
        if self._error is not None:
            self._thread.join(timeout_s)
            raise self._error if isinstance(self._error, ArcoordError) else ArcoordError(
                f"gateway failed to start: {self._error}"
            )
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # reported to start(); the thread ends
            if not self._started.is_set():
                self._error = exc
            else:
                log.exception("gateway stopped on an error")
        finally:
            self._started.set()

    async def _serve(self) -> None:
        from arcoord.gateway.app import create_app  # app imports this module

        self._loop = asyncio.get_running_loop()
        gateway = Gateway(self.settings, self.session)
        http_sock = _bind(socket.SOCK_STREAM, self.settings.host, self.settings.http_port)
        try:
            await gateway.start()
            config = uvicorn.Config(
                create_app(gateway), log_config=None, access_log=False, lifespan="off", ws="websockets-sansio",
                ws_max_size=self.settings.max_ws_message_bytes, timeout_graceful_shutdown=3,
                log_level="debug" if self.settings.log_level == "DEBUG" else "warning",
                **uvicorn_options(self.settings.tls_cert, self.settings.tls_key),
            )
            server = uvicorn.Server(config)
            self._server = server
            serving = asyncio.create_task(server.serve(sockets=[http_sock]))
            while not server.started and not serving.done():
                await asyncio.sleep(0.01)
            if serving.done():
                serving.result()
                raise ArcoordError("gateway HTTP server ended at start-up")
            self.gateway, self.udp_port, self.http_port = gateway, gateway.udp_port, http_sock.getsockname()[1]
            log.info("gateway: HTTP and WebSocket on %s:%d", self.settings.host, self.http_port)
            self._started.set()
            await serving
        finally:
            gateway.close()
            http_sock.close()

    def stop(self, timeout_s: float = 10.0) -> None:
        loop, server = self._loop, self._server
        if loop is not None and server is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(setattr, server, "should_exit", True)
            except RuntimeError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("gateway thread did not stop within %.0f s", timeout_s)

    def __enter__(self) -> GatewayRunner:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def main(settings: GatewaySettings, session: zenoh.Session) -> None:
    """Run the gateway until SIGTERM or SIGINT."""
    setup_logging(settings.log_level)
    start_metrics(settings.metrics_port, settings.host)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    runner = GatewayRunner(settings, session).start()
    log.info("gateway ready: UDP %d, WebSocket %s", runner.udp_port, runner.ws_url)
    try:
        while not stop.wait(0.5):
            if runner._thread is not None and not runner._thread.is_alive():
                raise ArcoordError("gateway stopped unexpectedly (see the log)")
    finally:
        runner.stop()

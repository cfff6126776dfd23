"""Zenoh sessions opened from settings, and the publishing and decoding helpers every service uses.

Sessions are context managers (``with open_session(settings.bus) as session:``). A local stack runs
one process in router mode (``open_router``) that every other process reaches as a client.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Iterator

import zenoh

from arcoord.common.bustls import tls_entries
from arcoord.common.errors import BusError
from arcoord.common.settings import BusSettings

log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
CALLBACK_THREAD_JOIN_S = 2.0  # after close, at most this long for the session's callback threads to end


def config_entries(bus: BusSettings, extra: dict[str, object] | None = None) -> dict[str, object]:
    """The Zenoh configuration for ``bus`` as entries (configuration path -> value): mode, endpoints, scouting,
    shared memory, TLS; then ``extra`` (e.g. a router's ``access_control``)."""
    entries: dict[str, object] = {
        "mode": bus.mode,
        "connect/endpoints": bus.connect_endpoints,  # a router too: a tenant's router links up to the shared one
        "listen/endpoints": bus.listen_endpoints,
    }
    if bus.mode == "peer" and bus.connect_endpoints:
        # a peer told where the router is fails at start when it cannot reach it, as a client does,
        # rather than running alone and never meeting the services it should talk to
        entries["connect/exit_on_failure"] = True
        entries["connect/timeout_ms"] = 10000
    entries["scouting/multicast/enabled"] = bus.multicast_scouting
    entries["transport/shared_memory/enabled"] = bus.shared_memory
    entries["transport/link/tx/queue/size/interactive_high"] = bus.tx_queue_batches
    if bus.tls:
        entries.update(tls_entries(bus.tls_ca, bus.tls_cert, bus.tls_key))
    return {**entries, **(extra or {})}


def nested(entries: dict[str, object]) -> dict:
    """``entries`` as one nested object, the shape of a Zenoh configuration file (``zenohd -c``)."""
    out: dict = {}
    for path, value in entries.items():
        *parents, leaf = path.split("/")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def zenoh_config(bus: BusSettings, extra: dict[str, object] | None = None) -> zenoh.Config:
    """``config_entries`` as a ``zenoh.Config``."""
    conf = zenoh.Config()
    for path, value in config_entries(bus, extra).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


@contextlib.contextmanager
def open_session(bus: BusSettings, extra: dict[str, object] | None = None) -> Iterator[zenoh.Session]:
    """An open Zenoh session for ``bus`` (and ``extra``, see ``zenoh_config``), closed on exit (and its
    callback threads ended, see below)."""
    before = {t.ident for t in threading.enumerate()}
    try:
        session = zenoh.open(zenoh_config(bus, extra))
    except zenoh.ZError as exc:
        raise BusError(f"cannot open a Zenoh {bus.mode} session ({bus.connect or bus.listen}): {exc}") from None
    try:
        yield session
    finally:
        session.close()
        _join_callback_threads(before)


def _join_callback_threads(before: set, timeout_s: float = CALLBACK_THREAD_JOIN_S) -> None:
    """Wait for the daemon threads zenoh started for Python callbacks since ``before`` to end.

    A callback passed to ``declare_subscriber`` runs on a Python thread of zenoh's ("... (pyo3-closure)"),
    a daemon when the subscriber was declared on a daemon thread (the gateway's event loop). Closing the
    session ends them, but not at once: one still running when the interpreter finalizes aborts the
    whole process ("FATAL: exception not rethrown", exit -6, seen on SIGTERM under load). The interpreter
    joins the others itself.
    """
    deadline = time.monotonic() + timeout_s
    for thread in threading.enumerate():
        if thread.daemon and thread.ident not in before and "pyo3-closure" in thread.name:
            thread.join(max(0.0, deadline - time.monotonic()))


def router_settings(listen: str = DEFAULT_ROUTER_ENDPOINT, connect: str = "", **fields) -> BusSettings:
    """Settings of a router listening on ``listen`` (the in-process one of a local stack, or a tenant's router
    that links to the shared one at ``connect``); ``fields`` are further ``BusSettings`` (``tls_ca``...)."""
    return BusSettings(mode="router", listen=listen, connect=connect, **fields)


def client_settings(connect: str = DEFAULT_ROUTER_ENDPOINT, **fields) -> BusSettings:
    return BusSettings(mode="client", connect=connect, **fields)


def open_router(listen: str = DEFAULT_ROUTER_ENDPOINT, extra: dict[str, object] | None = None, **fields):
    """``open_session`` for a router listening on ``listen`` (``fields``, ``extra``: see ``router_settings``,
    ``zenoh_config``)."""
    return open_session(router_settings(listen, **fields), extra)


def realtime_publisher(session: zenoh.Session, key: str, lossless: bool = False) -> zenoh.Publisher:
    """A publisher for per-frame data: sent at once (express), dropped rather than queued when congested.

    ``lossless`` blocks instead of dropping, for small streams whose every sample counts (IMU: an
    inertial engine integrates all of them).
    """
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.INTERACTIVE_HIGH,
        express=True,
    )


def reliable_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for what must not be dropped (alignments, anchors, control): blocks when congested."""
    return session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_HIGH
    )


def parse(message_type, sample: zenoh.Sample):
    """``sample``'s payload parsed as ``message_type`` (a protobuf class); ``BusError`` if it is not one."""
    message = message_type()
    try:
        message.ParseFromString(sample.payload.to_bytes())
    except Exception as exc:  # protobuf raises DecodeError, or others on truncated input
        raise BusError(f"{sample.key_expr}: not a {message_type.__name__} ({type(exc).__name__})") from None
    return message

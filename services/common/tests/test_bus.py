"""The bus layer on a real Zenoh: a router and client sessions, and two loopback peers, scouting off."""

from __future__ import annotations

import threading
import time

import pytest

from arcoord.common import keys
from arcoord.common.bus import open_session, parse, realtime_publisher, reliable_publisher
from arcoord.common.errors import BusError
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.settings import BusSettings
from arcoord.common.telemetry import hop_stamp, stamp


def _collect(session, key, count, timeout_s=5.0):
    received, done = [], threading.Event()

    def on_sample(sample):
        received.append(sample)
        if len(received) >= count:
            done.set()

    subscriber = session.declare_subscriber(key, on_sample)
    return subscriber, received, done


def test_clients_of_a_router_exchange_protobuf_payloads_with_trace(bus_client):
    with open_session(bus_client) as a, open_session(bus_client) as b:
        sub, received, done = _collect(b, keys.engine_poses("lab", "phone1"), 3)
        publisher = realtime_publisher(a, keys.engine_pose("lab", "phone1", "orbslam3"))
        other = realtime_publisher(a, keys.engine_pose("lab", "phone2", "orbslam3"))
        time.sleep(0.3)  # declarations propagate through the router
        for seq in range(3):
            pose = bus_pb2.EnginePose(engine="orbslam3", map_epoch=2)
            pose.header.device, pose.header.frame_seq = "phone1", seq
            stamp(pose.header, "engine:orbslam3", "published")
            other.put(bus_pb2.EnginePose(engine="orbslam3").SerializeToString())  # another device: not received
            publisher.put(pose.SerializeToString())
        assert done.wait(5.0)
        time.sleep(0.1)
        messages = [parse(bus_pb2.EnginePose, s) for s in received]
        assert [m.header.frame_seq for m in messages] == [0, 1, 2]
        assert all(m.header.device == "phone1" for m in messages)
        assert hop_stamp(messages[0].header, "engine:orbslam3", "published") > 0
        sub.undeclare()


def test_two_loopback_peers_without_scouting():
    port = free_port()
    listener = BusSettings(mode="peer", listen=f"tcp/127.0.0.1:{port}", connect="")
    dialer = BusSettings(mode="peer", connect=f"tcp/127.0.0.1:{port}")
    with open_session(listener) as a, open_session(dialer) as b:
        sub, received, done = _collect(a, keys.anchors("lab"), 1)
        time.sleep(0.3)
        anchor = bus_pb2.Anchor(space="lab", anchor_id="cup", created_by="phone1")
        reliable_publisher(b, keys.anchor("lab", "cup")).put(anchor.SerializeToString())
        assert done.wait(5.0)
        assert parse(bus_pb2.Anchor, received[0]).anchor_id == "cup"


def test_parse_rejects_a_payload_of_another_type(bus_client):
    with open_session(bus_client) as a, open_session(bus_client) as b:
        sub, received, done = _collect(b, keys.frame("lab", "phone1"), 1)
        time.sleep(0.3)
        a.put(keys.frame("lab", "phone1"), b"\xff\xff\xff\x01garbage")
        assert done.wait(5.0)
        with pytest.raises(BusError, match="not a Frame"):
            parse(bus_pb2.Frame, received[0])


def test_a_session_to_nowhere_is_a_clear_error_or_retries():
    # A client with no router refuses to open (Zenoh's client mode needs one): a BusError naming the endpoint.
    settings = BusSettings(mode="client", connect=f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(BusError, match="cannot open a Zenoh client session"):
        with open_session(settings):
            pass


def test_a_peer_that_cannot_reach_its_router_fails_instead_of_running_alone():
    settings = BusSettings(mode="peer", connect=f"tcp/127.0.0.1:{free_port()}", listen="tcp/127.0.0.1:0")
    with pytest.raises(BusError, match="cannot open a Zenoh peer session"):
        with open_session(settings):
            pass


def test_peers_of_one_router_exchange_samples(zenoh_router):
    peer = BusSettings(mode="peer", connect=zenoh_router, listen="tcp/127.0.0.1:0")
    with open_session(peer) as a, open_session(peer) as b:
        sub, received, done = _collect(b, keys.video("lab", "phone1"), 2)
        time.sleep(0.5)
        publisher = realtime_publisher(a, keys.video("lab", "phone1"))
        for _ in range(2):
            publisher.put(bus_pb2.VideoPacket(access_unit=b"\x00\x00\x01").SerializeToString())
        assert done.wait(5.0)
        assert parse(bus_pb2.VideoPacket, received[0]).access_unit == b"\x00\x00\x01"


def test_closing_a_session_ends_the_callback_threads_of_subscribers_declared_on_a_daemon_thread(bus_client):
    """zenoh runs a Python callback on a thread of its own, a daemon when declared on a daemon thread (the
    gateway's event loop); one still running when the interpreter finalizes aborts the process (exit -6), so
    ``open_session`` waits for them on close. Here the callback is busy as the session closes."""
    busy, declared = threading.Event(), threading.Event()

    def on_sample(sample):
        busy.set()
        time.sleep(0.5)

    with open_session(bus_client) as session:

        def declare():
            session.declare_subscriber("arcoord/test/slow", on_sample)
            declared.set()

        threading.Thread(target=declare, daemon=True).start()
        assert declared.wait(5.0)
        time.sleep(0.3)  # the subscription reaches the router
        session.put("arcoord/test/slow", b"x")
        assert busy.wait(5.0)
        callback_threads = [t for t in threading.enumerate() if "pyo3-closure" in t.name and t.daemon]
        assert callback_threads  # (what zenoh does: if it changes, this test says so)
    assert not any(t.is_alive() for t in callback_threads)

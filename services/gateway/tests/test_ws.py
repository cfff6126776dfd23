"""The gateway's WebSocket and HTTP side over real connections: hello and tokens, limits, replacement, health."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from arcoord.common import keys
from arcoord.common.auth import issue_token
from arcoord.common.errors import ArcoordError, AuthError
from arcoord.common.pb import bus_pb2
from arcoord.common.telemetry import metric_values
from arcoord.device.sdk import DeviceClient
from arcoord.gateway import testing
from arcoord.gateway.testing import BusRecorder, wait_until

WS_REJECTED = "arcoord_gateway_ws_messages_rejected_total"
TOKENS_REJECTED = "arcoord_gateway_tokens_rejected_total"


def closed_with(ws, timeout_s: float = 3.0) -> tuple[int, str]:
    """Read until the server closes; its close code and reason."""
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ws.recv(timeout=deadline - time.monotonic())
    except ConnectionClosed as exc:
        return exc.rcvd.code, exc.rcvd.reason
    raise AssertionError("the gateway did not close the connection")


@pytest.mark.parametrize(
    "make_token, reason",
    [
        (lambda reply: issue_token("another-secret-of-at-least-32-bytes!", "ws", "d", reply["session_id"], 60),
         "bad_signature"),
        (lambda reply: issue_token(testing.TEST_SECRET, "ws", "d", reply["session_id"], -10), "expired"),
        (lambda reply: "certainly.not.a-token", "malformed"),
    ],
)
def test_bad_tokens_are_closed_4401_and_counted(gateway, registration, metric, make_token, reason):
    reply = registration("ws", "d")
    reply["token"] = make_token(reply)
    before = metric(TOKENS_REJECTED, reason=reason)
    with pytest.raises(AuthError, match="4401"):
        DeviceClient(reply).connect()
    assert metric(TOKENS_REJECTED, reason=reason) - before == 1
    assert gateway.gateway.device_session("ws", "d") is None


def test_the_first_message_must_be_a_hello(gateway, metric):
    before = metric(WS_REJECTED, reason="no_hello")
    with connect(gateway.ws_url) as ws:
        ws.send(json.dumps({"type": "stream", "width": 1, "height": 1}))
        assert closed_with(ws)[0] == 4401
    with connect(gateway.ws_url) as ws:
        ws.send("not json")
        assert closed_with(ws)[0] == 4401
    assert metric(WS_REJECTED, reason="no_hello") - before == 2


def test_a_silent_connection_is_closed_after_the_hello_timeout(gateway_bus, bus_endpoint):
    with testing.running_gateway(gateway_bus, bus_endpoint, hello_timeout_s=0.3) as runner:
        with connect(runner.ws_url) as ws:
            started = time.monotonic()
            code, reason = closed_with(ws)
            assert code == 4401 and "hello" in reason and time.monotonic() - started < 2.0


def test_an_oversized_message_closes_the_connection_and_is_counted(gateway, registration, metric):
    before = metric(WS_REJECTED, reason="too_large")
    reply = registration("ws", "big")
    with connect(gateway.ws_url, max_size=None) as ws:
        ws.send(json.dumps({"type": "hello", "token": reply["token"]}))
        assert json.loads(ws.recv(timeout=3))["type"] == "welcome"
        ws.send(json.dumps({"type": "stream", "width": 640, "height": 480, "pad": "x" * 70_000}))
        assert closed_with(ws)[0] == 1009
    assert wait_until(lambda: metric(WS_REJECTED, reason="too_large") - before == 1, 2.0)
    assert wait_until(lambda: gateway.gateway.device_session("ws", "big") is None, 2.0)


def test_bad_messages_after_the_hello_are_counted_and_the_session_lives_on(gateway, registration, metric):
    reply = registration("ws", "sloppy")
    before = {r: metric(WS_REJECTED, reason=r) for r in ("malformed", "unknown_type", "invalid", "unexpected")}
    with connect(gateway.ws_url) as ws:
        ws.send(json.dumps({"type": "hello", "token": reply["token"]}))
        welcome = json.loads(ws.recv(timeout=3))
        assert welcome["type"] == "welcome" and welcome["session_id"] == reply["session_id"]
        assert welcome["udp"]["port"] == gateway.udp_port
        for message in ("{", "[1, 2]", json.dumps({"type": "dance"}), json.dumps({"type": "stream", "width": "wide"}),
                        json.dumps({"type": "stream", "width": 1, "height": 1, "rate_hz": 10**400}),
                        json.dumps({"type": "pong", "server_ns": 12345, "device_ns": 1}),
                        json.dumps({"type": "hello", "token": reply["token"]})):
            ws.send(message)
        ws.send(json.dumps({"type": "stream", "width": 320, "height": 240, "rate_hz": 15}))
        assert json.loads(ws.recv(timeout=3))["type"] == "ping"  # still served
        assert wait_until(lambda: gateway.gateway.device_session("ws", "sloppy").stream.get("width") == 320, 2.0)
    expected = {"malformed": 2, "unknown_type": 1, "invalid": 3, "unexpected": 1}
    assert {r: metric(WS_REJECTED, reason=r) - before[r] for r in expected} == expected


@pytest.mark.parametrize(
    "message",
    [
        "[" * 60_000,  # deeper than the JSON parser's recursion limit
        '{"type": "hello", "token": ' + "[" * 40 + "]" * 40 + "}",  # parses, but deeper than any control message
    ],
)
def test_deeply_nested_json_is_closed_1008_and_the_gateway_serves_on(gateway, registration, metric, message):
    before = metric(WS_REJECTED, reason="too_deep")
    with connect(gateway.ws_url) as ws:  # before any hello: nobody authenticated
        ws.send(message)
        code, reason = closed_with(ws)
        assert code == 1008 and "nested" in reason
    assert metric(WS_REJECTED, reason="too_deep") - before == 1
    with DeviceClient(registration("ws", "after-nesting")) as client:
        assert client.connected


def test_binary_messages_are_refused(gateway, registration):
    reply = registration("ws", "binary")
    with connect(gateway.ws_url) as ws:
        ws.send(json.dumps({"type": "hello", "token": reply["token"]}))
        ws.recv(timeout=3)
        ws.send(b"\x00\x01")
        assert closed_with(ws)[0] == 1003


def test_a_newer_connection_of_the_device_replaces_the_older(gateway, registration, probe_bus):
    reply = registration("ws", "twice")
    record = BusRecorder(probe_bus, keys.video("ws", "twice"))
    time.sleep(0.2)
    first = DeviceClient(reply).connect()
    try:
        first.send_frame(0, 1, b"first", True)
        assert len(record.wait_for(keys.video("ws", "twice"), 1)) == 1
        with DeviceClient(reply) as second:  # the same registration again: an app restarted, say
            assert wait_until(lambda: first.close_code == 4409, 3.0)
            assert second.connected and gateway.gateway.device_session("ws", "twice") is not None
            with pytest.raises(ArcoordError, match="4409"):
                first.send_frame(1, 2, b"old", False)
            second.send_frame(0, 3, b"second", True)  # its datagrams continue after the first's: not replays
            videos = record.wait_for(keys.video("ws", "twice"), 2)
            assert [bus_pb2.VideoPacket.FromString(v).access_unit for v in videos] == [b"first", b"second"]
    finally:
        first.close()
        record.close()
    assert wait_until(lambda: gateway.gateway.device_session("ws", "twice") is None, 2.0)


def test_the_same_device_registered_again_revokes_the_old_session(gateway, registration):
    old = DeviceClient(registration("ws", "renewed")).connect()
    try:
        reply = registration("ws", "renewed")  # its registration is announced: the old session goes at once
        assert wait_until(lambda: old.close_code == 4401, 3.0)
        with DeviceClient(reply):
            assert gateway.gateway.device_session("ws", "renewed").sid == reply["session_id"]
    finally:
        old.close()


def test_healthz_and_no_metrics_on_the_device_port(gateway, registration):
    with DeviceClient(registration("ws", "health")):
        health = httpx.get(f"{gateway.http_url}/healthz", timeout=5).json()
        assert health["status"] == "ok" and health["devices"] >= 1 and health["udp_port"] == gateway.udp_port
        # The device-facing port is on the internet: metrics are only on the metrics port (test_main.py).
        assert httpx.get(f"{gateway.http_url}/metrics", timeout=5).status_code == 404
        values = metric_values()
        assert values["arcoord_gateway_sessions"] >= 1 and "arcoord_gateway_datagrams_received_total" in values


def test_a_hello_no_orchestrator_can_vouch_for_is_closed_1013_and_counted(metric):
    before = metric(WS_REJECTED, reason="admission_unavailable")
    with testing.loopback_bus() as endpoint, testing.bus_client(endpoint) as session, testing.running_gateway(
        session, endpoint, admissions=False, admission_timeout_s=0.3
    ) as runner:
        reply = testing.registration_reply(runner, "ws", "alone")  # a valid signature, but nobody admitted it
        with connect(runner.ws_url) as ws:
            ws.send(json.dumps({"type": "hello", "token": reply["token"]}))
            code, reason = closed_with(ws)
            assert code == 1013 and "registered" in reason
        assert runner.gateway.device_session("ws", "alone") is None
    assert metric(WS_REJECTED, reason="admission_unavailable") - before == 1

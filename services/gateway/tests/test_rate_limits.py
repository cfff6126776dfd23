"""Rate limits per device session: a device flooding datagrams or control messages gets its burst and its rate,
the rest is dropped, counted and logged once; another device of the same gateway is served as before.

A real gateway with small limits on a loopback bus; devices written from PROTOCOL.md (``RawDevice``).
"""

from __future__ import annotations

import logging
import time

import pytest

from arcoord.common import keys, wire
from arcoord.gateway import testing
from arcoord.gateway.testing import RawDevice, wait_until

RATE_HZ, BURST = 50.0, 20
CONTROL_RATE_HZ, CONTROL_BURST = 5.0, 5
LIMITED = "arcoord_gateway_rate_limited_total"


@pytest.fixture(scope="module")
def limited_gateway(gateway_bus, bus_endpoint):
    with testing.running_gateway(gateway_bus, bus_endpoint, datagram_rate_hz=RATE_HZ, datagram_burst=BURST,
                                 control_rate_hz=CONTROL_RATE_HZ, control_burst=CONTROL_BURST) as runner:  # fmt: skip
        yield runner


def _flood(device: RawDevice, count: int) -> float:
    """``count`` HELLOs as fast as the socket takes them; the seconds it took."""
    started = time.monotonic()
    for _ in range(count):
        device.send(wire.HELLO)
    return time.monotonic() - started


def test_a_datagram_flood_gets_its_burst_and_rate_and_no_more(limited_gateway, metric, recorder, h264_frames, caplog):
    flooder = RawDevice(testing.registration_reply(limited_gateway, "rate", "flooder"), [3])
    honest = RawDevice(testing.registration_reply(limited_gateway, "rate", "honest"), [3])
    honest.send_json({"type": "stream", "width": 160, "height": 120, "rate_hz": 30})
    record = recorder(keys.video("rate", "honest"))
    caplog.set_level(logging.WARNING, logger="arcoord.gateway")
    dropped = lambda: metric(LIMITED, space="rate", device="flooder", kind="datagram")  # noqa: E731
    rejected_before = metric("arcoord_gateway_datagrams_rejected_total", reason="rate_limited")

    elapsed_s = _flood(flooder, 300)
    session = limited_gateway.gateway.device_session("rate", "flooder")
    assert wait_until(lambda: session.replay.top == 300, 3.0)  # every one authenticated and numbered ...
    passed = 300 - dropped()
    assert BURST <= passed <= BURST + RATE_HZ * (elapsed_s + 0.2) + 1  # ... the burst and the rate passed
    assert metric("arcoord_gateway_datagrams_rejected_total", reason="rate_limited") - rejected_before == dropped()
    lines = [r for r in caplog.records if "rate limit" in r.getMessage() and "rate/flooder" in r.getMessage()]
    assert len(lines) == 1 and "datagram dropped" in lines[0].getMessage()

    # meanwhile, the other device's frames all go through: each session has its own bucket
    for k, frame in enumerate(h264_frames[:5]):
        honest.frame(k, 10**9 + k, frame.access_unit, keyframe=frame.keyframe)
    assert len(record.wait_for(keys.video("rate", "honest"), 5)) == 5
    assert metric(LIMITED, space="rate", device="honest", kind="datagram") == 0

    time.sleep(BURST / RATE_HZ + 0.1)  # the bucket refills, up to its burst
    before = dropped()
    _flood(flooder, BURST)
    assert wait_until(lambda: session.replay.top == 300 + BURST, 2.0) and dropped() == before
    flooder.close()
    honest.close()


def test_a_control_flood_is_dropped_before_parsing_and_the_session_lives_on(limited_gateway, metric):
    device = RawDevice(testing.registration_reply(limited_gateway, "rate", "chatty"), [3])
    dropped = lambda: metric(LIMITED, space="rate", device="chatty", kind="control")  # noqa: E731
    started = time.monotonic()
    for k in range(40):
        device.send_json({"type": "stream", "width": 100 + k, "height": 100, "rate_hz": 30})
    elapsed_s = time.monotonic() - started
    session = limited_gateway.gateway.device_session("rate", "chatty")
    assert wait_until(lambda: dropped() >= 40 - CONTROL_BURST - CONTROL_RATE_HZ * (elapsed_s + 0.5) - 1, 2.0)
    assert dropped() <= 40 - CONTROL_BURST
    assert session.attached and session.stream["width"] < 100 + 39  # the last ones were dropped unread
    time.sleep(1.0 / CONTROL_RATE_HZ + 0.05)
    device.send_json({"type": "stream", "width": 640, "height": 480, "rate_hz": 30})
    assert wait_until(lambda: session.stream["width"] == 640, 2.0)
    device.close()

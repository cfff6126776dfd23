"""``arcoord bench soak``'s parts: its hostile messages are turned away and counted by a real gateway, and the
figures it reports from its samples. (The soak itself is a benchmark: its minutes of figures go in the notes.)"""

from __future__ import annotations

import time

import numpy as np
import pytest

from arcoord.cli.soak import (
    HostileTraffic,
    forged_datagram,
    garbage_datagram,
    hostile_hello,
    memory_trend,
    per_minute_completion,
)
from arcoord.common import wire
from arcoord.common.telemetry import metric_values
from arcoord.gateway.protocol import MessageTooDeep, parse_message


def test_the_hostile_messages_are_what_they_claim_to_be():
    rng = np.random.default_rng(0)
    for _ in range(50):
        forged = forged_datagram(rng, 1234)
        datagram = wire.peek(forged, wire.UPLINK_TYPES)  # well formed, the honest session's id ...
        assert datagram.session_id == 1234
        with pytest.raises(wire.BadMac):  # ... and no key makes its tag
            wire.unseal(forged, bytes(32))
        assert 1 <= len(garbage_datagram(rng)) < 1400
    kinds = set()
    for _ in range(30):
        text = hostile_hello(rng)
        try:
            message = parse_message(text)
        except MessageTooDeep:
            kinds.add("deep")
            continue
        kinds.add("forged" if "token" in message else "no token")
    assert kinds == {"deep", "forged", "no token"}


def test_hostile_traffic_is_turned_away_and_counted_by_a_real_gateway(gateway):
    def rejected() -> float:  # the gateway runs in this process (a thread): its counters are this registry's
        return sum(v for k, v in metric_values().items() if k.startswith("arcoord_gateway_datagrams_rejected_total"))

    before = rejected()
    with HostileTraffic(("127.0.0.1", gateway.udp_port), gateway.ws_url, gateway.http_url, [77], 400.0) as hostile:
        time.sleep(2.0)
    sent = dict(hostile.sent)
    assert sent["garbage_datagram"] > 100 and sent["forged_datagram"] > 100 and sent["ws_hello"] >= 1
    assert set(hostile.cpu_s) == {"datagrams", "websockets", "rest"} and hostile.cpu_s["datagrams"] > 0
    deadline = time.monotonic() + 5.0
    while rejected() - before < sent["garbage_datagram"] + sent["forged_datagram"] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert rejected() - before == sent["garbage_datagram"] + sent["forged_datagram"]  # every one counted


def test_memory_is_compared_from_the_first_minute_and_completion_per_minute():
    mb = 2**20
    samples = {"grows": [(0.0, 50 * mb), (60.0, 100 * mb), (120.0, 110 * mb), (180.0, 121 * mb)],
               "flat": [(10.0, 80 * mb), (70.0, 200 * mb), (130.0, 190 * mb), (190.0, 200 * mb)],
               "too short": [(0.0, mb), (30.0, mb)]}  # fmt: skip
    trend = memory_trend(samples, warmup_s=60.0)
    assert set(trend) == {"grows", "flat"}
    assert trend["grows"]["growth_share"] == pytest.approx(0.21) and trend["grows"]["after_warmup_mb"] == 100
    assert trend["flat"]["growth_share"] == 0.0 and trend["flat"]["max_mb"] == 200
    sent_s = np.arange(0.0, 180.0, 0.1)
    answered = sent_s < 150.0
    assert per_minute_completion(sent_s, answered, 3.0) == pytest.approx([1.0, 1.0, 0.5])

"""gRPC control and health on a real server: Configure validates keys, Stats reports metrics, health flips."""

from __future__ import annotations

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from prometheus_client import Counter

from arcoord.common.control import CONTROL_SERVICE, ControlError, ControlServer, configure, stats, wait_healthy

_TEST_COUNTER = Counter("arcoord_test_control_events", "events counted by the control test", ["device"])


@pytest.fixture
def server():
    applied = []

    def apply(changes):
        if changes.get("rate_hz") == "0":
            raise ValueError("rate_hz must be positive")
        applied.append(changes)

    s = ControlServer("decoder", "lab", "phone1", {"rate_hz": "30", "log": "info"}, apply)
    s.applied = applied
    yield s
    s.stop(0)


def _health(address, service):
    with grpc.insecure_channel(address) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=2)


def test_health_reports_not_serving_until_ready(server):
    assert _health(server.address, CONTROL_SERVICE).status == health_pb2.HealthCheckResponse.NOT_SERVING
    with pytest.raises(ControlError, match="not healthy"):
        wait_healthy(server.address, timeout_s=0.5)
    server.set_serving(True)
    wait_healthy(server.address, timeout_s=5)
    assert _health(server.address, "").status == health_pb2.HealthCheckResponse.SERVING


def test_configure_applies_known_keys_and_refuses_unknown_or_invalid(server):
    reply = configure(server.address, {"rate_hz": "15"})
    assert reply.applied and reply.params["rate_hz"] == "15" and server.applied == [{"rate_hz": "15"}]
    reply = configure(server.address, {"bogus": "1", "rate_hz": "20"})
    assert not reply.applied and "bogus" in reply.message and reply.params["rate_hz"] == "15"
    reply = configure(server.address, {"rate_hz": "0"})
    assert not reply.applied and "positive" in reply.message and server.params["rate_hz"] == "15"


def test_stats_carries_identity_and_prometheus_values(server):
    _TEST_COUNTER.labels(device="phone1").inc(3)
    reply = stats(server.address)
    assert (reply.service, reply.space, reply.device) == ("decoder", "lab", "phone1")
    assert reply.values['arcoord_test_control_events_total{device="phone1"}'] >= 3
    assert reply.uptime_s >= 0

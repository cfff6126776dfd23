"""Fixtures of the SDK tests: a real loopback bus and gateway (from arcoord.gateway.testing)."""

from __future__ import annotations

import pytest

from arcoord.gateway import testing


@pytest.fixture(scope="module")
def bus_endpoint():
    with testing.loopback_bus() as endpoint:
        yield endpoint


@pytest.fixture(scope="module")
def gateway_bus(bus_endpoint):
    with testing.bus_client(bus_endpoint) as session:
        yield session


@pytest.fixture(scope="module")
def probe_bus(bus_endpoint):
    with testing.bus_client(bus_endpoint) as session:
        yield session


@pytest.fixture(scope="module")
def gateway(gateway_bus, bus_endpoint):
    with testing.running_gateway(gateway_bus, bus_endpoint) as runner:
        yield runner

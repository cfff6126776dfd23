"""Fixtures of the gateway tests: a loopback Zenoh router, a running gateway, registrations, bus probes."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from prometheus_client import REGISTRY

from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder
from arcoord.gateway import testing
from arcoord.gateway.testing import BusRecorder, RawDevice


@pytest.fixture
def registration(gateway) -> Callable[..., dict]:
    def make(space: str, device: str, **kwargs) -> dict:
        return testing.registration_reply(gateway, space, device, **kwargs)

    return make


@pytest.fixture
def metric() -> Callable[..., float]:
    """The current value of a Prometheus sample (0 if it does not exist yet)."""

    def value(name: str, **labels) -> float:
        return REGISTRY.get_sample_value(name, labels) or 0.0

    return value


@pytest.fixture
def recorder(probe_bus):
    made: list[BusRecorder] = []

    def make(*keys: str) -> BusRecorder:
        made.append(BusRecorder(probe_bus, *keys))
        time.sleep(0.2)  # let the subscription reach the router
        return made[-1]

    yield make
    for r in made:
        r.close()


@pytest.fixture(scope="session")
def h264_frames() -> list:
    """Ten real H.264 access units (160x120, a moving gradient), the first an IDR."""
    encoder = H264Encoder(EncoderSettings(width=160, height=120, rate_hz=30.0, keyint=30))
    y, x = np.mgrid[0:120, 0:160]
    frames = [encoder.encode(((x * 2 + y + 7 * i) % 256).astype(np.uint8)) for i in range(10)]
    encoder.close()
    return frames


@pytest.fixture
def raw_device(registration):
    made: list[RawDevice] = []

    def make(space: str, device: str) -> RawDevice:
        made.append(RawDevice(registration(space, device)))
        return made[-1]

    yield make
    for device in made:
        device.close()

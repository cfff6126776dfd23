"""Fixtures of the simulator tests: a short synthetic EuRoC sequence, a real loopback bus and gateway."""

from __future__ import annotations

import pytest

from arcoord.device.synth.photometric import Photometry
from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize
from arcoord.gateway import testing


@pytest.fixture(scope="session")
def short_sequence(tmp_path_factory):
    """3 s of a rendered walk (640x480, 30 FPS, 200 Hz IMU) as a EuRoC folder."""
    out = tmp_path_factory.mktemp("walk")
    config = SynthConfig(devices=(DeviceSpec(trajectory="walk", seconds=3.0, seed=1),),
                         photometry=Photometry(motion_blur=False))
    synthesize(config, out)
    return out


@pytest.fixture(scope="module")
def pipeline_bus(bus_endpoint):
    with testing.bus_client(bus_endpoint) as session:
        yield session

"""Fixtures of the end-to-end tests: a rendered walk shared by every test that streams one."""

from __future__ import annotations

import pytest

from arcoord.common.datasets.euroc import read_euroc
from arcoord.device.synth.photometric import Photometry
from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize


@pytest.fixture(scope="session")
def walk(tmp_path_factory):
    """A rendered 9 s handheld walk (640x480 at 30 FPS, 200 Hz IMU)."""
    out = tmp_path_factory.mktemp("walk")
    config = SynthConfig(devices=(DeviceSpec(trajectory="walk", seconds=9.0, seed=5),),
                         photometry=Photometry(motion_blur=False))  # fmt: skip
    synthesize(config, out)
    return read_euroc(out)

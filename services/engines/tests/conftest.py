"""Fixtures of the engine runtime tests: engines with known behaviour, frames with IMU slices, a device id."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from arcoord.decoder.testing import T0_NS, frame_message, imu_at
from arcoord.engines.base import Engine, EngineInput, EngineOutput

_devices = itertools.count()


class RecordingEngine(Engine):
    """Tracks nothing: returns the identity pose after ``delay_s``, and records every input it got."""

    def __init__(self, name: str = "recorder", delay_s: float = 0.0, fail_on: dict[int, Exception] | None = None):
        self.name = name
        self.delay_s = delay_s
        self.fail_on = fail_on or {}
        self.inputs: list[EngineInput] = []
        self.closed = threading.Event()

    def track(self, inp: EngineInput) -> EngineOutput:
        self.inputs.append(inp)
        time.sleep(self.delay_s)
        if inp.frame_seq in self.fail_on:
            raise self.fail_on[inp.frame_seq]
        T = np.eye(4)
        T[0, 3] = 0.01 * inp.frame_seq
        return EngineOutput(True, T, "OK", map_epoch=1, metric=True, tracked_points=100 + inp.frame_seq)

    def close(self) -> None:
        self.closed.set()


@pytest.fixture
def device_id() -> str:
    """A device name no other test uses (metrics are per device and per process)."""
    return f"dev{next(_devices)}"


@pytest.fixture
def recording_engine():
    """Factory: ``recording_engine(name="recorder", delay_s=0.0, fail_on={seq: exception})``."""
    return RecordingEngine


@pytest.fixture
def frames_with_imu():
    """Factory: ``frames_with_imu(space, device, n, rate_hz=30)`` -> n small Frames whose IMU slices (200 Hz)
    partition the samples, and the stamps of all samples."""

    def make(space: str, device: str, n: int, rate_hz: float = 30.0):
        stamps = T0_NS + np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
        imu = imu_at(np.arange(stamps[0] - 20_000_000, stamps[-1] + 1, 5_000_000, dtype=np.int64))
        rng = np.random.default_rng(0)
        frames = []
        for i, stamp_ns in enumerate(stamps):
            gray = rng.integers(0, 256, (48, 64), np.uint8)
            imu_slice = imu.between(int(stamps[i - 1]) if i else -1, int(stamp_ns))
            frames.append(frame_message(space, device, i, stamp_ns, gray, imu_slice))
        return frames, imu.stamps_ns

    return make

"""Fixtures of the engine runtime tests: engines with known behaviour, frames with IMU slices, a device id."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from arcoord.decoder.testing import T0_NS, frame_message, imu_at
from arcoord.engines.base import Engine, EngineHealth, EngineInput, EngineKeyframe, EngineOutput, EpochLink

_devices = itertools.count()


def toy_keyframe(keyframe_id: int, T_local_cam: np.ndarray, n: int = 6) -> EngineKeyframe:
    """A keyframe of ``n`` keypoints, every other one on a landmark (ids 100 + i), descriptors of byte i."""
    ids = np.array([100 + i if i % 2 == 0 else -1 for i in range(n)], np.int64)
    unique = ids[ids >= 0]
    return EngineKeyframe(
        keyframe_id=keyframe_id,
        T_local_cam=T_local_cam,
        keypoints_px=np.column_stack([np.arange(n) * 10.0, np.arange(n) * 5.0]).astype(np.float32),
        octaves=np.arange(n) % 3,
        angles_deg=np.linspace(0.0, 90.0, n, dtype=np.float32),
        descriptors=np.repeat(np.arange(n, dtype=np.uint8)[:, None], 32, axis=1),
        landmark_ids=ids,
        landmark_ids_unique=unique,
        landmarks_local_m=np.column_stack([unique * 0.01, np.zeros(len(unique)), np.full(len(unique), 2.0)]),
        scale_factor=1.2,
    )


class RecordingEngine(Engine):
    """Tracks nothing: returns the identity pose after ``delay_s``, and records every input it got.

    Frames whose seq is in ``keyframes_on`` come with a ``toy_keyframe`` (keyframe id = frame seq). With
    ``link_on``, map epoch 1 becomes 2 at that frame, linked to epoch 1 by a shift of 5 cm along x; the local
    frame is gravity-aligned throughout.
    """

    def __init__(
        self,
        name: str = "recorder",
        delay_s: float = 0.0,
        fail_on: dict[int, Exception] | None = None,
        keyframes_on: tuple[int, ...] = (),
        link_on: int | None = None,
    ):
        self.name = name
        self.link_on = link_on
        self.delay_s = delay_s
        self.fail_on = fail_on or {}
        self.keyframes_on = keyframes_on
        self.inputs: list[EngineInput] = []
        self.closed = threading.Event()

    def track(self, inp: EngineInput) -> EngineOutput:
        self.inputs.append(inp)
        time.sleep(self.delay_s)
        if inp.frame_seq in self.fail_on:
            raise self.fail_on[inp.frame_seq]
        T = np.eye(4)
        T[0, 3] = 0.01 * inp.frame_seq
        health = EngineHealth(tracked_features=100 + inp.frame_seq, inliers=90, residual_px=0.7, keyframes=3)
        keyframe = toy_keyframe(inp.frame_seq, T) if inp.frame_seq in self.keyframes_on else None
        epoch, link = 1, None
        if self.link_on is not None and inp.frame_seq >= self.link_on:
            epoch = 2
            if inp.frame_seq == self.link_on:
                shift = np.eye(4)
                shift[0, 3] = 0.05
                link = EpochLink(1, shift, sigma_m=0.004, sigma_deg=0.1)
        return EngineOutput(True, T, "TRACKING", map_epoch=epoch, metric=True, health=health, keyframe=keyframe,
                            gravity_aligned=True, epoch_link=link)  # fmt: skip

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

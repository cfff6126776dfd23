"""The contract every SLAM engine implements: one frame (with its IMU samples) in, one pose out.

An engine knows nothing of the bus, threads or queues: ``arcoord.engines.runtime.EngineModule`` feeds
it frames, one at a time from one thread, and publishes what it returns.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Literal

import numpy as np

from arcoord.common.datasets.euroc import ImuSamples

# Tracking states an engine reports (the bus's TrackingState without its prefix).
TrackingStateName = Literal["NOT_INITIALIZED", "OK", "RECENTLY_LOST", "LOST"]
TRACKING_STATES: tuple[str, ...] = ("NOT_INITIALIZED", "OK", "RECENTLY_LOST", "LOST")


@dataclass(frozen=True, eq=False)
class EngineInput:
    """One camera frame: capture stamp (camera clock, ns), gray8 pixels and the IMU samples since the last one.

    ``imu`` stamps are on the IMU's clock (camera clock + the calibration's ``timeshift_cam_imu_s``); an
    engine given frames after a skipped one still gets every sample since the last frame it tracked.
    """

    stamp_ns: int
    gray: np.ndarray  # (height, width) uint8
    imu: ImuSamples
    frame_seq: int = 0


@dataclass(frozen=True, eq=False)
class EngineOutput:
    """An engine's answer for one frame, in its own local frame (which changes when ``map_epoch`` does)."""

    pose_valid: bool
    T_local_cam: np.ndarray | None  # 4x4, None when not valid
    state: TrackingStateName
    map_epoch: int = 0
    metric: bool = False  # scale in metres (e.g. once the IMU is initialised)
    tracked_points: int = 0

    def __post_init__(self):
        if self.state not in TRACKING_STATES:
            raise ValueError(f"state {self.state!r} is not one of {TRACKING_STATES}")
        if self.pose_valid and (self.T_local_cam is None or np.asarray(self.T_local_cam).shape != (4, 4)):
            raise ValueError("a valid pose needs a 4x4 T_local_cam")

    @classmethod
    def lost(cls, map_epoch: int = 0) -> EngineOutput:
        """What the runtime reports for a frame the engine failed on."""
        return cls(pose_valid=False, T_local_cam=None, state="LOST", map_epoch=map_epoch)


class Engine(abc.ABC):
    """A SLAM engine of one device. ``track`` is called from one thread, frames in capture order."""

    name: str  # the registry preset it was built from, also its name on the bus (keys.engine_pose)

    @abc.abstractmethod
    def track(self, inp: EngineInput) -> EngineOutput:
        """Track one frame. Raise ``EngineError`` for a frame it cannot take; the runtime carries on."""

    def close(self) -> None:
        """Release the engine's threads and memory (called once, after the last ``track``)."""

"""How the selector chooses a device's pose from its engines' poses: no bus, no threads.

A policy sees the latest estimate of every engine (and the frame's pixel-free features) each time a
new engine pose arrives, and says what to send the device, or nothing. ``ForwardingPolicy`` forwards
the preferred engine that is tracking; the learned selector (predicted error from blur, IMU and
engine health) implements the same ``SelectionPolicy``.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class EngineEstimate:
    """One engine's pose of one frame, as the selector reads it."""

    engine: str
    frame_seq: int
    capture_stamp_ns: int
    map_epoch: int
    state: str  # INITIALIZING, TRACKING, LOST, RELOCALIZED
    pose_valid: bool
    T_local_body: np.ndarray | None  # 4x4 in the engine's local frame of map_epoch
    metric: bool = False
    tracked_features: int = 0
    inliers: int = 0
    residual_px: float = 0.0
    processing_ms: float = 0.0


_NO_SAMPLES = np.empty((0, 3))


@dataclass(frozen=True, eq=False)
class FrameFeatures:
    """What the selector may know of a frame besides poses (from FrameMeta: never pixels).

    The IMU samples are those since the previous frame, on the device clock like ``capture_stamp_ns``.
    """

    frame_seq: int
    blur_laplacian_var: float
    imu_samples: int
    keyframe: bool
    capture_stamp_ns: int = 0
    imu_stamps_ns: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    gyro_rad_s: np.ndarray = field(default_factory=lambda: _NO_SAMPLES)
    accel_m_s2: np.ndarray = field(default_factory=lambda: _NO_SAMPLES)


@dataclass(frozen=True, eq=False)
class Selection:
    """The fields of the SelectedPose to send for ``frame_seq`` (the estimate of ``source``'s frame).

    Poses are of the body frame, as the engines give them; the module turns them into the camera poses
    the device gets, and places them in the space's frame (``globalpose``). ``T_local_body`` is the output's
    pose in the output's own frame, named ``out_frame``: poses of different names are in different frames.
    """

    source: str
    frame_seq: int
    pose_valid: bool
    T_local_body: np.ndarray | None
    predicted_error_m: float = 0.0
    metric: bool = False
    out_frame: str = ""


class SelectionPolicy(abc.ABC):
    @abc.abstractmethod
    def select(
        self,
        latest: Mapping[str, EngineEstimate],
        arrived: EngineEstimate,
        features: FrameFeatures | None = None,
    ) -> Selection | None:
        """On ``arrived`` (also in ``latest``, the newest estimate of each engine): what to send, or None."""

    def observe_frame(self, features: FrameFeatures) -> None:  # noqa: B027 (optional hook, default: nothing)
        """A frame's metadata as it arrives, usually before its poses: work that needs no pose is done here,
        off the path from a pose to its selection (``select`` still gets the features)."""


class ForwardingPolicy(SelectionPolicy):
    """Forward the first engine (in preference order) whose latest pose is valid and recent.

    The device's local frame is that engine's map (``out_frame`` "<engine>/<epoch>": a switch or a new
    epoch changes it). When no engine tracks, the most preferred engine's (invalid) poses are forwarded,
    so the device still hears the state. Engines not in ``preference`` come after it, in the order first
    heard.
    """

    def __init__(self, preference: Sequence[str] = (), max_lag_frames: int = 15):
        self.preference = list(preference)
        self.max_lag_frames = int(max_lag_frames)
        self._heard: list[str] = []

    def _order(self, latest: Mapping[str, EngineEstimate]) -> list[str]:
        for name in latest:
            if name not in self._heard:
                self._heard.append(name)
        return [n for n in self.preference if n in latest] + [
            n for n in self._heard if n in latest and n not in self.preference
        ]

    def select(self, latest, arrived, features=None):
        order = self._order(latest)
        recent = [n for n in order if latest[n].frame_seq + self.max_lag_frames >= arrived.frame_seq]
        tracking = [n for n in recent if latest[n].pose_valid]
        chosen = tracking[0] if tracking else (recent[0] if recent else arrived.engine)
        if chosen != arrived.engine:
            return None
        return Selection(
            source=arrived.engine,
            frame_seq=arrived.frame_seq,
            pose_valid=arrived.pose_valid,
            T_local_body=arrived.T_local_body,
            predicted_error_m=0.0,
            metric=arrived.metric,
            out_frame=f"{arrived.engine}/{arrived.map_epoch}",
        )

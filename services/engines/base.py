"""The contract every SLAM engine implements: one frame (with its IMU samples) in, one pose out.

An engine knows nothing of the bus, threads or queues: ``arcoord.engines.runtime.EngineModule`` feeds
it frames, one at a time from one thread, and publishes what it returns.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np

from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.errors import EngineError

# Tracking states an engine reports (the bus's TrackingState without its prefix):
# INITIALIZING  no local map yet (or a new one being started): no pose, or a provisional one
# TRACKING      tracking in the current map
# LOST          tracking failed; a pose, if valid, is a prediction (e.g. from the IMU)
# RELOCALIZED   tracking again in an existing map after LOST (the pose may jump: the map epoch says
#               whether the local frame is still the same)
TrackingStateName = Literal["INITIALIZING", "TRACKING", "LOST", "RELOCALIZED"]
TRACKING_STATES: tuple[str, ...] = ("INITIALIZING", "TRACKING", "LOST", "RELOCALIZED")


@dataclass(frozen=True, eq=False)
class EngineInput:
    """One camera frame: capture stamp (camera clock, ns), gray8 pixels and the IMU samples since the last one.

    ``imu`` stamps are on the IMU's clock (camera clock + the calibration's ``timeshift_cam_imu_s``); an
    engine given frames after a skipped one still gets every sample since the last frame it tracked.
    ``blur`` is the decoder's variance of the Laplacian (higher is sharper; 0 when unknown).
    """

    stamp_ns: int
    gray: np.ndarray  # (height, width) uint8
    imu: ImuSamples
    frame_seq: int = 0
    blur: float = 0.0


@dataclass(frozen=True)
class EngineHealth:
    """How well the engine is doing on this frame; what a selector learns failure from.

    ``tracked_features``: features or map points matched in this frame; ``inliers``: those surviving
    its outlier rejection; ``residual_px``: their mean reprojection (or photometric, for direct
    engines, in grey levels) residual; ``keyframes``: keyframes in its current map. 0 when unknown.
    """

    tracked_features: int = 0
    inliers: int = 0
    residual_px: float = 0.0
    keyframes: int = 0


@dataclass(frozen=True, eq=False)
class EngineKeyframe:
    """A keyframe for the global map: camera pose, keypoints, binary descriptors and landmarks; never pixels.

    ``T_local_cam`` is the camera (not body) pose, in the same local frame as the poses of its epoch;
    keypoints are undistorted pixels (the ideal pinhole camera of the calibration's intrinsics: the bus
    ``Keypoint``'s convention) with descriptors computed on the raw image. ``octaves`` are pyramid levels of
    ``scale_factor`` each. ``landmark_ids[i]`` is the landmark keypoint i observes (-1: none);
    ``landmarks_local_m`` holds one row per id of ``landmark_ids_unique`` (local frame, metres if metric).
    """

    keyframe_id: int
    T_local_cam: np.ndarray  # 4x4
    keypoints_px: np.ndarray  # (N, 2) float32
    octaves: np.ndarray  # (N,) int
    angles_deg: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, D) uint8, D = 32 for ORB
    landmark_ids: np.ndarray  # (N,) int64, -1 where none
    landmark_ids_unique: np.ndarray  # (M,) int64
    landmarks_local_m: np.ndarray  # (M, 3) float64
    scale_factor: float = 1.0  # between pyramid levels (1.2 for ORB); 1: one scale

    def __post_init__(self):
        n = len(self.keypoints_px)
        if not (len(self.octaves) == len(self.angles_deg) == len(self.descriptors) == len(self.landmark_ids) == n):
            raise ValueError("a keyframe needs one octave, angle, descriptor and landmark id per keypoint")
        if len(self.landmark_ids_unique) != len(self.landmarks_local_m):
            raise ValueError("a keyframe needs one position per landmark")


@dataclass(frozen=True, eq=False)
class EpochLink:
    """How an epoch's local frame relates to the previous epoch's, where the engine knows it (it re-anchored its
    output rather than lost it): ``T_previous_current`` = T_local(previous)_local(current), with its 1-sigma
    uncertainty. What lets a new epoch inherit the old one's place in the space at once."""

    previous_epoch: int
    T_previous_current: np.ndarray  # 4x4
    sigma_m: float = 0.0
    sigma_deg: float = 0.0


@dataclass(frozen=True, eq=False)
class EngineOutput:
    """An engine's answer for one frame, in its own local frame (which changes when ``map_epoch`` does).

    ``T_local_body`` is the pose of the calibration's body frame (EuRoC's: the frame ground truth is
    given in; an engine that tracks the camera converts with ``T_body_cam``). Within one epoch the
    poses are continuous: an engine whose map jumps (loop closure, rescaling) starts a new epoch
    instead. ``metric``: the scale is metres. ``gravity_aligned``: the local frame's z axis points up.
    ``epoch_link``: on the first output of an epoch whose relation to the previous one the engine knows.
    ``keyframe``: set on the frames the engine made a keyframe.
    """

    pose_valid: bool
    T_local_body: np.ndarray | None  # 4x4, None when not valid
    state: TrackingStateName
    map_epoch: int = 0
    metric: bool = False
    health: EngineHealth = EngineHealth()
    keyframe: EngineKeyframe | None = None
    gravity_aligned: bool = False
    epoch_link: EpochLink | None = None

    def __post_init__(self):
        if self.state not in TRACKING_STATES:
            raise ValueError(f"state {self.state!r} is not one of {TRACKING_STATES}")
        if self.pose_valid and (self.T_local_body is None or np.asarray(self.T_local_body).shape != (4, 4)):
            raise ValueError("a valid pose needs a 4x4 T_local_body")

    @classmethod
    def lost(cls, map_epoch: int = 0) -> EngineOutput:
        """What the runtime reports for a frame the engine failed on."""
        return cls(pose_valid=False, T_local_body=None, state="LOST", map_epoch=map_epoch)


class Engine(abc.ABC):
    """A SLAM engine of one device. ``track`` is called from one thread, frames in capture order."""

    name: str  # the registry preset it was built from, also its name on the bus (keys.engine_pose)

    @abc.abstractmethod
    def track(self, inp: EngineInput) -> EngineOutput:
        """Track one frame. Raise ``EngineError`` for a frame it cannot take; the runtime carries on."""

    def close(self) -> None:
        """Release the engine's threads and memory (called once, after the last ``track``)."""


def check_frame(inp: EngineInput, width: int, height: int, t_ns: int, prev_t_ns: int | None) -> None:
    """``EngineError`` for a frame of the wrong size or not after the last one (``t_ns`` on the engine's clock)."""
    if inp.gray.shape != (height, width):
        raise EngineError(f"frame {inp.frame_seq}: {inp.gray.shape} pixels, calibration says {height}x{width}")
    if prev_t_ns is not None and t_ns <= prev_t_ns:
        raise EngineError(f"frame {inp.frame_seq}: stamp {inp.stamp_ns} is not after the previous frame's")


def with_options(settings, engine: str, **options):
    """A copy of an engine's settings dataclass with ``options`` replaced; ``ValueError`` for an unknown one."""
    known = {f.name for f in fields(settings)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"unknown {engine} option(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return replace(settings, **options)

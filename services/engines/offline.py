"""Run any engine over a recorded EuRoC sequence, frame by frame, as the runtime would feed it.

Frame i gets its pixels and the IMU samples with stamps in (t_{i-1}, t_i] on the IMU clock (frame stamps
+ ``timeshift_cam_imu_s``); the first frame gets those of one frame period before it. Timing is the wall
time of each ``track`` call only (reading the image is not counted). The trajectory holds the valid
poses T_local_body stamped with the frame's camera-clock stamp; poses of different map epochs are in
different local frames (``OfflineRun.epochs`` tells them apart).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from arcoord.common.datasets.euroc import EurocSequence
from arcoord.common.geometry import quat_wxyz_from_rotation
from arcoord.common.trajectory import Trajectory
from arcoord.engines.base import Engine, EngineInput, EngineOutput

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class OfflineRun:
    """What ``run_offline`` measured: valid poses, every output, ms per ``track`` call."""

    trajectory: Trajectory
    outputs: list[EngineOutput]
    ms_per_frame: list[float]
    stamps_ns: np.ndarray  # (N,) every frame fed, camera clock

    def __iter__(self):  # (trajectory, outputs, ms_per_frame), so it unpacks like a tuple
        return iter((self.trajectory, self.outputs, self.ms_per_frame))

    @property
    def valid(self) -> np.ndarray:
        return np.array([o.pose_valid for o in self.outputs], bool)

    @property
    def epochs(self) -> np.ndarray:
        """Map epoch of each valid pose (aligned with ``trajectory``)."""
        return np.array([o.map_epoch for o in self.outputs if o.pose_valid], np.int64)

    def time_to_first_pose_s(self) -> float | None:
        valid = self.valid
        return None if not valid.any() else float((self.stamps_ns[np.argmax(valid)] - self.stamps_ns[0]) * 1e-9)

    def time_to_metric_s(self) -> float | None:
        metric = np.array([o.pose_valid and o.metric for o in self.outputs], bool)
        return None if not metric.any() else float((self.stamps_ns[np.argmax(metric)] - self.stamps_ns[0]) * 1e-9)


def run_offline(
    engine: Engine,
    sequence: EurocSequence,
    progress: bool = False,
    frames: int | None = None,
    pace: float | None = None,
) -> OfflineRun:
    """Feed ``sequence`` (its first ``frames`` frames, default all) to ``engine``; the engine is not closed.

    ``pace``: frames no faster than ``pace`` x the camera rate (an engine with threads of its own, as
    ORB-SLAM3's mapping, then has the time it would have live); None: each frame as soon as the last is done.
    """
    shift_ns = int(round(sequence.imu_calibration.timeshift_cam_imu_s * 1e9))
    stamps = sequence.frame_stamps_ns[: frames if frames is not None else len(sequence)]
    period_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else int(1e9 / sequence.camera.rate_hz)
    outputs, ms = [], []
    previous_ns = int(stamps[0]) - period_ns if len(stamps) else 0
    for i, stamp in enumerate(stamps.tolist()):
        imu = sequence.imu_between(previous_ns + shift_ns, stamp + shift_ns)
        inp = EngineInput(stamp_ns=stamp, gray=sequence.image(i), imu=imu, frame_seq=i)
        started = time.perf_counter()
        out = engine.track(inp)
        ms.append(1e3 * (time.perf_counter() - started))
        outputs.append(out)
        previous_ns = stamp
        if pace and i + 1 < len(stamps):
            wait_s = (int(stamps[i + 1]) - stamp) * 1e-9 / pace - ms[-1] / 1e3
            if wait_s > 0:
                time.sleep(wait_s)
        if progress and i % 100 == 0:
            log.info("%s: frame %d/%d, %s, %.1f ms", engine.name, i, len(stamps), out.state, ms[-1])
    valid = [i for i, o in enumerate(outputs) if o.pose_valid]
    T = np.array([outputs[i].T_local_body for i in valid], float).reshape(-1, 4, 4)
    trajectory = Trajectory(stamps[valid], T[:, :3, 3], quat_wxyz_from_rotation(T[:, :3, :3]))
    return OfflineRun(trajectory, outputs, ms, np.asarray(stamps, np.int64))

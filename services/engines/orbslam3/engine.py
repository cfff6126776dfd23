"""The live ORB-SLAM3 engine (pyorbslam3), monocular or monocular-inertial, one frame at a time.

* Poses: ``TrackResult.pose_wc`` is T_world_cam in ORB-SLAM3's world, given as T_local_cam; valid in
  the states OK and RECENTLY_LOST (then predicted, in inertial mode from the IMU).
* IMU: rows [t_s, gx, gy, gz, ax, ay, az] on the camera clock (stamps minus ``timeshift_cam_imu_s``),
  as the offline runner builds them; ORB-SLAM3 queues them and integrates between frames itself.
* ``map_epoch`` (starting at 0 with the first map) grows by one on the first valid pose after the
  local frame changed:
  - a new map: tracking went LOST or back to NOT_INITIALIZED (ORB-SLAM3 then resets the active map or
    starts a new one in its atlas) and initialised again;
  - the IMU initialised (inertial mode): ORB-SLAM3 rotates the map to gravity and rescales it to metres;
  - ``map_changed()`` (ORB-SLAM3's ``MapChanged``: its atlas's big-change index grew, which its loop
    closer raises after a loop correction, a map merge or a global bundle adjustment).
  ORB-SLAM3 signals nothing for its later inertial refinements (VIBA 1 and 2 at about 5 s and 15 s
  after IMU initialisation, scale refinement): they rescale the map slightly without a new epoch.
* ``metric`` is the IMU being initialised (always False in monocular mode).
* One system per process (``offline.claim_system``), and a crash inside ORB-SLAM3 (a segfault, its
  ``exit(-1)`` on bad settings) ends the process: the orchestrator restarts the engine.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import EngineError
from arcoord.engines.base import Engine, EngineInput, EngineOutput
from arcoord.engines.orbslam3.offline import check_vocabulary_file, claim_system
from arcoord.engines.orbslam3.settings import OrbExtractorSettings, write_settings

log = logging.getLogger(__name__)

# pyorbslam3 TrackingState names -> the engine contract's states
STATES = {
    "SYSTEM_NOT_READY": "NOT_INITIALIZED",
    "NO_IMAGES_YET": "NOT_INITIALIZED",
    "NOT_INITIALIZED": "NOT_INITIALIZED",
    "OK": "OK",
    "OK_KLT": "OK",
    "RECENTLY_LOST": "RECENTLY_LOST",
    "LOST": "LOST",
}


def imu_rows(imu, shift_ns: int) -> np.ndarray:
    """(N, 7) rows [t_s, gx, gy, gz, ax, ay, az] with stamps moved to the camera clock."""
    stamps_s = (np.asarray(imu.stamps_ns, np.int64) - shift_ns) * 1e-9
    return np.column_stack([stamps_s, imu.gyro_rad_s, imu.accel_m_s2]).reshape(-1, 7)


class OrbSlam3Engine(Engine):
    def __init__(
        self,
        name: str,
        calibration: DeviceCalibration,
        vocabulary_path: str | Path | None,
        inertial: bool,
        orb: OrbExtractorSettings = OrbExtractorSettings(),
    ):
        try:
            import pyorbslam3
        except ImportError:
            raise EngineError(f"engine {name}: pyorbslam3 (the ORB-SLAM3 bindings) is not installed") from None
        if vocabulary_path is None:
            raise EngineError(f"engine {name}: ORB-SLAM3 needs a vocabulary (ARCOORD_VOCABULARY)")
        vocabulary_path = Path(vocabulary_path)
        try:
            check_vocabulary_file(vocabulary_path)
        except Exception as exc:
            raise EngineError(f"engine {name}: {exc}") from None
        self.name = name
        self.inertial = inertial
        self._size = (int(calibration.camera.width), int(calibration.camera.height))
        self._shift_ns = int(round(calibration.imu.timeshift_cam_imu_s * 1e9))
        sensor = pyorbslam3.Sensor.IMU_MONOCULAR if inertial else pyorbslam3.Sensor.MONOCULAR
        with tempfile.TemporaryDirectory(prefix="arcoord-orbslam3-") as tmp:
            try:
                settings = write_settings(
                    Path(tmp) / "settings.yaml", calibration.camera, calibration.imu if inertial else None, orb
                )
            except Exception as exc:
                raise EngineError(f"engine {name}: {exc}") from None
            claim_system()
            started = time.perf_counter()
            self._slam = pyorbslam3.Slam(str(vocabulary_path), str(settings), sensor)
        log.info("ORB-SLAM3 %s ready in %.2f s (vocabulary %s)", name, time.perf_counter() - started, vocabulary_path)
        self._last_stamp_ns: int | None = None
        self._epoch = 0
        self._had_pose = False  # a valid pose was given already
        self._frame_changed = False  # the local frame changed since the last valid pose
        self._metric = False
        self._closed = False

    def track(self, inp: EngineInput) -> EngineOutput:
        if self._closed:
            raise EngineError(f"engine {self.name} is closed")
        height, width = inp.gray.shape[:2]
        if (width, height) != self._size or inp.gray.dtype != np.uint8 or inp.gray.ndim != 2:
            raise EngineError(
                f"engine {self.name}: frame {inp.frame_seq} is {inp.gray.dtype} {width}x{height}, "
                f"calibration says uint8 {self._size[0]}x{self._size[1]}"
            )
        if self._last_stamp_ns is not None and inp.stamp_ns <= self._last_stamp_ns:
            raise EngineError(f"engine {self.name}: frame {inp.frame_seq} is not newer than the last one")
        self._last_stamp_ns = inp.stamp_ns
        imu = imu_rows(inp.imu, self._shift_ns) if self.inertial else None
        result = self._slam.track_monocular(inp.gray, inp.stamp_ns * 1e-9, imu=imu)
        state = STATES.get(result.state.name, "LOST")
        metric = self.inertial and self._slam.imu_initialized()
        big_change = self._slam.map_changed()
        valid = bool(result.pose_valid) and result.pose_wc is not None
        if (not valid and state in ("LOST", "NOT_INITIALIZED")) or big_change or (metric and not self._metric):
            self._frame_changed = self._had_pose  # the next valid pose is in another local frame
        if valid:
            if self._frame_changed:
                self._epoch += 1
                log.info("engine %s: map epoch %d from frame %d", self.name, self._epoch, inp.frame_seq)
            self._had_pose, self._frame_changed = True, False
        self._metric = metric
        return EngineOutput(
            pose_valid=valid,
            T_local_cam=np.asarray(result.pose_wc, np.float64) if valid else None,
            state=state,
            map_epoch=self._epoch,
            metric=metric,
            tracked_points=int(result.num_tracked_points),
        )

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._slam.shutdown()

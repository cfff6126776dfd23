"""Run ORB-SLAM3 (through pyorbslam3) over a whole EuRoC sequence, offline, frame by frame.

What ORB-SLAM3 gives, as read in its v1.0 ``System.cc`` and checked against pyorbslam3 0.1.1:

* live poses: ``TrackResult.pose_wc`` = T_world_cam of each frame as tracked, in ORB-SLAM3's
  world (the first keyframe's camera; in inertial mode rotated to gravity and rescaled to metres
  when the IMU initialises, so live poses jump at that moment). ``pose_valid`` is true for the
  states OK and RECENTLY_LOST.
* final poses: after ``shutdown`` the per-frame trajectory is rebuilt from the bundle-adjusted
  keyframes. ``SaveTrajectoryTUM`` refuses monocular mode (prints an error, writes nothing), so
  ``SaveTrajectoryEuRoC`` is used in both modes: it keeps the map with most keyframes, expresses
  poses relative to that map's first keyframe, and writes the camera pose T_c0_c in monocular
  mode but the IMU (body) pose T_b0_b in inertial modes (``Twb = (Tbc * Tcw * Trw).inverse()``).
  ``run_orbslam3`` converts the inertial output to the camera frame with the calibration's
  T_imu_cam, so the final trajectory is always camera poses. With no keyframe in any map it
  dereferences an uninitialised pointer (``RuntimeError: Invalid argument`` or a segfault), so it
  is called only when keyframes exist; otherwise ``final`` is None.
* stamps come back as ``1e9 * t`` printed with 6 decimals; they are matched to the exact frame
  stamps (nearest, within 1 ms).
* one system per process: ORB-SLAM3 keeps static counters (map, keyframe and camera ids) across
  systems, and a second system in the same process tracks differently (a degenerate map, or no
  initialisation at all). ``run_orbslam3`` therefore refuses a second run in one process;
  ``run_orbslam3_isolated`` runs each sequence in a fresh spawned process, which also survives
  ORB-SLAM3 crashes and its ``exit(-1)`` on bad settings.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue as queue_module
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from arcoord.common.datasets.euroc import EurocSequence, read_euroc
from arcoord.common.errors import ArcoordError, VocabularyError
from arcoord.common.geometry import make_transform, quat_wxyz_from_rotation, rotation_from_quat_wxyz
from arcoord.common.vocabulary import MAX_DEPTH, MAX_K
from arcoord.engines.orbslam3.settings import OrbExtractorSettings, write_settings

log = logging.getLogger(__name__)

Mode = Literal["mono", "mono_inertial"]
_STAMP_MATCH_NS = 1_000_000
_systems_created = 0  # ORB-SLAM3 systems made in this process (see the module docstring)


@dataclass(frozen=True, eq=False)
class LivePoses:
    """The tracker's output for every frame fed, as it ran (poses NaN where not valid)."""

    stamps_ns: np.ndarray  # (N,) int64
    T_world_cam: np.ndarray  # (N, 4, 4)
    states: tuple[str, ...]  # pyorbslam3 TrackingState names: NOT_INITIALIZED, OK, LOST, ...
    pose_valid: np.ndarray  # (N,) bool
    num_tracked_points: np.ndarray  # (N,) int64
    imu_initialized: np.ndarray  # (N,) bool, always False in monocular mode
    track_time_s: np.ndarray  # (N,) wall time of each track call
    load_time_s: float  # constructing the system: settings, vocabulary, threads

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def trajectory(self):
        """The valid live poses as an ``arcoord.common.trajectory.Trajectory`` of the camera."""
        from arcoord.common.trajectory import Trajectory

        valid = self.pose_valid
        T = self.T_world_cam[valid]
        return Trajectory(self.stamps_ns[valid], T[:, :3, 3], quat_wxyz_from_rotation(T[:, :3, :3]))


def claim_system() -> None:
    """Count the ORB-SLAM3 system about to be made; ``ArcoordError`` if this process made one already."""
    global _systems_created
    if _systems_created:
        raise ArcoordError(
            "ORB-SLAM3 already ran in this process and keeps static state between systems: "
            "run each system in its own process"
        )
    _systems_created += 1


def check_vocabulary_file(path: Path) -> None:
    """Fail early, with a message, on what would make ORB-SLAM3 exit or crash while loading."""
    if not path.is_file():
        raise VocabularyError(f"vocabulary file {path} does not exist")
    if path.suffix != ".txt":
        raise VocabularyError(f"{path}: ORB-SLAM3 loads text vocabularies from files named *.txt")
    with path.open() as f:
        header = f.readline().split()
    try:
        k, depth, scoring, weighting = (int(v) for v in header)
    except ValueError:
        raise VocabularyError(f"{path}: first line must be 'k L scoring weighting', got {' '.join(header)!r}") from None
    if not (0 <= k <= MAX_K and 1 <= depth <= MAX_DEPTH and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyError(f"{path}: header {header} is outside what ORB-SLAM3 accepts")


def _imu_rows(sequence: EurocSequence, t0_ns: int, t1_ns: int, shift_ns: int) -> np.ndarray:
    """IMU rows [t_s, gx, gy, gz, ax, ay, az] with camera-clock stamps in (t0_ns, t1_ns]."""
    chunk = sequence.imu_between(t0_ns + shift_ns, t1_ns + shift_ns)
    stamps_s = (chunk.stamps_ns - shift_ns) * 1e-9
    return np.column_stack([stamps_s, chunk.gyro_rad_s, chunk.accel_m_s2])


def _read_euroc_output(path: Path, frame_stamps_ns: np.ndarray):
    """ORB-SLAM3's EuRoC-style output (``t_ns x y z qx qy qz qw``) as (stamps_ns, T (M, 4, 4))."""
    if not path.is_file() or path.stat().st_size == 0:
        return None
    table = np.loadtxt(path, ndmin=2)
    if table.shape[0] == 0:
        return None
    stamps_f = table[:, 0]
    last = len(frame_stamps_ns) - 1
    right = np.clip(np.searchsorted(frame_stamps_ns, stamps_f), 0, last)
    left = np.clip(right - 1, 0, last)
    nearer_left = np.abs(frame_stamps_ns[left] - stamps_f) <= np.abs(frame_stamps_ns[right] - stamps_f)
    idx = np.where(nearer_left, left, right)
    if np.any(np.abs(frame_stamps_ns[idx] - stamps_f) > _STAMP_MATCH_NS):
        raise ArcoordError(f"{path}: ORB-SLAM3 wrote stamps that match no frame")
    quats_wxyz = table[:, [7, 4, 5, 6]]
    T = make_transform(rotation_from_quat_wxyz(quats_wxyz), table[:, 1:4])
    return frame_stamps_ns[idx], T


def _save_final_poses(slam, folder: Path, frame_stamps_ns: np.ndarray, tracked: bool):
    """The bundle-adjusted frame poses (stamps, T) after shutdown, or None without keyframes.

    ``SaveTrajectoryEuRoC`` reads an uninitialised map pointer when no map has a keyframe
    (seen as ``RuntimeError: Invalid argument`` or a segfault), so it is only called once the
    safe ``SaveKeyFrameTrajectoryTUM`` has shown keyframes in the current map.
    """
    if not tracked:  # initialisation makes the first keyframes and a valid pose together
        return None
    keyframes = folder / "keyframes_tum.txt"
    slam.save_keyframe_trajectory_tum(str(keyframes))
    if not keyframes.is_file() or not keyframes.read_text().strip():
        log.warning("ORB-SLAM3's current map has no keyframe (reset after a loss): final trajectory not saved")
        return None
    output = folder / "frames_euroc.txt"
    slam.save_trajectory_euroc(str(output))
    return _read_euroc_output(output, frame_stamps_ns)


def run_orbslam3(
    sequence: EurocSequence,
    vocabulary_path: str | Path,
    mode: Mode = "mono",
    progress: bool = True,
    max_frames: int | None = None,
    pace: float | None = 1.0,
    orb: OrbExtractorSettings = OrbExtractorSettings(),
):
    """Track every frame (with its IMU samples in inertial mode); return (live, final).

    ``live`` is a ``LivePoses``; ``final`` the bundle-adjusted per-frame trajectory after
    shutdown, as an ``arcoord.common.trajectory.Trajectory`` of T_ref_cam with ref the first
    keyframe's camera (monocular) or IMU frame (inertial; see the module docstring), or None when
    ORB-SLAM3 made no keyframe. In inertial mode frame i gets the IMU samples in
    (t_{i-1}, t_i], shifted to the camera clock by ``timeshift_cam_imu_s``; frame 0 gets one
    frame period of them.

    ``pace`` feeds the frames at that fraction of the camera's rate (1.0: real time, as ORB-SLAM3's
    own EuRoC examples do; 0.5: half speed; None: as fast as tracking goes). Local mapping (and the
    inertial initialisation in it) runs in a thread beside tracking and falls behind when frames come
    faster than the machine maps them; then keyframes are skipped and the inertial initialisation
    sees fewer of them. Stamps, and so ORB-SLAM3's own timing rules, do not depend on the pace.
    """
    import pyorbslam3
    from rich.progress import track

    from arcoord.common.trajectory import Trajectory

    if mode not in ("mono", "mono_inertial"):
        raise ArcoordError(f"mode must be 'mono' or 'mono_inertial', got {mode!r}")
    if _systems_created:
        raise ArcoordError(
            "ORB-SLAM3 already ran in this process and keeps static state between systems: "
            "use run_orbslam3_isolated (one fresh process per run)"
        )
    vocabulary_path = Path(vocabulary_path)
    check_vocabulary_file(vocabulary_path)
    inertial = mode == "mono_inertial"
    n = len(sequence) if max_frames is None else min(max_frames, len(sequence))
    if n == 0:
        raise ArcoordError(f"{sequence.root}: no frames to track")
    stamps = sequence.frame_stamps_ns[:n]
    shift_ns = int(round(sequence.imu_calibration.timeshift_cam_imu_s * 1e9))
    period_ns = int(round(1e9 / sequence.camera.rate_hz))

    T_world_cam = np.full((n, 4, 4), np.nan)
    states: list[str] = []
    valid = np.zeros(n, dtype=bool)
    points = np.zeros(n, dtype=np.int64)
    imu_ok = np.zeros(n, dtype=bool)
    track_time = np.zeros(n)
    with tempfile.TemporaryDirectory(prefix="arcoord-orbslam3-") as tmp:
        tmp = Path(tmp)
        imu_calibration = sequence.imu_calibration if inertial else None
        settings = write_settings(tmp / "settings.yaml", sequence.camera, imu_calibration, orb)
        sensor = pyorbslam3.Sensor.IMU_MONOCULAR if inertial else pyorbslam3.Sensor.MONOCULAR
        started = time.perf_counter()
        claim_system()
        slam = pyorbslam3.Slam(str(vocabulary_path), str(settings), sensor)
        load_time = time.perf_counter() - started
        log.info("ORB-SLAM3 %s ready in %.2f s (vocabulary %s)", mode, load_time, vocabulary_path.name)
        try:
            for i in track(range(n), description=f"ORB-SLAM3 {mode}", disable=not progress):
                t_ns = int(stamps[i])
                imu = None
                if inertial:
                    t_prev = int(stamps[i - 1]) if i > 0 else t_ns - period_ns
                    imu = _imu_rows(sequence, t_prev, t_ns, shift_ns)
                image = sequence.image(i)
                tick = time.perf_counter()
                result = slam.track_monocular(image, t_ns * 1e-9, imu=imu)
                track_time[i] = time.perf_counter() - tick
                if pace and i + 1 < n:
                    wait_s = (int(stamps[i + 1]) - t_ns) * 1e-9 / pace - track_time[i]
                    if wait_s > 0:
                        time.sleep(wait_s)
                states.append(result.state.name)
                points[i] = result.num_tracked_points
                if result.pose_valid:
                    valid[i] = True
                    T_world_cam[i] = np.asarray(result.pose_wc, dtype=np.float64)
                imu_ok[i] = inertial and slam.imu_initialized()
        finally:
            slam.shutdown()
        final_poses = _save_final_poses(slam, tmp, stamps, tracked=bool(valid.any()))

    live = LivePoses(stamps.copy(), T_world_cam, tuple(states), valid, points, imu_ok, track_time, load_time)
    log.info(
        "ORB-SLAM3 %s: %d/%d frames with a valid pose, mean track time %.1f ms",
        mode,
        int(valid.sum()),
        n,
        1e3 * float(track_time.mean()),
    )
    if final_poses is None:
        return live, None
    final_stamps, T_ref = final_poses
    if inertial:  # ORB-SLAM3 wrote T_b0_b: express it for the camera, T_b0_c = T_b0_b T_b_c
        T_imu_cam = np.linalg.inv(sequence.imu_calibration.T_body_imu) @ sequence.camera.T_body_cam
        T_ref = T_ref @ T_imu_cam
    final = Trajectory(final_stamps, T_ref[:, :3, 3], quat_wxyz_from_rotation(T_ref[:, :3, :3]))
    return live, final


def _run_in_child(queue, function, args: tuple, log_path: str | None) -> None:
    if log_path:  # ORB-SLAM3 prints to the process's stdout/stderr: send both to the log file
        import os

        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
    try:
        queue.put(("ok", function(*args)))
    except BaseException as exc:  # report every failure to the parent, which re-raises it
        queue.put(("error", f"{type(exc).__name__}: {exc}"))


def run_isolated(function, *args, log_path: str | Path | None = None):
    """``function(*args)`` (a module-level function, picklable result) in a spawned process, so an ORB-SLAM3 crash
    or ``exit`` cannot kill the caller and every run gets a fresh system. ``log_path``: a file that receives
    ORB-SLAM3's own console output (otherwise it goes to ours)."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    process = context.Process(
        target=_run_in_child, args=(queue, function, args, None if log_path is None else str(log_path))
    )
    process.start()
    try:
        while True:
            try:
                status, payload = queue.get(timeout=1.0)
                break
            except queue_module.Empty:
                if not process.is_alive():
                    try:
                        status, payload = queue.get(timeout=1.0)
                        break
                    except queue_module.Empty:
                        raise ArcoordError(
                            f"ORB-SLAM3 process died with exit code {process.exitcode} (negative: killed by signal)"
                        ) from None
    except KeyboardInterrupt:
        process.terminate()
        raise
    finally:
        process.join(timeout=30)
    if status == "error":
        raise ArcoordError(f"ORB-SLAM3 run failed: {payload}")
    return payload


def _run_orbslam3_on(mav0: str, vocabulary_path: str, kwargs: dict):
    return run_orbslam3(read_euroc(mav0), vocabulary_path, **kwargs)


def run_orbslam3_isolated(
    sequence: EurocSequence, vocabulary_path: str | Path, log_path: str | Path | None = None, **kwargs
):
    """``run_orbslam3`` in a spawned process (``run_isolated``)."""
    args = (str(sequence.mav0), str(vocabulary_path), {"progress": False, **kwargs})
    return run_isolated(_run_orbslam3_on, *args, log_path=log_path)


def live_engine_outputs(mav0: str, vocabulary_path: str, inertial: bool, pace: float | None = 1.0) -> dict:
    """The live ``OrbSlam3Engine`` (default settings) over a sequence through ``run_offline`` at ``pace`` x camera
    rate (its mapping threads run beside tracking, as live): per-frame arrays. For ``run_isolated``."""
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.engines.offline import run_offline
    from arcoord.engines.orbslam3.engine import OrbSlam3Engine

    sequence = read_euroc(mav0)
    engine = OrbSlam3Engine("offline", DeviceCalibration.of_sequence(sequence), vocabulary_path, inertial=inertial)
    try:
        run = run_offline(engine, sequence, pace=pace)
    finally:
        engine.close()
    return {
        "stamp_ns": run.stamps_ns,
        "valid": run.valid,
        "metric": np.array([o.metric for o in run.outputs], bool),
        "epoch": np.array([o.map_epoch for o in run.outputs], np.int64),
        "state": np.array([o.state for o in run.outputs]),
        "T": [o.T_local_body for o in run.outputs],
        "track_s": np.asarray(run.ms_per_frame) / 1e3,
    }

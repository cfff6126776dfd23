"""The engine's module wrapper: frames from the bus into a latest-frame-wins slot, one tracking thread, poses out.

The engine never sees a queue. When it is slower than the camera, the slot keeps only the newest
frame; a replaced frame's IMU samples are merged into its successor, so an inertial engine still
integrates every sample (up to ``MAX_MERGED_IMU_SAMPLES``, the newest: an engine stuck for long, or a
device flooding IMU, loses the oldest, counted, rather than growing the slot). An engine that raises on a
frame gets that frame reported as LOST and the next one as usual; a crash inside a native library ends the
process (the orchestrator restarts it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from arcoord.common import keys
from arcoord.common.bus import parse, realtime_publisher, reliable_publisher
from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.errors import ArcoordError, BusError
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import set_pose
from arcoord.common.service import run_module
from arcoord.common.settings import DeviceServiceSettings
from arcoord.common.telemetry import RateLimitedLog, stamp
from arcoord.engines.base import Engine, EngineInput, EngineKeyframe, EngineOutput, EpochLink

log = logging.getLogger(__name__)

_LABELS = ("space", "device", "engine")
FRAMES_IN = Counter("arcoord_engine_frames_received_total", "Frames received", _LABELS)
FRAMES_TRACKED = Counter("arcoord_engine_frames_tracked_total", "Frames given to the engine", _LABELS)
FRAMES_DROPPED = Counter(
    "arcoord_engine_frames_dropped_total", "Frames replaced by a newer one before the engine took them", _LABELS
)
ERRORS = Counter("arcoord_engine_errors_total", "Frames the engine raised on", _LABELS)
REJECTED = Counter("arcoord_engine_rejected_total", "Frames rejected before tracking", (*_LABELS, "reason"))
POSES_VALID = Counter("arcoord_engine_poses_valid_total", "Poses published with pose_valid", _LABELS)
IMU_DROPPED = Counter(
    "arcoord_engine_imu_dropped_total", "IMU samples of skipped frames dropped: over the merge bound", _LABELS
)
KEYFRAMES = Counter("arcoord_engine_keyframes_published_total", "Keyframes published for the global map", _LABELS)
# The map epochs an engine process may count before a restart of it (generation g) starts at g * this.
EPOCHS_PER_GENERATION = 1 << 16
MAP_EPOCH = Gauge("arcoord_engine_map_epoch", "The engine's current map epoch", _LABELS)
TRACK_MS = Histogram(
    "arcoord_engine_track_ms",
    "Engine time per frame (ms)",
    _LABELS,
    buckets=(2, 5, 10, 15, 20, 25, 30, 40, 50, 75, 100, 150, 250, 500),
)

# 10 s of IMU at 400 Hz: more than any engine integrates across a gap, and the merge is linear in it per frame
MAX_MERGED_IMU_SAMPLES = 4000

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """A one-item hand-over where the newest item wins; ``merge(old, new)`` folds a replaced item into the new.

    ``put`` never blocks; ``take`` waits for an item. ``dropped`` counts replaced items.
    """

    def __init__(self, merge: Callable[[T, T], T] | None = None):
        self._merge = merge
        self._item: T | None = None
        self._full = False
        self._closed = False
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Offer ``item``; return True if it replaced one the taker had not taken yet."""
        with self._cond:
            replaced = self._full
            if replaced:
                self.dropped += 1
                if self._merge is not None:
                    item = self._merge(self._item, item)
            self._item, self._full = item, True
            self._cond.notify()
            return replaced

    def take(self, timeout_s: float | None = None) -> T | None:
        """The newest item (removed from the slot), or None after ``timeout_s`` or once closed."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._full or self._closed, timeout_s) or not self._full:
                return None
            item, self._item, self._full = self._item, None, False
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


class FrameMerge:
    """The slot's merge: ``newer`` with ``older``'s IMU samples before its own (a stamp kept once), at most
    ``max_imu_samples`` of them; the oldest go first, counted in ``imu_dropped`` and passed to ``on_drop``."""

    def __init__(self, max_imu_samples: int = MAX_MERGED_IMU_SAMPLES, on_drop: Callable[[int], None] | None = None):
        self.max_imu_samples = int(max_imu_samples)
        self.imu_dropped = 0
        self._on_drop = on_drop or (lambda n: None)

    def __call__(self, older: bus_pb2.Frame, newer: bus_pb2.Frame) -> bus_pb2.Frame:
        own = {s.stamp_ns for s in newer.imu}
        samples = [s for s in older.imu if s.stamp_ns not in own] + list(newer.imu)
        samples.sort(key=lambda s: s.stamp_ns)
        excess = len(samples) - self.max_imu_samples
        if excess > 0:
            samples = samples[excess:]
            self.imu_dropped += excess
            self._on_drop(excess)
        del newer.imu[:]
        newer.imu.extend(samples)
        return newer


def frame_imu(frame: bus_pb2.Frame) -> ImuSamples:
    n = len(frame.imu)
    stamps = np.fromiter((s.stamp_ns for s in frame.imu), np.int64, n)
    gyro = np.array([(s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z) for s in frame.imu]).reshape(n, 3)
    accel = np.array([(s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z) for s in frame.imu]).reshape(n, 3)
    return ImuSamples(stamps, gyro, accel)


def keyframe_message(
    keyframe: EngineKeyframe, header: bus_pb2.Header, engine: str, map_epoch: int, metric: bool, calibration,
    gravity_aligned: bool = False,
) -> bus_pb2.Keyframe:
    """The bus ``Keyframe`` of an engine's keyframe: its camera's intrinsics and ``T_body_cam`` from ``calibration``."""
    camera = calibration.camera
    message = bus_pb2.Keyframe(
        engine=engine,
        map_epoch=map_epoch,
        keyframe_id=int(keyframe.keyframe_id),
        descriptors=np.ascontiguousarray(keyframe.descriptors, np.uint8).tobytes(),
        descriptor_bytes=int(keyframe.descriptors.shape[1]) if keyframe.descriptors.ndim == 2 else 0,
        fx_px=camera.fu,
        fy_px=camera.fv,
        cx_px=camera.cu,
        cy_px=camera.cv,
        metric=metric,
        gravity_aligned=gravity_aligned,
        keypoint_scale_factor=float(keyframe.scale_factor),
    )
    message.header.CopyFrom(header)
    del message.header.trace[:]
    set_pose(message.T_local_cam, keyframe.T_local_cam)
    set_pose(message.T_body_cam, camera.T_body_cam)
    for (x, y), octave, angle, landmark in zip(
        keyframe.keypoints_px, keyframe.octaves, keyframe.angles_deg, keyframe.landmark_ids
    ):
        message.keypoints.add(x_px=float(x), y_px=float(y), octave=int(octave), angle_deg=float(angle),
                              landmark_id=int(landmark))  # fmt: skip
    for landmark, (x, y, z) in zip(keyframe.landmark_ids_unique, keyframe.landmarks_local_m):
        point = message.landmarks.add(id=int(landmark))
        point.position_local_m.x, point.position_local_m.y, point.position_local_m.z = float(x), float(y), float(z)
    return message


def epoch_link_message(link: EpochLink, epoch_base: int = 0) -> bus_pb2.EpochLink:
    """The bus ``EpochLink`` of an engine's (its previous epoch counted from ``epoch_base``, as the pose's)."""
    message = bus_pb2.EpochLink(
        previous_epoch=epoch_base + int(link.previous_epoch), sigma_m=float(link.sigma_m),
        sigma_deg=float(link.sigma_deg),
    )
    set_pose(message.T_previous_current, link.T_previous_current)
    return message


class EngineModule:
    """Runs ``engine`` on one device's frames and publishes its poses and keyframes; ``close()`` stops it.

    ``settings.device_calibration`` (an engine's settings carry one) gives the keyframes' intrinsics.
    """

    def __init__(self, session: zenoh.Session, settings: DeviceServiceSettings, engine: Engine):
        self.settings = settings
        self.engine = engine
        self.name = engine.name
        self.service = f"engine:{engine.name}"
        space, device = settings.space, settings.device
        labels = {"space": space, "device": device, "engine": self.name}
        self._labels = labels
        self._m_in = FRAMES_IN.labels(**labels)
        self._m_tracked = FRAMES_TRACKED.labels(**labels)
        self._m_dropped = FRAMES_DROPPED.labels(**labels)
        self._m_errors = ERRORS.labels(**labels)
        self._m_valid = POSES_VALID.labels(**labels)
        self._m_keyframes = KEYFRAMES.labels(**labels)
        self._calibration = getattr(settings, "device_calibration", None)
        self._m_epoch = MAP_EPOCH.labels(**labels)
        self._m_track_ms = TRACK_MS.labels(**labels)
        self._warn = RateLimitedLog(log)
        self._epoch = 0
        self._epoch_base = EPOCHS_PER_GENERATION * settings.generation
        self._link: tuple[int, bus_pb2.EpochLink] | None = None  # (bus epoch, its link): on each of its poses
        self._m_imu_dropped = IMU_DROPPED.labels(**labels)
        self._slot: LatestSlot[bus_pb2.Frame] = LatestSlot(FrameMerge(on_drop=self._imu_dropped))
        self._stop = threading.Event()
        self._publisher = realtime_publisher(session, keys.engine_pose(space, device, self.name))
        self._keyframe_publisher = reliable_publisher(session, keys.keyframe(space, device, self.name))
        self._thread = threading.Thread(target=self._run, name=f"{self.service}-{device}", daemon=True)
        self._thread.start()
        self._subscriber = session.declare_subscriber(keys.frame(space, device), self._on_frame)

    @property
    def frames_dropped(self) -> int:
        return self._slot.dropped

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            frame = parse(bus_pb2.Frame, sample)
        except BusError as exc:
            self._reject("bad_frame", str(exc))
            return
        stamp(frame.header, self.service, "received")
        self._m_in.inc()
        if self._slot.put(frame):
            self._m_dropped.inc()

    def _imu_dropped(self, count: int) -> None:
        self._m_imu_dropped.inc(count)
        self._warn.warning("imu_dropped", "%s: %d IMU samples of skipped frames dropped (over %d while the engine "
                           "was busy)", self.service, count, MAX_MERGED_IMU_SAMPLES)  # fmt: skip

    def _run(self) -> None:
        while not self._stop.is_set():
            frame = self._slot.take(timeout_s=0.1)
            if frame is not None:
                try:
                    self._track(frame)
                except Exception:  # a bug of this wrapper: keep serving, with the traceback
                    log.exception("%s: frame %d not handled", self.service, frame.header.frame_seq)

    def _track(self, frame: bus_pb2.Frame) -> None:
        stamp(frame.header, self.service, "started")
        if len(frame.gray8) != frame.width * frame.height or not frame.width:
            self._reject("size", f"frame {frame.header.frame_seq}: {len(frame.gray8)} bytes for {frame.width}x"
                                 f"{frame.height}")  # fmt: skip
            return
        inp = EngineInput(
            stamp_ns=int(frame.header.capture_stamp_ns),
            gray=np.frombuffer(frame.gray8, np.uint8).reshape(frame.height, frame.width),
            imu=frame_imu(frame),
            frame_seq=int(frame.header.frame_seq),
            blur=float(frame.blur_laplacian_var),
        )
        self._m_tracked.inc()
        started = time.perf_counter()
        try:
            out = self.engine.track(inp)
        except Exception as exc:  # any engine failure is one lost frame, never the end of the service
            self._m_errors.inc()
            kind = "" if isinstance(exc, ArcoordError) else f"{type(exc).__name__}: "
            self._warn.warning("track", "%s failed on frame %d: %s%s", self.service, inp.frame_seq, kind, exc)
            out = EngineOutput.lost(self._epoch)
        processing_ms = 1e3 * (time.perf_counter() - started)
        self._m_track_ms.observe(processing_ms)
        stamp(frame.header, self.service, "tracked")
        self._epoch = out.map_epoch
        epoch = self._epoch_base + out.map_epoch  # a restarted engine's maps are new maps
        self._m_epoch.set(epoch)
        if out.epoch_link is not None:
            self._link = (epoch, epoch_link_message(out.epoch_link, self._epoch_base))
        pose = bus_pb2.EnginePose(
            engine=self.name,
            map_epoch=epoch,
            state=bus_pb2.TrackingState.Value(f"TRACKING_STATE_{out.state}"),
            pose_valid=out.pose_valid,
            metric=out.metric,
            health=bus_pb2.EngineHealth(
                tracked_features=out.health.tracked_features,
                inliers=out.health.inliers,
                residual_px=out.health.residual_px,
                keyframes=out.health.keyframes,
            ),
            processing_ms=processing_ms,
            frames_dropped=self._slot.dropped,
            gravity_aligned=out.gravity_aligned,
        )
        if self._link is not None and self._link[0] == epoch:
            pose.epoch_link.CopyFrom(self._link[1])
        pose.header.CopyFrom(frame.header)
        if out.pose_valid:
            set_pose(pose.T_local_body, out.T_local_body)
            self._m_valid.inc()
        stamp(pose.header, self.service, "published")
        self._publisher.put(pose.SerializeToString())
        if out.keyframe is not None and self._calibration is not None:
            self._publish_keyframe(out.keyframe, pose.header, epoch, out.metric, out.gravity_aligned)

    def _publish_keyframe(self, keyframe: EngineKeyframe, header: bus_pb2.Header, epoch: int, metric: bool,
                          gravity_aligned: bool) -> None:  # fmt: skip
        try:
            message = keyframe_message(keyframe, header, self.name, epoch, metric, self._calibration, gravity_aligned)
        except Exception as exc:  # a malformed keyframe of the engine: the pose went out, the keyframe does not
            self._reject("bad_keyframe", f"keyframe {keyframe.keyframe_id}: {type(exc).__name__}: {exc}")
            return
        self._keyframe_publisher.put(message.SerializeToString())
        self._m_keyframes.inc()

    def _reject(self, reason: str, message: str) -> None:
        REJECTED.labels(**self._labels, reason=reason).inc()
        self._warn.warning(reason, "%s: %s", self.service, message)

    def close(self) -> None:
        """Stop taking frames, finish the one in hand, close the engine."""
        self._subscriber.undeclare()
        self._stop.set()
        self._slot.close()
        self._thread.join(timeout=30.0)
        self.engine.close()


VOCABULARY_READ_BYTES = 1 << 20


def warm() -> None:
    """What an idle pooled engine does before it has a device (``arcoord.common.service.serve_pooled``): its
    engine's package imported (gtsam, pyorbslam3, OpenCV) and its vocabulary file read once into the page cache;
    the engine itself is built on assignment, from the device's calibration."""
    import importlib

    from arcoord.common.settings import load_settings
    from arcoord.engines.registry import preset
    from arcoord.engines.settings import IdleEngineSettings

    settings = load_settings(IdleEngineSettings)
    p = preset(settings.engine)
    for module in ((f"arcoord.engines.{p.package}.engine",) if p.package else ()) + p.lazy_imports:
        importlib.import_module(module)
    if settings.vocabulary is not None and settings.vocabulary.is_file():
        with settings.vocabulary.open("rb") as f:
            while f.read(VOCABULARY_READ_BYTES):
                pass


def main(settings, stop_event: threading.Event | None = None, control=None) -> None:
    """Build the engine of ``settings.engine`` and run it until SIGTERM/SIGINT (or ``stop_event``); ``control``: an
    assigned pooled process's control server."""
    from arcoord.engines.registry import build_engine, preset

    preset(settings.engine)  # an unknown preset fails before anything starts

    def start(session):
        engine = build_engine(settings.engine, settings.device_calibration, settings.vocabulary)
        return EngineModule(session, settings, engine)

    run_module(f"engine:{settings.engine}", settings, {"engine": settings.engine}, start, stop_event, control=control)

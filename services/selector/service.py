"""The selector's module wrapper: engine poses and frame metadata in, the device's SelectedPose out.

It reads ``engine_poses`` and ``frame_meta`` only, never frames. Selection is under a millisecond of work
(forwarding: microseconds; the learned policy: about 0.3 ms a frame after a pose arrives, and 0.2 ms for the
frame's own features when its metadata does, before its poses), so it runs in the Zenoh callbacks: each
engine pose that arrives is offered to the policy at once.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict

import numpy as np
import zenoh
from prometheus_client import Counter

from arcoord.common import keys
from arcoord.common.bus import parse, realtime_publisher
from arcoord.common.errors import ArcoordError, BusError, KeyExprError
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.common.service import run_module
from arcoord.common.telemetry import RateLimitedLog, stamp
from arcoord.selector.select import EngineEstimate, ForwardingPolicy, FrameFeatures, Selection, SelectionPolicy
from arcoord.selector.settings import SHIPPED_MODELS, SelectorSettings, parse_engine_names

log = logging.getLogger(__name__)

SERVICE = "selector"
_LABELS = ("space", "device")
POSES_IN = Counter("arcoord_selector_poses_received_total", "Engine poses received", (*_LABELS, "engine"))
POSES_OUT = Counter("arcoord_selector_poses_published_total", "Selected poses published", (*_LABELS, "source"))
SWITCHES = Counter("arcoord_selector_switches_total", "Changes of the engine forwarded", _LABELS)
META_IN = Counter("arcoord_selector_frame_meta_received_total", "Frame metadata received", _LABELS)
REJECTED = Counter("arcoord_selector_rejected_total", "Messages ignored", (*_LABELS, "reason"))

_FEATURES_KEPT = 64  # frames of metadata kept for poses still to come


def estimate_of(pose: bus_pb2.EnginePose, engine: str) -> EngineEstimate:
    return EngineEstimate(
        engine=engine,
        frame_seq=int(pose.header.frame_seq),
        capture_stamp_ns=int(pose.header.capture_stamp_ns),
        map_epoch=int(pose.map_epoch),
        state=bus_pb2.TrackingState.Name(pose.state).removeprefix("TRACKING_STATE_"),
        pose_valid=bool(pose.pose_valid),
        T_local_body=pose_matrix(pose.T_local_body) if pose.pose_valid else None,
        metric=bool(pose.metric),
        tracked_features=int(pose.health.tracked_features),
        inliers=int(pose.health.inliers),
        residual_px=float(pose.health.residual_px),
        processing_ms=float(pose.processing_ms),
    )


def features_of(meta: bus_pb2.FrameMeta) -> FrameFeatures:
    return FrameFeatures(
        frame_seq=int(meta.header.frame_seq),
        blur_laplacian_var=float(meta.blur_laplacian_var),
        imu_samples=len(meta.imu),
        keyframe=bool(meta.keyframe),
        capture_stamp_ns=int(meta.header.capture_stamp_ns),
        imu_stamps_ns=np.array([m.stamp_ns for m in meta.imu], np.int64),
        gyro_rad_s=np.array([(m.gyro_rad_s.x, m.gyro_rad_s.y, m.gyro_rad_s.z) for m in meta.imu], float).reshape(-1, 3),
        accel_m_s2=np.array([(m.accel_m_s2.x, m.accel_m_s2.y, m.accel_m_s2.z) for m in meta.imu], float).reshape(-1, 3),
    )


def selected_pose(selection: Selection, header: bus_pb2.Header, T_body_cam: np.ndarray) -> bus_pb2.SelectedPose:
    """The SelectedPose of ``selection``: its body poses as camera poses (``T_x_cam = T_x_body @ T_body_cam``)."""
    out = bus_pb2.SelectedPose(
        source=selection.source,
        pose_valid=selection.pose_valid,
        global_valid=selection.global_valid,
        predicted_error_m=selection.predicted_error_m,
        metric=selection.metric,
    )
    out.header.CopyFrom(header)
    if selection.T_local_body is not None:
        set_pose(out.T_local_cam, selection.T_local_body @ T_body_cam)
    if selection.T_global_body is not None:
        set_pose(out.T_global_cam, selection.T_global_body @ T_body_cam)
    return out


def default_policy(settings: SelectorSettings) -> SelectionPolicy:
    """The learned policy if ``selector_model`` names a model, else forwarding in ``engines`` order.

    ``shipped`` (the default) takes the shipped model over the device's engines; an engine set none reads (one
    engine, say) forwards, with an info line: nothing is wrong. A named model that fails is an error line.
    """
    forwarding = ForwardingPolicy(settings.engine_names, settings.max_lag_frames)
    source = settings.selector_model
    if not source:
        return forwarding
    from arcoord.selector.learned import LearnedPolicy
    from arcoord.selector.model import find_model, find_shipped_model
    from arcoord.selector.switching import SwitchSettings

    if source == SHIPPED_MODELS:
        try:
            model, shipped = find_shipped_model(settings.engine_names)
        except ArcoordError as exc:
            log.info("selector: %s; forwarding", exc)
            return forwarding
        source = str(shipped)
    else:
        try:
            model = find_model(source, settings.engine_names)
        except ArcoordError as exc:  # the device keeps a pose: forwarding, with one clear line
            log.error("selector: %s; forwarding instead", exc)
            return forwarding
    if settings.engine_names and set(settings.engine_names) != set(model.engines):
        log.error("selector: ARCOORD_ENGINES %s but the selector model %s reads %s; forwarding instead",
                  ",".join(settings.engine_names), source, ",".join(model.engines))  # fmt: skip
        return forwarding
    switch = SwitchSettings(settings.switch_hysteresis, settings.min_dwell_frames, fuse=settings.fuse,
                            anchor=settings.anchor)  # fmt: skip
    log.info("selector: learned policy, model %s over %s%s", source, ", ".join(model.engines),
             ", anchored" if switch.anchor else "")  # fmt: skip
    return LearnedPolicy(model, switch, settings.max_lag_frames)


class SelectorModule:
    """Selects one device's pose from its engines' poses; ``close()`` stops it."""

    def __init__(self, session: zenoh.Session, settings: SelectorSettings, policy: SelectionPolicy | None = None):
        self.settings = settings
        space, device = settings.space, settings.device
        self._labels = {"space": space, "device": device}
        calibration = settings.device_calibration
        self._T_body_cam = np.eye(4) if calibration is None else np.asarray(calibration.camera.T_body_cam, float)
        self._engines = settings.engine_names
        self.policy = policy or default_policy(settings)
        if getattr(self.policy, "engines", None) and not self._engines:
            self._engines = tuple(self.policy.engines)
        self._m_meta = META_IN.labels(**self._labels)
        self._m_switches = SWITCHES.labels(**self._labels)
        self._warn = RateLimitedLog(log)
        self._lock = threading.Lock()
        self._latest: dict[str, EngineEstimate] = {}
        self._features: OrderedDict[int, FrameFeatures] = OrderedDict()
        self._source: str | None = None
        self._publisher = realtime_publisher(session, keys.selected_pose(space, device))
        self._subscribers = [
            session.declare_subscriber(keys.frame_meta(space, device), self._on_meta),
            session.declare_subscriber(keys.engine_poses(space, device), self._on_pose),
        ]

    @staticmethod
    def params(settings: SelectorSettings) -> dict[str, str]:
        return {"engines": settings.engines}

    def configure(self, changes: dict[str, str]) -> None:
        if "engines" in changes:
            try:
                engines = parse_engine_names(changes["engines"])
            except KeyExprError as exc:
                raise ValueError(str(exc)) from None
            with self._lock:
                self._engines = engines
                self._latest = {k: v for k, v in self._latest.items() if not engines or k in engines}
                if isinstance(self.policy, ForwardingPolicy):
                    self.policy.preference = list(engines)

    def _on_meta(self, sample: zenoh.Sample) -> None:
        try:
            meta = parse(bus_pb2.FrameMeta, sample)
        except BusError as exc:
            self._reject("bad_frame_meta", str(exc))
            return
        self._m_meta.inc()
        features = features_of(meta)
        with self._lock:
            self._features[int(meta.header.frame_seq)] = features
            self.policy.observe_frame(features)
            while len(self._features) > _FEATURES_KEPT:
                self._features.popitem(last=False)

    def _on_pose(self, sample: zenoh.Sample) -> None:
        engine = str(sample.key_expr).rsplit("/", 1)[-1]  # the key names the engine (access rules are per key)
        try:
            pose = parse(bus_pb2.EnginePose, sample)
        except BusError as exc:
            self._reject("bad_pose", str(exc))
            return
        if pose.engine and pose.engine != engine:
            self._reject("engine_mismatch", f"pose of {pose.engine!r} published on {sample.key_expr}")
            return
        stamp(pose.header, SERVICE, "received")
        with self._lock:
            if self._engines and engine not in self._engines:
                return
            POSES_IN.labels(**self._labels, engine=engine).inc()
            estimate = estimate_of(pose, engine)
            self._latest[engine] = estimate
            selection = self.policy.select(dict(self._latest), estimate, self._features.get(estimate.frame_seq))
            if selection is None:
                return
            if self._source is not None and selection.source != self._source:
                self._m_switches.inc()
                log.info("selector: %s -> %s at frame %d", self._source, selection.source, selection.frame_seq)
            self._source = selection.source
        out = selected_pose(selection, pose.header, self._T_body_cam)
        stamp(out.header, SERVICE, "published")
        self._publisher.put(out.SerializeToString())
        POSES_OUT.labels(**self._labels, source=selection.source).inc()

    def _reject(self, reason: str, message: str) -> None:
        REJECTED.labels(**self._labels, reason=reason).inc()
        self._warn.warning(reason, "selector: %s", message)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def main(settings: SelectorSettings, stop_event: threading.Event | None = None) -> None:
    """Run the selector until SIGTERM/SIGINT, or until ``stop_event`` is set (in-process runs: no signals)."""
    run_module(SERVICE, settings, SelectorModule.params(settings), lambda s: SelectorModule(s, settings), stop_event)

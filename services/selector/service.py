"""The selector's module wrapper: engine poses, frame metadata and alignments in, the device's SelectedPose out.

It reads ``engine_poses``, ``frame_meta`` and the global map's alignments of the device's maps, never frames.
Selection is under a millisecond of work (forwarding: microseconds; the learned policy: about 0.3 ms a frame
after a pose arrives, and 0.2 ms for the frame's own features when its metadata does, before its poses), so it
runs in the Zenoh callbacks: each engine pose that arrives is offered to the policy at once. Each selection is
placed in the space's frame (``globalpose``) from the alignments held: the subscription's, and the global map's
answers to one query at start (a selector that starts late gets the current ones; answers after the first
poses are fine).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict

import numpy as np
import zenoh
from prometheus_client import Counter

from arcoord.common import keys
from arcoord.common.bus import parse, realtime_publisher
from arcoord.common.errors import ArcoordError, BusError, KeyExprError
from arcoord.common.limits import MAX_COORDINATE_M, MAX_SIGMA_DEG, MAX_SIGMA_M
from arcoord.common.pb import bus_pb2
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.common.service import run_module
from arcoord.common.telemetry import RateLimitedLog, stamp
from arcoord.selector.globalpose import GlobalOutput, GlobalPose, GlobalPoseSettings
from arcoord.selector.select import EngineEstimate, ForwardingPolicy, FrameFeatures, Selection, SelectionPolicy
from arcoord.selector.settings import SHIPPED_MODELS, SelectorSettings, parse_engine_names

log = logging.getLogger(__name__)

SERVICE = "selector"
_LABELS = ("space", "device")
POSES_IN = Counter("arcoord_selector_poses_received_total", "Engine poses received", (*_LABELS, "engine"))
POSES_OUT = Counter("arcoord_selector_poses_published_total", "Selected poses published", (*_LABELS, "source"))
SWITCHES = Counter("arcoord_selector_switches_total", "Changes of the engine forwarded", _LABELS)
META_IN = Counter("arcoord_selector_frame_meta_received_total", "Frame metadata received", _LABELS)
ALIGNMENTS_IN = Counter("arcoord_selector_alignments_received_total",
                        "Alignments of the device's maps received (live or answering the start-up query)",
                        (*_LABELS, "engine"))  # fmt: skip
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


def selected_pose(
    selection: Selection,
    header: bus_pb2.Header,
    T_body_cam: np.ndarray,
    placed: GlobalOutput | None = None,
    alignment_version: int = 0,
) -> bus_pb2.SelectedPose:
    """The SelectedPose of ``selection``: its body pose as the camera's (``T_out_cam = T_out_body @ T_body_cam``)
    and, where ``placed`` is valid, in the space's frame (``T_global_cam = T_global_out T_out_body T_body_cam``).
    Without a placement ``T_global_cam`` stays unset: nothing meaningless to misuse."""
    out = bus_pb2.SelectedPose(
        source=selection.source,
        pose_valid=selection.pose_valid,
        predicted_error_m=selection.predicted_error_m,
        metric=selection.metric,
        alignment_version=alignment_version,
    )
    out.header.CopyFrom(header)
    if selection.T_local_body is not None:
        set_pose(out.T_local_cam, selection.T_local_body @ T_body_cam)
    if placed is not None and placed.valid and selection.T_local_body is not None:
        out.global_valid = True
        set_pose(out.T_global_cam, placed.T_global_out @ selection.T_local_body @ T_body_cam)
        out.global_error_m = placed.error_m
    return out


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _pose_problem(pose: bus_pb2.Pose) -> str | None:
    p, q = pose.position_m, (pose.qw, pose.qx, pose.qy, pose.qz)
    if not _finite(p.x, p.y, p.z, *q):
        return "a non-finite pose"
    if max(abs(p.x), abs(p.y), abs(p.z)) > MAX_COORDINATE_M:
        return f"a position beyond {MAX_COORDINATE_M:g} m"
    if abs(math.sqrt(sum(v * v for v in q)) - 1.0) > 1e-3:
        return "a quaternion that is not a unit one"
    return None


def _engine_pose_problem(pose: bus_pb2.EnginePose) -> str | None:
    if pose.state not in bus_pb2.TrackingState.values():  # proto3 parses any number into an enum field
        return f"tracking state {pose.state} is not one of the contract's"
    if not _finite(pose.health.residual_px, pose.processing_ms):
        return f"residual {pose.health.residual_px} px, processing {pose.processing_ms} ms"
    return _pose_problem(pose.T_local_body) if pose.pose_valid else None


def alignment_problem(alignment: bus_pb2.Alignment, space: str, device: str, engine: str, epoch: int):
    """(reason, message) if ``alignment``, received on the key of (space, device, engine, epoch), must be ignored."""
    if (alignment.space, alignment.device) != (space, device):
        return "alignment_of_another_device", (f"alignment of {alignment.space}/{alignment.device} on the key of "
                                               f"{space}/{device}/{engine}/{epoch}")  # fmt: skip
    if (alignment.engine, alignment.map_epoch) != (engine, epoch):
        return "bad_alignment", (f"alignment of {alignment.engine} epoch {alignment.map_epoch} on the key of "
                                 f"{engine}/{epoch}")  # fmt: skip
    if not alignment.valid:
        return None  # the rest is stale by the contract: nothing else to check
    problem = _pose_problem(alignment.T_global_local)
    if problem is None and not (_finite(alignment.sigma_m, alignment.sigma_deg)
                                and 0 <= alignment.sigma_m <= MAX_SIGMA_M
                                and 0 <= alignment.sigma_deg <= MAX_SIGMA_DEG):  # fmt: skip
        problem = f"sigmas {alignment.sigma_m} m, {alignment.sigma_deg} deg"
    if problem is None and alignment.scale not in (0.0, 1.0):  # 0: unset; only metric maps are placed, rigidly
        problem = f"scale {alignment.scale} (a rigid placement needs 1)"
    return None if problem is None else ("bad_alignment", f"alignment of {device}/{engine}/{epoch}: {problem}")


def _link_problem(link: bus_pb2.EpochLink, epoch: int) -> str | None:
    if link.previous_epoch == epoch:
        return "it names its own epoch"
    if not (_finite(link.sigma_m, link.sigma_deg) and 0 <= link.sigma_m <= MAX_SIGMA_M
            and 0 <= link.sigma_deg <= MAX_SIGMA_DEG):  # fmt: skip
        return f"sigmas {link.sigma_m} m, {link.sigma_deg} deg"
    return _pose_problem(link.T_previous_current)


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
        self.global_pose = GlobalPose(GlobalPoseSettings(max_lag_frames=settings.max_lag_frames),
                                      T_body_display=self._T_body_cam)
        self._placed = False
        self._publisher = realtime_publisher(session, keys.selected_pose(space, device))
        self._subscribers = [
            session.declare_subscriber(keys.frame_meta(space, device), self._on_meta),
            session.declare_subscriber(keys.engine_poses(space, device), self._on_pose),
            session.declare_subscriber(keys.alignments_of_device(space, device), self._on_alignment),
        ]
        # after the subscription, so nothing published in between is missed; a late answer loses to a newer
        # version already held (GlobalPose.observe_alignment)
        session.get(keys.alignments_of_device(space, device), self._on_alignment_reply)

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
                for engine in [k for k in self._latest if engines and k not in engines]:
                    del self._latest[engine]
                    self.global_pose.forget(engine)
                if isinstance(self.policy, ForwardingPolicy):
                    self.policy.preference = list(engines)

    def _on_meta(self, sample: zenoh.Sample) -> None:
        try:
            meta = parse(bus_pb2.FrameMeta, sample)
        except BusError as exc:
            self._reject("bad_frame_meta", str(exc))
            return
        imu = [(m.gyro_rad_s.x, m.gyro_rad_s.y, m.gyro_rad_s.z, m.accel_m_s2.x, m.accel_m_s2.y, m.accel_m_s2.z)
               for m in meta.imu]  # fmt: skip
        if not _finite(meta.blur_laplacian_var, *(v for sample in imu for v in sample)):
            self._reject("bad_frame_meta", f"frame {meta.header.frame_seq}: a non-finite blur or IMU value")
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
        if problem := _engine_pose_problem(pose):  # an engine's NaN must not reach the policy, nor the device
            self._reject("bad_engine_pose", f"pose of {engine} for frame {pose.header.frame_seq}: {problem}")
            return
        stamp(pose.header, SERVICE, "received")
        link = pose.epoch_link if pose.HasField("epoch_link") else None
        if link is not None and (problem := _link_problem(link, pose.map_epoch)):
            self._reject("bad_epoch_link", f"epoch link of {engine} epoch {pose.map_epoch}: {problem}")
            link = None
        with self._lock:
            if self._engines and engine not in self._engines:
                return
            POSES_IN.labels(**self._labels, engine=engine).inc()
            estimate = estimate_of(pose, engine)
            self._latest[engine] = estimate
            if link is not None:
                T_previous_current = pose_matrix(link.T_previous_current)
                self.global_pose.observe_link(engine, estimate.map_epoch, link.previous_epoch, T_previous_current,
                                              link.sigma_m, link.sigma_deg)  # fmt: skip
            self.global_pose.observe_estimate(estimate)
            selection = self.policy.select(dict(self._latest), estimate, self._features.get(estimate.frame_seq))
            if selection is None:
                return
            if self._source is not None and selection.source != self._source:
                self._m_switches.inc()
                log.info("selector: %s -> %s at frame %d", self._source, selection.source, selection.frame_seq)
            self._source = selection.source
            placed = None  # a non-metric output moves at a scale of its own: no placement follows it
            if selection.pose_valid and selection.metric and selection.T_local_body is not None:
                placed = self.global_pose.update(selection.frame_seq, selection.T_local_body, time.monotonic_ns(),
                                                 selection.out_frame)  # fmt: skip
                self._log_placement(placed)
            version = self.global_pose.version
        out = selected_pose(selection, pose.header, self._T_body_cam, placed, version)
        stamp(out.header, SERVICE, "published")
        self._publisher.put(out.SerializeToString())
        POSES_OUT.labels(**self._labels, source=selection.source).inc()

    def _on_alignment_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            self._warn.warning("alignment_query", "selector: the alignment query got an error reply: %s",
                               reply.err.payload.to_string() if reply.err is not None else "?")  # fmt: skip
            return
        self._on_alignment(reply.ok)

    def _on_alignment(self, sample: zenoh.Sample) -> None:
        try:
            space, device, engine, epoch = keys.parse_alignment_key(str(sample.key_expr))
            alignment = parse(bus_pb2.Alignment, sample)
        except (BusError, KeyExprError) as exc:
            self._reject("bad_alignment", str(exc))
            return
        if (space, device) != (self.settings.space, self.settings.device):  # a reply may name any key
            self._reject("alignment_of_another_device", f"alignment on {sample.key_expr}")
            return
        problem = alignment_problem(alignment, space, device, engine, epoch)
        if problem is not None:
            self._reject(*problem)
            return
        T_global_local = pose_matrix(alignment.T_global_local) if alignment.valid else np.eye(4)
        with self._lock:
            taken = self.global_pose.observe_alignment(engine, epoch, T_global_local, alignment.valid,
                                                       alignment.version, alignment.sigma_m, alignment.sigma_deg,
                                                       time.monotonic_ns())  # fmt: skip
        ALIGNMENTS_IN.labels(**self._labels, engine=engine).inc()
        if not taken:  # a late answer to the start-up query: not wrong, only older than what is held
            REJECTED.labels(**self._labels, reason="outdated_alignment").inc()

    def _log_placement(self, placed: GlobalOutput) -> None:
        """One line when the device becomes placed in its space or stops being (alignments change far more often)."""
        if placed.valid != self._placed:
            self._placed = placed.valid
            if placed.valid:
                log.info("selector: placed in space %s by %s (alignment version %d, expected error %.3f m)",
                         self.settings.space, ", ".join(placed.engines), placed.version, placed.error_m)  # fmt: skip
            else:
                log.info("selector: no longer placed in space %s (alignment version %d)", self.settings.space,
                         placed.version)  # fmt: skip

    def _reject(self, reason: str, message: str) -> None:
        REJECTED.labels(**self._labels, reason=reason).inc()
        self._warn.warning(reason, "selector: %s", message)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def warm() -> None:
    """What an idle pooled selector does before it has a device (``arcoord.common.service.serve_pooled``): the
    learned policy's modules imported (torch is most of a selector's start)."""
    import arcoord.selector.learned  # noqa: F401
    import arcoord.selector.model  # noqa: F401
    import arcoord.selector.switching  # noqa: F401


def main(settings: SelectorSettings, stop_event: threading.Event | None = None, control=None) -> None:
    """Run the selector until SIGTERM/SIGINT, or until ``stop_event`` is set (in-process runs: no signals);
    ``control``: an assigned pooled process's control server."""
    run_module(SERVICE, settings, SelectorModule.params(settings), lambda s: SelectorModule(s, settings), stop_event,
               control=control)

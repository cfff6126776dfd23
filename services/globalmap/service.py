"""The global map's module wrapper: a space's keyframes and engine poses in, its alignments and anchors out.

One global map runs per space. Its Zenoh callbacks only parse and queue: keyframes (``keys.keyframes_of_space``,
a bounded queue: the oldest is dropped, and counted, when the space outruns it), engine poses
(``keys.engine_poses_of_space``, the ties and anchors need them) and requests (anchor requests on
``keys.anchor_requests``; the late joiners' queries on ``keys.alignments_of_space`` and ``keys.anchors``; the
gRPC ``GlobalMap`` calls). One worker thread owns the ``SpaceMap``: poses first, then requests, then one keyframe,
and every ``tick_s`` it publishes the alignments due (``keys.alignment``), the anchors put or removed
(``keys.anchor``; a removal is a Zenoh delete whose attachment says ``deleted`` or ``expired``), expires anchors
and writes what changed to its SQLite store (``persist``), so a restart starts where it stopped.

Bad input (a malformed payload, a key and body that disagree, an invalid keyframe) is counted
(``arcoord_globalmap_rejected_total{reason}``), logged at most once per reason every few seconds, and ignored.
The global map publishes no descriptor, landmark or image: alignments and anchors only.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future

import grpc
import numpy as np
import zenoh
from prometheus_client import Counter, Gauge, Histogram

from arcoord.common import keys
from arcoord.common.bus import parse
from arcoord.common.errors import ArcoordError, BusError, KeyExprError
from arcoord.common.heap import release_free_memory
from arcoord.common.pb import bus_pb2, control_pb2, control_pb2_grpc
from arcoord.common.poses import pose_matrix, set_pose
from arcoord.common.service import run_module
from arcoord.common.sqlstore import open_store
from arcoord.common.telemetry import RateLimitedLog
from arcoord.globalmap import persist
from arcoord.globalmap.retrieval import build_retrieval
from arcoord.globalmap.settings import GlobalMapSettings
from arcoord.globalmap.space import AlignmentOut, AnchorRequestIn, SpaceMap, SpaceSettings
from arcoord.globalmap.store import (
    MAX_COORDINATE_M,
    MapStoreError,
    PendingKeyframe,
    StoredKeyframe,
    check_descriptor_bytes,
    make_keyframe,
    transform_of,
)

log = logging.getLogger(__name__)

SERVICE = "globalmap"
# Keyframes waiting for the worker, newest kept: 8 s of three vio devices (8 keyframes a second). A
# longer backlog is stale by the time it is matched, and held its bytes (55 KB a keyframe) for nothing.
QUEUE_SIZE = 64
TRIM_INTERVAL_S = 10.0  # how often freed native memory is given back (a trim of a settled heap takes ms)
_S = ("space",)
KEYFRAMES = Counter("arcoord_globalmap_keyframes_total", "Keyframes received", ("space", "device", "engine"))
KEYFRAMES_DROPPED = Counter("arcoord_globalmap_keyframes_dropped_total", "Keyframes dropped: the queue was full", _S)
REJECTED = Counter("arcoord_globalmap_rejected_total", "Messages ignored", ("space", "reason"))
EVENTS = Counter("arcoord_globalmap_events_total", "What place recognition did (verify_ok, merges, ...)",
                 ("space", "event"))  # fmt: skip
ALIGNMENTS = Counter("arcoord_globalmap_alignments_published_total", "Alignments published", ("space", "valid"))
ANCHOR_REQUESTS = Counter("arcoord_globalmap_anchor_requests_total", "Anchor requests", ("space", "op", "status"))
KEYFRAME_SECONDS = Histogram(
    "arcoord_globalmap_keyframe_seconds", "Work per keyframe (node, retrieval, verification, graph)", _S,
    buckets=(0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0),
)  # fmt: skip
RETRIEVAL_SECONDS = Histogram(
    "arcoord_globalmap_retrieval_seconds", "Place recognition's retrieval per query (the bag of words' lookup)", _S,
    buckets=(0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.2, 0.5, 1.0),
)  # fmt: skip
QUEUE = Gauge("arcoord_globalmap_keyframe_queue", "Keyframes waiting", _S)
NODES = Gauge("arcoord_globalmap_nodes", "Graph nodes (placed or not)", _S)
MAPS_PLACED = Gauge("arcoord_globalmap_maps_placed", "Maps placed in the space frame", _S)
ANCHORS = Gauge("arcoord_globalmap_anchors", "Live anchors", _S)
KEYFRAMES_HELD = Gauge("arcoord_globalmap_keyframes_held", "Keyframes held (with descriptors) over all maps", _S)

_OPS = {bus_pb2.ANCHOR_OP_HOST: "HOST", bus_pb2.ANCHOR_OP_RESOLVE: "RESOLVE", bus_pb2.ANCHOR_OP_UPDATE: "UPDATE",
        bus_pb2.ANCHOR_OP_DELETE: "DELETE", bus_pb2.ANCHOR_OP_LIST: "LIST"}  # fmt: skip


_NO_POSE = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))


def _position_quat(pose: bus_pb2.Pose) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    return (pose.position_m.x, pose.position_m.y, pose.position_m.z), (pose.qw, pose.qx, pose.qy, pose.qz)


def keyframe_of(message: bus_pb2.Keyframe) -> StoredKeyframe:
    """The store's keyframe of a bus ``Keyframe`` (``MapStoreError`` if it is not a valid one)."""
    position, quat = _position_quat(message.T_local_cam)
    body_position, body_quat = _position_quat(message.T_body_cam) if message.HasField("T_body_cam") else _NO_POSE
    # one pass over the keypoints (each field read is a call into protobuf): x, y, angle; octave, landmark id
    floats = np.array([(k.x_px, k.y_px, k.angle_deg) for k in message.keypoints], float).reshape(-1, 3)
    ints = np.array([(k.octave, k.landmark_id) for k in message.keypoints], np.int64).reshape(-1, 2)
    return make_keyframe(
        keyframe_id=message.keyframe_id,
        position_m=position,
        quat_wxyz=quat,
        keypoints_px=floats[:, :2],
        descriptors=message.descriptors,
        descriptor_bytes=message.descriptor_bytes,
        octaves=ints[:, 0],
        angles_deg=floats[:, 2],
        landmark_ids=ints[:, 1],
        landmarks={
            m.id: (m.position_local_m.x, m.position_local_m.y, m.position_local_m.z) for m in message.landmarks
        },
        intrinsics_px=(message.fx_px, message.fy_px, message.cx_px, message.cy_px),
        frame_seq=message.header.frame_seq,
        capture_stamp_ns=message.header.capture_stamp_ns,
        body_position_m=body_position,
        body_quat_wxyz=body_quat,
        metric=message.metric,
        gravity_aligned=message.gravity_aligned,
        scale_factor=message.keypoint_scale_factor,
    )


def pending_keyframe_of(message: bus_pb2.Keyframe) -> PendingKeyframe:
    """A bus ``Keyframe``'s pose, stamps and flags now, its keypoints and descriptors (``keyframe_of``) when the
    global map asks for them. What can be checked without converting them is checked now (``MapStoreError``): the
    poses, and as many descriptor bytes as keypoints need."""
    what = f"keyframe {message.keyframe_id}"
    check_descriptor_bytes(message.keyframe_id, len(message.keypoints), len(message.descriptors),
                           message.descriptor_bytes)  # fmt: skip
    body = _position_quat(message.T_body_cam) if message.HasField("T_body_cam") else _NO_POSE
    return PendingKeyframe(
        keyframe_id=int(message.keyframe_id), frame_seq=int(message.header.frame_seq),
        capture_stamp_ns=int(message.header.capture_stamp_ns),
        T_local_cam=transform_of(*_position_quat(message.T_local_cam), what),
        T_body_cam=transform_of(*body, f"{what}'s T_body_cam"),
        metric=bool(message.metric), gravity_aligned=bool(message.gravity_aligned),
        load=lambda: keyframe_of(message),
    )  # fmt: skip


def alignment_message(space: str, a: AlignmentOut, stamp_ns: int) -> bus_pb2.Alignment:
    out = bus_pb2.Alignment(
        space=space, device=a.key.device, engine=a.key.engine, map_epoch=a.key.map_epoch, scale=1.0,
        residual_m=a.residual_m, version=a.version, stamp_ns=stamp_ns, valid=a.valid, sigma_m=a.sigma_m,
        sigma_deg=a.sigma_deg, constraints=a.constraints, keyframe_id=a.keyframe_id, via=a.via,
    )  # fmt: skip
    set_pose(out.T_global_local, a.T_global_local)
    return out


def anchor_message(space: str, anchor) -> bus_pb2.Anchor:
    out = bus_pb2.Anchor(
        space=space, anchor_id=anchor.anchor_id, created_by=anchor.created_by, payload=anchor.payload,
        expires_unix_ms=anchor.expires_unix_ms, etag=anchor.etag, version=anchor.version,
        updated_unix_ms=anchor.updated_unix_ms, created_stamp_ns=anchor.created_unix_ms * 1_000_000,
    )  # fmt: skip
    out.attributes.update(dict(anchor.attributes))
    set_pose(out.T_global_anchor, anchor.T_global_anchor)
    return out


def request_of(message: bus_pb2.AnchorRequest, device: str) -> AnchorRequestIn:
    """The space's view of an anchor request; ``device`` is the asking device's (from the key), "" for the admin."""
    return AnchorRequestIn(
        op=_OPS.get(message.op, "UNSPECIFIED"),
        device=device,
        anchor_id=message.anchor_id,
        frame_seq=int(message.frame_seq),
        T_cam_anchor=pose_matrix(message.T_cam_anchor) if message.HasField("T_cam_anchor") else None,
        T_global_anchor=pose_matrix(message.T_global_anchor) if message.HasField("T_global_anchor") else None,
        payload=bytes(message.payload) if message.HasField("payload") else None,
        ttl_s=float(message.ttl_s),
        if_match=message.if_match,
        attributes=dict(message.attributes) if message.attributes or message.replace_attributes else None,
        replace_attributes=message.replace_attributes,
    )


def reply_of(result, space: str) -> bus_pb2.AnchorReply:
    return bus_pb2.AnchorReply(
        status=bus_pb2.AnchorStatus.Value(f"ANCHOR_STATUS_{result.status}"), message=result.message,
        anchors=[anchor_message(space, a) for a in result.anchors],
    )  # fmt: skip


def _unit_quaternion_ok(pose: bus_pb2.Pose) -> bool:
    q = np.array([pose.qw, pose.qx, pose.qy, pose.qz])
    p = np.array([pose.position_m.x, pose.position_m.y, pose.position_m.z])
    return bool(np.all(np.isfinite(q)) and np.all(np.isfinite(p)) and np.abs(p).max() <= MAX_COORDINATE_M
                and np.abs(q).max() < 1.001 and abs(np.linalg.norm(q) - 1.0) < 1e-3)  # fmt: skip


class GlobalMapModule:
    """The global map of ``settings.space`` on ``session``; ``close()`` stops it (after a last save)."""

    def __init__(self, session: zenoh.Session, settings: GlobalMapSettings, space_settings: SpaceSettings | None = None,
                 tick_s: float = 0.1, queue_size: int = QUEUE_SIZE, save_interval_s: float = 0.5):  # fmt: skip
        self.session = session
        self.settings = settings
        self.space = settings.space
        retrieval = settings.retrieval
        if retrieval == "auto":
            retrieval = "bow" if settings.vocabulary is not None else "faiss"
            if settings.vocabulary is None:
                log.warning("globalmap %s: no ARCOORD_VOCABULARY: place recognition by the faiss index (slower)",
                            self.space)  # fmt: skip
        self.map = SpaceMap(self.space, build_retrieval(retrieval, settings.vocabulary),
                            space_settings or SpaceSettings(), settings.max_anchors, settings.anchor_ttl_s,
                            settings.max_keyframes_per_map)  # fmt: skip
        self.store = open_store(settings.store_path, persist.SCHEMA, settings.store_key or None)
        restored = persist.load(self.map, self.store)
        if restored:
            log.info("globalmap %s: %d nodes restored from %s", self.space, restored, settings.store_path)
        self.tick_s, self.save_interval_s = tick_s, save_interval_s
        self._warn = RateLimitedLog(log)
        self._keyframes: deque = deque(maxlen=queue_size)
        self._poses: deque = deque(maxlen=50_000)
        self._calls: queue.Queue = queue.Queue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._counted = dict(self.map.counts)
        self._m = {g: g.labels(space=self.space) for g in (QUEUE, NODES, MAPS_PLACED, ANCHORS, KEYFRAMES_HELD)}
        self._keyframe_seconds = KEYFRAME_SECONDS.labels(space=self.space)
        self._retrieval_seconds = RETRIEVAL_SECONDS.labels(space=self.space)
        self._worker = threading.Thread(target=self._run, name=f"globalmap-{self.space}", daemon=True)
        self._worker.start()
        self._declared = [
            session.declare_subscriber(keys.keyframes_of_space(self.space), self._on_keyframe),
            session.declare_subscriber(keys.engine_poses_of_space(self.space), self._on_pose),
            session.declare_queryable(keys.anchor_requests(self.space), self._on_anchor_request),
            session.declare_queryable(keys.anchors(self.space), self._on_anchors_query),
            session.declare_queryable(keys.alignments_of_space(self.space), self._on_alignments_query),
        ]

    @staticmethod
    def params(settings: GlobalMapSettings) -> dict[str, str]:
        return {}

    # -- callbacks (Zenoh's threads): parse and queue --------------------------------------------------------

    def _on_keyframe(self, sample: zenoh.Sample) -> None:
        try:
            space, device, rest = keys.parse_device_key(str(sample.key_expr))
            engine = rest.split("/", 1)[1]  # the key names device and engine (access rules are per key)
        except (KeyExprError, IndexError):
            self._reject("bad_key", f"not a keyframe key: {sample.key_expr}")
            return
        payload = sample.payload.to_bytes()
        message = bus_pb2.Keyframe()
        try:
            message.ParseFromString(payload)
        except Exception as exc:  # protobuf raises DecodeError, or others on truncated input
            self._reject("bad_keyframe", f"{sample.key_expr}: not a Keyframe ({type(exc).__name__})")
            return
        for what, said, keyed in (("space", message.header.space, space), ("device", message.header.device, device),
                                  ("engine", message.engine, engine)):  # fmt: skip
            if said and said != keyed:
                self._reject(f"{what}_mismatch", f"keyframe of {what} {said!r} published on {sample.key_expr}")
                return
        KEYFRAMES.labels(space=self.space, device=device, engine=engine).inc()
        if len(self._keyframes) == self._keyframes.maxlen:
            KEYFRAMES_DROPPED.labels(space=self.space).inc()
        # queued as its bytes (a parsed keyframe holds half as much again, in many small blocks) and parsed again
        # by the worker, which converts only as far as the map needs: a keyframe dropped here costs nothing more
        self._keyframes.append((device, engine, payload))
        self._wake.set()

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            space, device, rest = keys.parse_device_key(str(sample.key_expr))
            engine = rest.split("/", 1)[1]
            pose = parse(bus_pb2.EnginePose, sample)
        except (KeyExprError, IndexError, BusError) as exc:
            self._reject("bad_pose", str(exc))
            return
        if not pose.pose_valid:
            return
        if (pose.engine and pose.engine != engine) or not _unit_quaternion_ok(pose.T_local_body):
            self._reject("bad_pose", f"pose on {sample.key_expr}: another engine's, or not a rigid transform")
            return
        link = None
        if pose.HasField("epoch_link") and _unit_quaternion_ok(pose.epoch_link.T_previous_current):
            link_msg = pose.epoch_link
            link = (int(link_msg.previous_epoch), pose_matrix(link_msg.T_previous_current), float(link_msg.sigma_m),
                    float(link_msg.sigma_deg))  # fmt: skip
        self._poses.append((device, engine, int(pose.map_epoch), int(pose.header.frame_seq),
                            pose_matrix(pose.T_local_body), bool(pose.metric), bool(pose.gravity_aligned),
                            link))  # fmt: skip

    def _on_anchor_request(self, query: zenoh.Query) -> None:
        try:
            device = keys.check_device_id(str(query.key_expr).rsplit("/", 1)[-1])
            message = bus_pb2.AnchorRequest.FromString(query.payload.to_bytes() if query.payload is not None else b"")
        except Exception as exc:  # a malformed request: answered INVALID, not dropped
            self._reject("bad_anchor_request", f"{query.key_expr}: {type(exc).__name__}")
            query.reply(query.key_expr, bus_pb2.AnchorReply(status=bus_pb2.ANCHOR_STATUS_INVALID,
                                                            message="not an AnchorRequest").SerializeToString())
            query.drop()
            return
        if message.space and message.space != self.space:
            self._reject("space_mismatch", f"anchor request of space {message.space!r} on {query.key_expr}")
        self._calls.put(("anchor", (request_of(message, device), query)))
        self._wake.set()

    def _on_anchors_query(self, query: zenoh.Query) -> None:
        self._calls.put(("anchors_query", query))
        self._wake.set()

    def _on_alignments_query(self, query: zenoh.Query) -> None:
        self._calls.put(("alignments_query", query))
        self._wake.set()

    def call(self, fn: Callable[[SpaceMap], object], timeout_s: float = 10.0):
        """Run ``fn(space_map)`` on the worker (the one thread that touches the map) and return what it returns."""
        future: Future = Future()
        self._calls.put(("call", (fn, future)))
        self._wake.set()
        return future.result(timeout=timeout_s)

    # -- the worker ------------------------------------------------------------------------------------------

    def _run(self) -> None:
        next_tick = next_save = next_trim = time.monotonic()
        last_expiry = 0.0
        while not self._stop.is_set():
            self._wake.wait(self.tick_s)
            self._wake.clear()
            try:
                self._take_poses()  # first: an anchor request may name a frame whose pose just came
                self._serve_calls()
                if self._keyframes:
                    self._take_keyframe()
                    if self._keyframes:
                        self._wake.set()
                now = time.monotonic()
                if now >= next_tick:
                    next_tick = now + self.tick_s
                    if now - last_expiry >= 1.0:
                        last_expiry = now
                        self.map.expire_anchors(int(time.time() * 1e3))
                    self._publish(now)
                if now >= next_save:
                    next_save = now + self.save_interval_s
                    self._save()
                if now >= next_trim:  # folds rebuild the graph: what the old one freed goes back to the system
                    next_trim = now + TRIM_INTERVAL_S
                    release_free_memory()
            except Exception:  # a bug of this wrapper must not end the space's map: logged, the next loop goes on
                log.exception("globalmap %s: worker step failed", self.space)

    def _serve_calls(self) -> None:
        while True:
            try:
                kind, item = self._calls.get_nowait()
            except queue.Empty:
                return
            if kind == "anchor":
                request, query = item
                result = self.map.anchor_request(request, int(time.time() * 1e3))
                ANCHOR_REQUESTS.labels(space=self.space, op=request.op, status=result.status).inc()
                self._publish_anchors()
                self._save()  # before the answer: an anchor its host was told is kept survives a crash
                query.reply(query.key_expr, reply_of(result, self.space).SerializeToString())
                query.drop()
            elif kind == "anchors_query":
                for anchor in self.map.anchors.all():
                    item.reply(keys.anchor(self.space, anchor.anchor_id),
                               anchor_message(self.space, anchor).SerializeToString())  # fmt: skip
                item.drop()
            elif kind == "alignments_query":
                parts = str(item.key_expr).split("/")  # arcoord/<space>/map/alignment/<device or *>/...
                device = parts[4] if len(parts) > 4 and "*" not in parts[4] else None
                stamp_ns = time.monotonic_ns()
                for a in self.map.current_alignments(device):
                    item.reply(keys.alignment(self.space, a.key.device, a.key.engine, a.key.map_epoch),
                               alignment_message(self.space, a, stamp_ns).SerializeToString())  # fmt: skip
                item.drop()
            elif kind == "call":
                fn, future = item
                try:
                    result = fn(self.map)
                    self._save()  # as for the bus's anchor requests: kept before the caller hears so
                    future.set_result(result)
                except Exception as exc:
                    future.set_exception(exc)
                self._publish_anchors()

    def _take_poses(self) -> None:
        now_s = time.monotonic()
        while self._poses:
            device, engine, epoch, frame_seq, T, metric, gravity, link = self._poses.popleft()
            self.map.add_engine_pose(device, engine, epoch, frame_seq, T, metric, gravity, now_s, link)

    def _take_keyframe(self) -> None:
        device, engine, payload = self._keyframes.popleft()
        started = time.perf_counter()
        message = bus_pb2.Keyframe.FromString(payload)  # parsed once already, in the callback
        what = f"{device}/{engine}/{message.map_epoch} keyframe {message.keyframe_id}"
        try:
            keyframe = pending_keyframe_of(message)
            self.map.add_keyframe(device, engine, int(message.map_epoch), keyframe, time.monotonic(),
                                  int(time.time() * 1e3))  # fmt: skip
        except MapStoreError as exc:
            self._reject(exc.reason, f"{what}: {exc}")
        except ArcoordError as exc:
            self._reject("keyframe_refused", f"{what}: {exc}")
        self._keyframe_seconds.observe(time.perf_counter() - started)

    def _publish(self, now_s: float) -> None:
        stamp_ns = time.monotonic_ns()
        for a in self.map.alignments_due(now_s):
            message = alignment_message(self.space, a, stamp_ns)
            self.session.put(keys.alignment(self.space, a.key.device, a.key.engine, a.key.map_epoch),
                             message.SerializeToString(), congestion_control=zenoh.CongestionControl.BLOCK,
                             priority=zenoh.Priority.DATA_HIGH)  # fmt: skip
            ALIGNMENTS.labels(space=self.space, valid=str(a.valid).lower()).inc()
        self._publish_anchors()
        taken, self.map.retrieval_seconds = self.map.retrieval_seconds, []
        for seconds in taken:
            self._retrieval_seconds.observe(seconds)
        for event, count in self.map.counts.items():
            delta = count - self._counted.get(event, 0)
            if delta:
                EVENTS.labels(space=self.space, event=event).inc(delta)
                self._counted[event] = count
        self._m[QUEUE].set(len(self._keyframes))
        self._m[NODES].set(len(self.map.graph.nodes))
        self._m[MAPS_PLACED].set(sum(1 for m in self.map.graph.maps.values() if m.placed))
        self._m[ANCHORS].set(len(self.map.anchors))
        self._m[KEYFRAMES_HELD].set(self.map.store.summary().keyframes)

    def _publish_anchors(self) -> None:
        puts, deletes = self.map.take_anchor_changes()
        for anchor in puts:
            payload = anchor_message(self.space, anchor).SerializeToString()
            self.session.put(keys.anchor(self.space, anchor.anchor_id), payload,
                             congestion_control=zenoh.CongestionControl.BLOCK)
        for anchor_id, reason in deletes.items():
            self.session.delete(keys.anchor(self.space, anchor_id), attachment=reason.encode())

    def _save(self) -> None:
        changes = self.map.take_changes()
        if changes:
            persist.save(self.map, self.store, changes)

    def _reject(self, reason: str, message: str) -> None:
        REJECTED.labels(space=self.space, reason=reason).inc()
        self._warn.warning(reason, "globalmap: %s", message)

    def close(self) -> None:
        for declared in self._declared:
            try:
                declared.undeclare()
            except zenoh.ZError:
                pass
        self._stop.set()
        self._wake.set()
        self._worker.join(timeout=30.0)
        try:
            self._save()
        finally:
            self.store.close()


class GlobalMapServicer(control_pb2_grpc.GlobalMapServicer):
    """The GlobalMap gRPC service over a module that is set once it runs (UNAVAILABLE before)."""

    def __init__(self):
        self.module: GlobalMapModule | None = None

    def add_to(self, server: grpc.Server) -> None:
        control_pb2_grpc.add_GlobalMapServicer_to_server(self, server)

    def _module(self, context) -> GlobalMapModule:
        if self.module is None:
            context.abort(grpc.StatusCode.UNAVAILABLE, "the global map is starting")
        return self.module

    def Status(self, request, context):
        module = self._module(context)
        return module.call(lambda space: space_status(module.space, space))

    def Anchors(self, request, context):
        module = self._module(context)
        result = module.call(lambda space: space.anchor_request(request_of(request, ""), int(time.time() * 1e3)))
        ANCHOR_REQUESTS.labels(space=module.space, op=_OPS.get(request.op, "UNSPECIFIED"), status=result.status).inc()
        return reply_of(result, module.space)

    def ForgetDevice(self, request, context):
        module = self._module(context)
        try:
            device = keys.check_device_id(request.device)
        except KeyExprError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        keyframes, constraints, floating = module.call(lambda space: space.forget_device(device), timeout_s=60.0)
        log.info("globalmap %s: forgot %s (%d keyframes, %d constraints; %d maps of others unplaced)", module.space,
                 device, keyframes, constraints, len(floating))  # fmt: skip
        return control_pb2.ForgetDeviceReply(keyframes_removed=keyframes, constraints_removed=constraints,
                                             maps_unaligned=len(floating))  # fmt: skip

    def Constraints(self, request, context):
        module = self._module(context)
        records = module.call(lambda space: persist.constraints_after(space, module.store, request.after_id))
        reply = control_pb2.ConstraintsReply()
        for c in records:
            out = reply.constraints.add(
                constraint_id=c.constraint_id, kind=c.kind, device_a=c.map_a.device, engine_a=c.map_a.engine,
                map_epoch_a=c.map_a.map_epoch, frame_seq_a=c.frame_seq_a, device_b=c.map_b.device,
                engine_b=c.map_b.engine, map_epoch_b=c.map_b.map_epoch, frame_seq_b=c.frame_seq_b, inliers=c.inliers,
                accepted_unix_ms=c.accepted_unix_ms,
            )  # fmt: skip
            set_pose(out.T_a_b, c.T_a_b)
        return reply


def space_status(space_name: str, space: SpaceMap) -> control_pb2.SpaceStatus:
    s = space.status()
    out = control_pb2.SpaceStatus(
        space=space_name, frame_fixed=s["frame_fixed"], frame_device=s["frame_device"],
        frame_fixed_unix_ms=space.frame_fixed_unix_ms, keyframes=s["keyframes"], landmarks=s["landmarks"],
        constraints=s["constraints"], anchors=s["anchors"], keyframes_culled=space.counts["keyframes_culled"],
        matches_refused=sum(v for k, v in space.counts.items() if k.startswith(("verify_", "two_way_"))
                            and k != "verify_ok") + space.counts["matches_inconsistent"],
    )  # fmt: skip
    for key, meta in sorted(space.meta.items()):
        state = space.graph.maps.get(key)
        placement = space.placement_of(key)
        out.maps.add(
            device=key.device, engine=key.engine, map_epoch=key.map_epoch,
            keyframes=len(state.nodes) if state else 0, metric=True, gravity_aligned=meta.gravity_aligned,
            aligned=placement is not None, via=placement[3] if placement else "",
            sigma_m=placement[1] if placement else 0.0, version=meta.version,
        )  # fmt: skip
    return out


def main(
    settings: GlobalMapSettings, stop_event: threading.Event | None = None, control=None,
    servicer: GlobalMapServicer | None = None,
) -> None:  # fmt: skip
    """Run the global map of ``settings.space`` until SIGTERM/SIGINT, or until ``stop_event`` is set (in-process
    runs: no signals). ``control``: an assigned pooled process's control server, which serves ``servicer`` (added
    to it while idle: a gRPC server takes no services once started)."""
    servicer = servicer if servicer is not None else GlobalMapServicer()

    def start(session):
        servicer.module = GlobalMapModule(session, settings)
        return servicer.module

    servicers = [] if control is not None else [servicer.add_to]
    run_module(SERVICE, settings, GlobalMapModule.params(settings), start, stop_event, servicers=servicers,
               control=control)

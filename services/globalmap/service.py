"""The global map's module wrapper: every keyframe and anchor of its space in, held in a ``KeyframeStore``.

One global map runs per space. It subscribes to ``keys.keyframes_of_space(space)`` (every engine of every
device) and ``keys.anchors(space)``, checks each message and stores it; a malformed payload, a message whose
key and body disagree, or an invalid keyframe or anchor is counted (``arcoord_globalmap_rejected_total{reason}``),
logged at most once per reason every few seconds, and ignored: the service carries on.

What it does NOT do yet: it publishes nothing. No overlaps are searched, no ``Alignment`` is estimated or
published (so selectors keep ``global_valid`` False), anchors are not served to late joiners, and nothing is
persisted: a restart starts empty. A later issue estimates alignments from the stored maps.
"""

from __future__ import annotations

import logging
import threading

import zenoh
from prometheus_client import Counter, Gauge

from arcoord.common import keys
from arcoord.common.bus import parse
from arcoord.common.errors import BusError, KeyExprError
from arcoord.common.pb import bus_pb2
from arcoord.common.service import run_module
from arcoord.common.telemetry import RateLimitedLog
from arcoord.globalmap.settings import GlobalMapSettings, check_max_keyframes
from arcoord.globalmap.store import KeyframeStore, MapStoreError, StoredKeyframe, make_keyframe

log = logging.getLogger(__name__)

SERVICE = "globalmap"
KEYFRAMES = Counter("arcoord_globalmap_keyframes_total", "Keyframes stored", ("space", "device", "engine"))
EVICTED = Counter(
    "arcoord_globalmap_keyframes_evicted_total", "Oldest keyframes dropped to keep a map within its bound",
    ("space", "device", "engine"),
)
REJECTED = Counter("arcoord_globalmap_rejected_total", "Keyframes and anchors ignored", ("space", "reason"))
MAPS = Gauge("arcoord_globalmap_maps", "Maps held (one per device, engine and map epoch)", ("space",))
HELD = Gauge("arcoord_globalmap_keyframes_held", "Keyframes held over all maps", ("space",))
ANCHORS = Gauge("arcoord_globalmap_anchors", "Anchors held", ("space",))


def keyframe_of(message: bus_pb2.Keyframe) -> StoredKeyframe:
    """The store's keyframe of a bus ``Keyframe`` (``MapStoreError`` if it is not a valid one)."""
    pose = message.T_local_cam
    points = message.keypoints
    return make_keyframe(
        keyframe_id=message.keyframe_id,
        position_m=(pose.position_m.x, pose.position_m.y, pose.position_m.z),
        quat_wxyz=(pose.qw, pose.qx, pose.qy, pose.qz),
        keypoints_px=[(k.x_px, k.y_px) for k in points],
        descriptors=message.descriptors,
        descriptor_bytes=message.descriptor_bytes,
        octaves=[k.octave for k in points],
        angles_deg=[k.angle_deg for k in points],
        landmark_ids=[k.landmark_id for k in points],
        landmarks={
            m.id: (m.position_local_m.x, m.position_local_m.y, m.position_local_m.z) for m in message.landmarks
        },
        intrinsics_px=(message.fx_px, message.fy_px, message.cx_px, message.cy_px),
        frame_seq=message.header.frame_seq,
        capture_stamp_ns=message.header.capture_stamp_ns,
    )


class GlobalMapModule:
    """Holds one space's keyframes and anchors as they arrive on the bus; ``close()`` stops it."""

    def __init__(self, session: zenoh.Session, settings: GlobalMapSettings, store: KeyframeStore | None = None):
        self.settings = settings
        self.space = settings.space
        self.store = store if store is not None else KeyframeStore(settings.max_keyframes_per_map)
        if store is not None:
            self.store.set_max_keyframes_per_map(settings.max_keyframes_per_map)
        self.lock = threading.Lock()  # held around every use of ``store`` (Zenoh callbacks run on several threads)
        self._warn = RateLimitedLog(log)
        self._m_maps = MAPS.labels(space=self.space)
        self._m_held = HELD.labels(space=self.space)
        self._m_anchors = ANCHORS.labels(space=self.space)
        self._update_gauges()
        self._subscribers = [
            session.declare_subscriber(keys.keyframes_of_space(self.space), self._on_keyframe),
            session.declare_subscriber(keys.anchors(self.space), self._on_anchor),
        ]

    @staticmethod
    def params(settings: GlobalMapSettings) -> dict[str, str]:
        return {"max_keyframes_per_map": str(settings.max_keyframes_per_map)}

    def configure(self, changes: dict[str, str]) -> None:
        if "max_keyframes_per_map" in changes:
            text = changes["max_keyframes_per_map"].strip()
            try:
                value = check_max_keyframes(int(text))
            except ValueError:
                raise ValueError(f"max_keyframes_per_map must be a whole number >= 1, not {text!r}") from None
            with self.lock:
                maps = self.store.maps()
                before = {key: self.store.map_summary(key).evicted for key in maps}
                self.store.set_max_keyframes_per_map(value)
                for key in maps:
                    dropped = self.store.map_summary(key).evicted - before[key]
                    if dropped:
                        EVICTED.labels(space=self.space, device=key.device, engine=key.engine).inc(dropped)
                self._update_gauges()

    def _update_gauges(self) -> None:
        summary = self.store.summary()
        self._m_maps.set(summary.maps)
        self._m_held.set(summary.keyframes)
        self._m_anchors.set(summary.anchors)

    def _on_keyframe(self, sample: zenoh.Sample) -> None:
        try:
            space, device, rest = keys.parse_device_key(str(sample.key_expr))
            engine = rest.split("/", 1)[1]  # the key names device and engine (access rules are per key)
        except (KeyExprError, IndexError):
            self._reject("bad_key", f"not a keyframe key: {sample.key_expr}")
            return
        try:
            message = parse(bus_pb2.Keyframe, sample)
        except BusError as exc:
            self._reject("bad_keyframe", str(exc))
            return
        for what, said, keyed in (("space", message.header.space, space), ("device", message.header.device, device),
                                  ("engine", message.engine, engine)):  # fmt: skip
            if said and said != keyed:
                self._reject(f"{what}_mismatch", f"keyframe of {what} {said!r} published on {sample.key_expr}")
                return
        try:
            keyframe = keyframe_of(message)
            with self.lock:
                evicted = self.store.add(device, engine, message.map_epoch, keyframe)
                self._update_gauges()
        except MapStoreError as exc:
            self._reject(exc.reason, f"{sample.key_expr}: {exc}")
            return
        KEYFRAMES.labels(space=self.space, device=device, engine=engine).inc()
        if evicted:
            EVICTED.labels(space=self.space, device=device, engine=engine).inc(evicted)

    def _on_anchor(self, sample: zenoh.Sample) -> None:
        keyed = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            anchor = parse(bus_pb2.Anchor, sample)
        except BusError as exc:
            self._reject("bad_anchor", str(exc))
            return
        if anchor.space and anchor.space != self.space:
            self._reject("space_mismatch", f"anchor of space {anchor.space!r} published on {sample.key_expr}")
            return
        if anchor.anchor_id and anchor.anchor_id != keyed:
            self._reject("anchor_mismatch", f"anchor {anchor.anchor_id!r} published on {sample.key_expr}")
            return
        pose = anchor.T_global_anchor
        try:
            with self.lock:
                self.store.put_anchor(
                    keyed,
                    (pose.position_m.x, pose.position_m.y, pose.position_m.z),
                    (pose.qw, pose.qx, pose.qy, pose.qz),
                    created_by=anchor.created_by,
                    created_stamp_ns=anchor.created_stamp_ns,
                    attributes=dict(anchor.attributes),
                )
                self._update_gauges()
        except MapStoreError as exc:
            self._reject(exc.reason, f"{sample.key_expr}: {exc}")

    def _reject(self, reason: str, message: str) -> None:
        REJECTED.labels(space=self.space, reason=reason).inc()
        self._warn.warning(reason, "globalmap: %s", message)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def main(
    settings: GlobalMapSettings, stop_event: threading.Event | None = None, store: KeyframeStore | None = None
) -> None:
    """Run the global map of ``settings.space`` until SIGTERM/SIGINT, or until ``stop_event`` is set (in-process
    runs: no signals). ``store``: hold the keyframes there instead of in a new, empty store."""
    run_module(
        SERVICE, settings, GlobalMapModule.params(settings), lambda s: GlobalMapModule(s, settings, store), stop_event
    )

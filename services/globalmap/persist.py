"""The global map's state in SQLite: what ``SpaceMap`` needs to come back after a restart as it was.

Tables of the ``globalmap`` schema (``arcoord.common.sqlstore``): the graph's nodes (with their last estimate) and
edges, the node keyframes (keypoints, descriptors, landmarks: the file can be encrypted at rest), the maps' own
state (how each was placed, its epoch link, its alignment version), the anchors, the accepted constraints and the
space frame. ``save`` writes what ``SpaceMap.take_changes`` reports in one transaction; ``load`` rebuilds a
``SpaceMap`` (the graph is solved again from its edges, starting at the saved estimates, with the frame where it
was).
"""

from __future__ import annotations

import io
import json
import logging

import numpy as np

from arcoord.common.sqlstore import Migration, Schema, Store
from arcoord.globalmap.anchors import Anchor
from arcoord.globalmap.graph import Edge, EdgeKind, Node
from arcoord.globalmap.space import Changes, ConstraintRecord, MapMeta, SpaceMap
from arcoord.globalmap.store import MapKey, StoredKeyframe, make_keyframe

log = logging.getLogger(__name__)

SCHEMA = Schema(
    "globalmap",
    (
        Migration(
            1,
            (
                "CREATE TABLE space (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
                "CREATE TABLE maps (device TEXT, engine TEXT, epoch INTEGER, gravity_aligned INTEGER, via TEXT, "
                "version INTEGER, link TEXT, PRIMARY KEY (device, engine, epoch))",
                "CREATE TABLE nodes (node_id INTEGER PRIMARY KEY, device TEXT, engine TEXT, epoch INTEGER, "
                "keyframe_id INTEGER, T_local_cam BLOB, gravity_aligned INTEGER, frame_seq INTEGER, stamp_ns INTEGER, "
                "T_global_cam BLOB)",
                "CREATE INDEX nodes_device ON nodes (device)",
                "CREATE TABLE edges (edge_id INTEGER PRIMARY KEY, kind TEXT, a INTEGER, b INTEGER, T_a_b BLOB, "
                "sigma_m REAL, sigma_deg REAL)",
                "CREATE TABLE keyframes (device TEXT, engine TEXT, epoch INTEGER, keyframe_id INTEGER, data BLOB, "
                "PRIMARY KEY (device, engine, epoch, keyframe_id))",
                "CREATE TABLE anchors (anchor_id TEXT PRIMARY KEY, node_id INTEGER, T_node_anchor BLOB, "
                "T_global_anchor BLOB, created_by TEXT, created_unix_ms INTEGER, updated_unix_ms INTEGER, "
                "expires_unix_ms INTEGER, etag TEXT, version INTEGER, payload BLOB, attributes TEXT)",
                "CREATE TABLE constraints (constraint_id INTEGER PRIMARY KEY, kind TEXT, a TEXT, frame_a INTEGER, "
                "b TEXT, frame_b INTEGER, T_a_b BLOB, inliers INTEGER, accepted_unix_ms INTEGER)",
            ),
        ),
    ),
)


def _blob(T: np.ndarray | None) -> bytes | None:
    return None if T is None else np.asarray(T, "<f8").tobytes()


def _matrix(blob: bytes | None) -> np.ndarray | None:
    return None if blob is None else np.frombuffer(blob, "<f8").reshape(4, 4).copy()


def _map_json(key: MapKey) -> str:
    return json.dumps([key.device, key.engine, key.map_epoch])


def _map_of(text: str) -> MapKey:
    device, engine, epoch = json.loads(text)
    return MapKey(device, engine, int(epoch))


def keyframe_bytes(kf: StoredKeyframe) -> bytes:
    """A stored keyframe as an npz blob (no pickling: arrays and numbers only)."""
    ids = np.array(sorted(kf.landmark_positions_local_m), np.int64)
    positions = np.array([kf.landmark_positions_local_m[int(i)] for i in ids], float).reshape(-1, 3)
    out = io.BytesIO()
    np.savez(
        out, keyframe_id=kf.keyframe_id, frame_seq=kf.frame_seq, capture_stamp_ns=kf.capture_stamp_ns,
        T_local_cam=kf.T_local_cam, keypoints_px=kf.keypoints_px, octaves=kf.octaves, angles_deg=kf.angles_deg,
        landmark_ids=kf.landmark_ids, descriptors=kf.descriptors, landmark_ids_unique=ids, landmarks=positions,
        intrinsics_px=np.array(kf.intrinsics_px), T_body_cam=kf.T_body_cam, metric=kf.metric,
        gravity_aligned=kf.gravity_aligned, scale_factor=kf.scale_factor,
    )  # fmt: skip
    return out.getvalue()


def keyframe_of_bytes(blob: bytes) -> StoredKeyframe:
    from arcoord.common.geometry import quat_wxyz_from_rotation

    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        T, Tb = z["T_local_cam"], z["T_body_cam"]
        return make_keyframe(
            keyframe_id=int(z["keyframe_id"]), position_m=T[:3, 3], quat_wxyz=quat_wxyz_from_rotation(T[:3, :3]),
            keypoints_px=z["keypoints_px"], descriptors=z["descriptors"].tobytes(),
            descriptor_bytes=z["descriptors"].shape[1] if z["descriptors"].ndim == 2 else 32, octaves=z["octaves"],
            angles_deg=z["angles_deg"], landmark_ids=z["landmark_ids"],
            landmarks=dict(zip(z["landmark_ids_unique"].tolist(), z["landmarks"])),
            intrinsics_px=tuple(z["intrinsics_px"].tolist()), frame_seq=int(z["frame_seq"]),
            capture_stamp_ns=int(z["capture_stamp_ns"]), body_position_m=Tb[:3, 3],
            body_quat_wxyz=quat_wxyz_from_rotation(Tb[:3, :3]), metric=bool(z["metric"]),
            gravity_aligned=bool(z["gravity_aligned"]), scale_factor=float(z["scale_factor"]),
        )  # fmt: skip


def save(space: SpaceMap, store: Store, changes: Changes) -> None:
    """Write ``changes`` (from ``space.take_changes()``) in one transaction."""
    if not changes:
        return
    graph = space.graph
    with store.transaction() as db:
        for device in changes.removed_devices:
            db.execute("DELETE FROM edges WHERE a IN (SELECT node_id FROM nodes WHERE device = ?) "
                       "OR b IN (SELECT node_id FROM nodes WHERE device = ?)", (device, device))  # fmt: skip
            for table in ("nodes", "maps", "keyframes"):
                db.execute(f"DELETE FROM {table} WHERE device = ?", (device,))
            db.execute("DELETE FROM constraints WHERE json_extract(a, '$[0]') = ? OR json_extract(b, '$[0]') = ?",
                       (device, device))  # fmt: skip
        for old, new in changes.retired.items():
            for table in ("maps", "keyframes", "nodes"):
                db.execute(f"UPDATE {table} SET epoch = ? WHERE device = ? AND engine = ? AND epoch = ?",
                           (new.map_epoch, old.device, old.engine, old.map_epoch))  # fmt: skip
        db.executemany("DELETE FROM edges WHERE edge_id = ?", [(e,) for e in changes.removed_edges])
        db.executemany("DELETE FROM nodes WHERE node_id = ?", [(n,) for n in changes.removed_nodes])
        for node_id in changes.nodes:
            node = graph.nodes.get(node_id)
            if node is None:
                continue
            k = node.map_key
            db.execute(
                "INSERT OR REPLACE INTO nodes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (node_id, k.device, k.engine, k.map_epoch, node.keyframe_id, _blob(node.T_local_cam),
                 int(node.gravity_aligned), node.frame_seq, node.stamp_ns, _blob(graph.estimate(node_id))),
            )  # fmt: skip
        for edge_id in changes.edges:
            e = graph.edges.get(edge_id)
            if e is not None:
                db.execute("INSERT OR REPLACE INTO edges VALUES (?, ?, ?, ?, ?, ?, ?)",
                           (e.edge_id, e.kind.value, e.a, e.b, _blob(e.T_a_b), e.sigma_m, e.sigma_deg))  # fmt: skip
        if changes.estimates:
            db.executemany("UPDATE nodes SET T_global_cam = ? WHERE node_id = ?",
                           [(_blob(T), n) for n, T in graph.estimates().items()])  # fmt: skip
        for key, keyframe_id in changes.keyframes:
            kf = space.store.get(key, keyframe_id)
            if kf is not None:
                db.execute("INSERT OR REPLACE INTO keyframes VALUES (?, ?, ?, ?, ?)",
                           (key.device, key.engine, key.map_epoch, keyframe_id, keyframe_bytes(kf)))  # fmt: skip
        for key, keyframe_id in changes.removed_keyframes:
            db.execute("DELETE FROM keyframes WHERE device = ? AND engine = ? AND epoch = ? AND keyframe_id = ?",
                       (key.device, key.engine, key.map_epoch, keyframe_id))  # fmt: skip
        for key in changes.removed_maps:
            db.execute("DELETE FROM maps WHERE device = ? AND engine = ? AND epoch = ?", (key.device, key.engine,
                                                                                      key.map_epoch))  # fmt: skip
        for key in changes.maps:
            meta = space.meta.get(key)
            if meta is None:
                continue
            link = None if meta.link is None else json.dumps([meta.link[0], np.asarray(meta.link[1]).ravel().tolist(),
                                                               meta.link[2], meta.link[3]])  # fmt: skip
            db.execute("INSERT OR REPLACE INTO maps VALUES (?, ?, ?, ?, ?, ?, ?)",
                       (key.device, key.engine, key.map_epoch, int(meta.gravity_aligned), meta.via, meta.version,
                        link))  # fmt: skip
        for anchor_id in changes.removed_anchors:
            db.execute("DELETE FROM anchors WHERE anchor_id = ?", (anchor_id,))
        for anchor_id in changes.anchors:
            try:
                a = space.anchors.get(anchor_id)
            except Exception:  # removed since
                continue
            db.execute(
                "INSERT OR REPLACE INTO anchors VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (a.anchor_id, a.node_id, _blob(a.T_node_anchor), _blob(a.T_global_anchor), a.created_by,
                 a.created_unix_ms, a.updated_unix_ms, a.expires_unix_ms, a.etag, a.version, a.payload,
                 json.dumps(dict(a.attributes))),
            )  # fmt: skip
        saved = db.execute("SELECT MAX(constraint_id) FROM constraints").fetchone()[0] or 0
        db.executemany(
            "INSERT INTO constraints VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [(c.constraint_id, c.kind, _map_json(c.map_a), c.frame_seq_a, _map_json(c.map_b), c.frame_seq_b,
              _blob(c.T_a_b), c.inliers, c.accepted_unix_ms) for c in space.constraints if c.constraint_id > saved],
        )  # fmt: skip
        frame = {
            "frame_node": graph.frame_node,
            "T_global_frame_cam": (None if graph.T_global_frame_cam is None
                                   else graph.T_global_frame_cam.ravel().tolist()),
            "frame_fixed_unix_ms": space.frame_fixed_unix_ms,
        }
        db.execute("INSERT OR REPLACE INTO space VALUES ('frame', ?)", (json.dumps(frame),))


def _constraint(row) -> ConstraintRecord:
    cid, kind, a, frame_a, b, frame_b, T, inliers, accepted = row
    return ConstraintRecord(cid, kind, _map_of(a), frame_a, _map_of(b), frame_b, _matrix(T), inliers, accepted)


def constraints_after(space: SpaceMap, store: Store, after_id: int) -> list[ConstraintRecord]:
    """The accepted constraints after ``after_id``, oldest first: those the space no longer holds in memory from
    the file, the rest from memory (the newest are not saved yet)."""
    held = [c for c in space.constraints if c.constraint_id > after_id]
    oldest_held = space.constraints[0].constraint_id if space.constraints else None
    if oldest_held is not None and oldest_held <= after_id + 1:
        return held
    with store.read() as db:
        rows = db.execute("SELECT * FROM constraints WHERE constraint_id > ? AND constraint_id < ? "
                          "ORDER BY constraint_id", (after_id, oldest_held or 2**62)).fetchall()  # fmt: skip
    return [_constraint(row) for row in rows] + held


def save_all(space: SpaceMap, store: Store) -> None:
    """Write the whole state (a first save of a space that was held in memory)."""
    space.graph.take_new_edges()
    changes = Changes(
        nodes=set(space.graph.nodes), edges=set(space.graph.edges), estimates=True, maps=set(space.meta),
        keyframes={(k, kf.keyframe_id) for k in space.store.maps() for kf in space.store.keyframes(k)},
        anchors={a.anchor_id for a in space.anchors.all()},
    )  # fmt: skip
    save(space, store, changes)


def load(space: SpaceMap, store: Store) -> int:
    """Fill an empty ``space`` from ``store``; how many nodes came back."""
    with store.read() as db:
        frame_row = db.execute("SELECT value FROM space WHERE key = 'frame'").fetchone()
        maps = db.execute("SELECT * FROM maps").fetchall()
        nodes = db.execute("SELECT * FROM nodes ORDER BY node_id").fetchall()
        edges = db.execute("SELECT * FROM edges ORDER BY edge_id").fetchall()
        keyframes = db.execute("SELECT device, engine, epoch, data FROM keyframes").fetchall()
        anchors = db.execute("SELECT * FROM anchors").fetchall()
        # the audit in memory is the newest records (the file keeps every one): a long-lived space's start stays small
        constraints = db.execute("SELECT * FROM constraints ORDER BY constraint_id DESC LIMIT ?",
                                 (space.settings.max_constraint_records,)).fetchall()[::-1]  # fmt: skip
    graph_nodes, estimates = [], {}
    for node_id, device, engine, epoch, keyframe_id, T_local, gravity, frame_seq, stamp_ns, T_global in nodes:
        graph_nodes.append(Node(node_id, MapKey(device, engine, epoch), keyframe_id, _matrix(T_local), bool(gravity),
                                frame_seq, stamp_ns))  # fmt: skip
        if T_global is not None:
            estimates[node_id] = _matrix(T_global)
    graph_edges = [Edge(e, EdgeKind(kind), a, b, _matrix(T), sigma_m, sigma_deg)
                   for e, kind, a, b, T, sigma_m, sigma_deg in edges]  # fmt: skip
    frame = json.loads(frame_row[0]) if frame_row else {}
    T_frame = frame.get("T_global_frame_cam")
    space.graph.restore(graph_nodes, graph_edges, frame.get("frame_node"),
                        None if T_frame is None else np.array(T_frame).reshape(4, 4), estimates)  # fmt: skip
    space.frame_fixed_unix_ms = int(frame.get("frame_fixed_unix_ms") or 0)
    for device, engine, epoch, gravity, via, version, link in maps:
        key = MapKey(device, engine, epoch)
        meta = space.meta[key] = MapMeta(key, gravity_aligned=bool(gravity), via=via, version=int(version))
        if link:
            prev, T, sigma_m, sigma_deg = json.loads(link)
            meta.link = (int(prev), np.array(T).reshape(4, 4), float(sigma_m), float(sigma_deg))
    for node in graph_nodes:
        space.node_of[(node.map_key, node.keyframe_id)] = node.node_id
    by_key = {(n.map_key, n.keyframe_id): n.node_id for n in graph_nodes}
    for device, engine, epoch, blob in keyframes:
        kf = keyframe_of_bytes(blob)
        key = MapKey(device, engine, epoch)
        space.store.add(device, engine, epoch, kf)
        node_id = by_key.get((key, kf.keyframe_id))
        if node_id is not None:
            space.retrieval.add(node_id, kf.descriptors)
    for row in anchors:
        (anchor_id, node_id, T_node, T_global, created_by, created, updated, expires, etag, version, payload,
         attributes) = row  # fmt: skip
        if node_id is not None and node_id not in space.graph.nodes:
            node_id, T_node = None, None
        space.anchors.replace(Anchor(anchor_id, node_id, _matrix(T_node), _matrix(T_global), created_by, created,
                                     updated, expires, etag, version, bytes(payload or b""),
                                     json.loads(attributes)))  # fmt: skip
    space.constraints.extend(_constraint(row) for row in constraints)
    space.restored(max((c[0] for c in constraints), default=0))
    log.info("space %s: %d nodes, %d edges, %d keyframes, %d anchors restored", space.space, len(graph_nodes),
             len(graph_edges), len(keyframes), len(anchors))  # fmt: skip
    return len(graph_nodes)

"""The global map's SQLite state: a space saved as it goes comes back as it was (placements, anchors, constraints,
the frame), encrypted at rest when a key is given, and a deleted device's data is gone from the file too."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.errors import StoreError
from arcoord.common.sqlstore import open_store
from arcoord.globalmap import persist
from arcoord.globalmap.graph import pose_difference
from arcoord.globalmap.retrieval import BowRetrieval
from arcoord.globalmap.space import AnchorRequestIn, SpaceMap, SpaceSettings
from arcoord.globalmap.store import MapKey
from arcoord.globalmap.testing import WalkingDevice, yaw_shift

DT = 0.25
KEY = "k" * 40


def feed(sm, store, devices, seconds, start_s=0.0):
    for i in range(int(seconds / DT)):
        t = start_s + i * DT
        for d in devices:
            frame = int(round(t / DT))
            sm.add_engine_pose(d.name, d.engine, d.epoch, frame, d.T_local_body(t), True, True, t)
            sm.add_keyframe(d.name, d.engine, d.epoch, d.keyframe(t, frame_seq=frame, stamp_ns=int(t * 1e9)), t, 0)
        sm.alignments_due(t)
        if i % 4 == 0:
            persist.save(sm, store, sm.take_changes())
    persist.save(sm, store, sm.take_changes())


@pytest.fixture
def saved(tmp_path, world, world_vocabulary):
    a = WalkingDevice("a", world, np.eye(4), seed=1)
    b = WalkingDevice("b", world, yaw_shift(0.7, [1.0, -0.5, 0.0]), phase=0.3, seed=2)
    path = tmp_path / "lab" / "globalmap.sqlite"
    store = open_store(path, persist.SCHEMA, KEY)
    sm = SpaceMap("lab", BowRetrieval(world_vocabulary))
    feed(sm, store, [a, b], 8.0)
    hosted = sm.anchor_request(AnchorRequestIn("HOST", device="b", anchor_id="cup", frame_seq=30,
                                               T_cam_anchor=np.eye(4), payload=b"\x01secret-payload"), 5)  # fmt: skip
    assert hosted.status == "OK"
    persist.save(sm, store, sm.take_changes())
    store.close()
    return path, sm, (a, b)


def test_a_saved_space_comes_back_as_it_was(saved, world_vocabulary):
    path, before, _ = saved
    after = SpaceMap("lab", BowRetrieval(world_vocabulary))
    with open_store(path, persist.SCHEMA, KEY) as store:
        assert persist.load(after, store) == len(before.graph.nodes)
    assert after.graph.frame_node == before.graph.frame_node
    for key in (MapKey("a", "vio", 0), MapKey("b", "vio", 0)):
        p, q = before.graph.placement(key), after.graph.placement(key)
        assert q is not None and pose_difference(p.T_global_local, q.T_global_local)[0] < 5e-3  # solved afresh
        assert after.meta[key].via == before.meta[key].via and after.meta[key].version == before.meta[key].version
    assert len(after.retrieval) == len(before.retrieval) and after.store.summary() == before.store.summary()
    assert [c.constraint_id for c in after.constraints] == [c.constraint_id for c in before.constraints]
    cup_before, cup_after = before.anchors.get("cup"), after.anchors.get("cup")
    assert cup_after.etag == cup_before.etag and cup_after.payload == b"\x01secret-payload"
    assert pose_difference(cup_after.T_global_anchor, cup_before.T_global_anchor)[0] < 5e-3
    assert after.take_anchor_changes()[0]  # a restarted map publishes its anchors again
    # and it goes on: a new keyframe of b after the restart is placed through the restored graph
    b = saved[2][1]
    kf = WalkingDevice("b", b.world, b.T_world_local,
                       phase=0.3, seed=2).keyframe(8.25, keyframe_id=10_000, frame_seq=33, stamp_ns=int(8.25e9))
    after.add_keyframe("b", "vio", 0, kf, 8.25, 0)
    assert after.graph.placed(after.graph.maps[MapKey("b", "vio", 0)].nodes[-1])


def test_a_restart_holds_only_the_newest_constraints_in_memory_and_serves_the_rest(saved, world_vocabulary):
    path, before, _ = saved
    ids = [c.constraint_id for c in before.constraints]
    assert len(ids) >= 4
    after = SpaceMap("lab", BowRetrieval(world_vocabulary), SpaceSettings(max_constraint_records=len(ids) // 2))
    with open_store(path, persist.SCHEMA, KEY) as store:
        persist.load(after, store)
        with store.read() as db:
            on_file = db.execute("SELECT COUNT(*) FROM constraints").fetchone()[0]
    assert [c.constraint_id for c in after.constraints] == ids[-(len(ids) // 2):] and on_file == len(ids)
    with open_store(path, persist.SCHEMA, KEY) as store:  # those it let go are read from the file
        for after_id in (0, ids[1], ids[-2], ids[-1]):
            asked = persist.constraints_after(after, store, after_id)
            assert [c.constraint_id for c in asked] == [i for i in ids if i > after_id]
        first = persist.constraints_after(after, store, 0)[0]
        assert first.map_a == before.constraints[0].map_a and np.allclose(first.T_a_b, before.constraints[0].T_a_b)


def test_the_file_is_encrypted_and_needs_its_key(saved, world_vocabulary):
    path, _, _ = saved
    raw = path.read_bytes() + b"".join(p.read_bytes() for p in path.parent.glob("*-wal"))
    assert b"secret-payload" not in raw and b"SQLite format 3" not in raw[:16]
    with pytest.raises(StoreError, match="ARCOORD_STORE_KEY"):
        open_store(path, persist.SCHEMA)
    with pytest.raises(StoreError):
        open_store(path, persist.SCHEMA, "w" * 40)


def test_a_forgotten_device_is_gone_from_the_file(saved, world_vocabulary):
    path, sm, _ = saved
    with open_store(path, persist.SCHEMA, KEY) as store:
        sm.forget_device("a")
        persist.save(sm, store, sm.take_changes())
        with store.read() as db:
            for table in ("nodes", "keyframes", "maps"):
                assert db.execute(f"SELECT COUNT(*) FROM {table} WHERE device = 'a'").fetchone()[0] == 0
            ids = {r[0] for r in db.execute("SELECT node_id FROM nodes")}
            assert all(a in ids and b in ids for a, b in db.execute("SELECT a, b FROM edges"))
            of_a = "SELECT COUNT(*) FROM constraints WHERE a LIKE '[\"a\"%' OR b LIKE '[\"a\"%'"
            assert db.execute(of_a).fetchone()[0] == 0
        again = SpaceMap("lab", BowRetrieval(world_vocabulary))
        persist.load(again, store)
    assert not any(n.map_key.device == "a" for n in again.graph.nodes.values())
    assert again.graph.maps[MapKey("b", "vio", 0)].placed and "cup" in {a.anchor_id for a in again.anchors.all()}


def test_keyframes_round_trip_exactly(world):
    kf = WalkingDevice("a", world, np.eye(4), seed=4).keyframe(1.0, frame_seq=4, stamp_ns=123)
    back = persist.keyframe_of_bytes(persist.keyframe_bytes(kf))
    for field in ("keypoints_px", "octaves", "angles_deg", "landmark_ids", "descriptors", "T_local_cam", "T_body_cam"):
        np.testing.assert_allclose(getattr(back, field), getattr(kf, field), atol=1e-9)
    assert back.landmark_positions_local_m.keys() == kf.landmark_positions_local_m.keys()
    assert (back.frame_seq, back.capture_stamp_ns, back.metric, back.gravity_aligned) == (4, 123, True, True)


def test_a_room_walked_again_and_again_keeps_a_graph_of_its_size_and_comes_back(tmp_path, world, world_vocabulary):
    """Laps of the same room: nodes without descriptors beyond ``max_bare_nodes`` are folded into the nodes
    before them; the second device stays where it truly is, the anchor where it was put, and the folded graph is
    what comes back from the file."""
    a = WalkingDevice("a", world, np.eye(4), seed=1)
    b = WalkingDevice("b", world, yaw_shift(0.7, [1.0, -0.5, 0.0]), phase=0.3, seed=2)
    store = open_store(tmp_path / "globalmap.sqlite", persist.SCHEMA)
    sm = SpaceMap("lab", BowRetrieval(world_vocabulary), SpaceSettings(max_bare_nodes=20))
    feed(sm, store, [a, b], 8.0)
    hosted = sm.anchor_request(AnchorRequestIn("HOST", device="b", anchor_id="cup", frame_seq=30,
                                               T_cam_anchor=np.eye(4)), 5)  # fmt: skip
    assert hosted.status == "OK"
    true_anchor = b.T_world_cam(30 * DT)
    feed(sm, store, [a, b], 62.0, start_s=8.0)  # two more laps of the 30 s ellipse
    assert sm.counts["nodes_folded"] > 0
    assert len(sm.graph.nodes) - len(sm.retrieval) <= 21
    off_m, off_deg = pose_difference(sm.graph.placement(MapKey("b", "vio", 0)).T_global_local, b.T_world_local)
    assert off_m < 0.03 and off_deg < 1.0
    anchor = sm.anchors.get("cup")
    assert anchor.node_id in sm.graph.nodes and pose_difference(anchor.T_global_anchor, true_anchor)[0] < 0.03
    store.close()
    after = SpaceMap("lab", BowRetrieval(world_vocabulary))
    with open_store(tmp_path / "globalmap.sqlite", persist.SCHEMA) as again:
        assert persist.load(after, again) == len(sm.graph.nodes)
    assert set(after.graph.edges) == set(sm.graph.edges)
    assert after.anchors.get("cup").node_id == anchor.node_id
    off_m, _ = pose_difference(after.graph.placement(MapKey("b", "vio", 0)).T_global_local, b.T_world_local)
    assert off_m < 0.03

"""The global map's keyframe store: maps per (device, engine, epoch), the bound per map, validation."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.errors import ArcoordError
from arcoord.common.geometry import quat_wxyz_from_rotation, so3_exp
from arcoord.globalmap.store import KeyframeStore, MapKey, MapStoreError, make_keyframe, transform_of


def keyframe(keyframe_id: int, n: int = 3, descriptor_bytes: int = 32, **overrides):
    rng = np.random.default_rng(keyframe_id)
    fields = dict(
        keyframe_id=keyframe_id,
        position_m=(0.1 * keyframe_id, 0.0, 1.0),
        quat_wxyz=(1.0, 0.0, 0.0, 0.0),
        keypoints_px=rng.uniform(0, 640, (n, 2)),
        descriptors=rng.integers(0, 256, n * descriptor_bytes, dtype=np.uint8).tobytes(),
        descriptor_bytes=descriptor_bytes,
        landmark_ids=[7] + [-1] * (n - 1) if n else [],
        landmarks={7: (0.5, -0.2, 3.0)},
        intrinsics_px=(458.0, 457.0, 367.0, 248.0),
    )
    return make_keyframe(**(fields | overrides))


def test_keyframe_fields_are_kept():
    R = so3_exp(np.array([0.1, -0.2, 0.3]))
    kf = keyframe(4, n=5, quat_wxyz=tuple(quat_wxyz_from_rotation(R)), frame_seq=40, capture_stamp_ns=123)
    assert len(kf) == 5 and kf.descriptor_bytes == 32 and kf.descriptors.shape == (5, 32)
    np.testing.assert_allclose(kf.T_local_cam[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(kf.T_local_cam[:3, 3], (0.4, 0.0, 1.0))
    assert kf.landmark_ids.tolist() == [7, -1, -1, -1, -1] and kf.octaves.tolist() == [0] * 5
    np.testing.assert_allclose(kf.landmark_positions_local_m[7], (0.5, -0.2, 3.0))
    assert (kf.frame_seq, kf.capture_stamp_ns, kf.intrinsics_px) == (40, 123, (458.0, 457.0, 367.0, 248.0))
    assert not kf.metric and not kf.gravity_aligned and kf.scale_factor == 1.0
    np.testing.assert_allclose(kf.T_body_cam, np.eye(4))
    positions, descriptors, ids = kf.landmark_points()
    assert ids.tolist() == [7] and np.allclose(positions, [(0.5, -0.2, 3.0)]) and descriptors.shape == (1, 32)
    with pytest.raises(ValueError):
        kf.descriptors[0, 0] = 1  # read-only


def test_oldest_keyframes_are_evicted_and_counted():
    store = KeyframeStore(max_keyframes_per_map=3)
    dropped = [store.add("phone1", "orb", 1, keyframe(i)) for i in range(5)]
    assert dropped == [0, 0, 0, 1, 1]
    key = MapKey("phone1", "orb", 1)
    assert [k.keyframe_id for k in store.keyframes(key)] == [2, 3, 4]
    summary = store.map_summary(key)
    assert (summary.keyframes, summary.evicted, summary.newest_keyframe_id) == (3, 2, 4)
    assert store.summary().evicted == 2

    # A keyframe re-published (refined pose) replaces the held one and keeps its place.
    store.add("phone1", "orb", 1, keyframe(3, position_m=(9.0, 9.0, 9.0)))
    assert [k.keyframe_id for k in store.keyframes(key)] == [2, 3, 4]
    assert store.keyframes(key)[1].T_local_cam[0, 3] == 9.0 and store.map_summary(key).evicted == 2

    # Lowering the bound trims now; raising it keeps what is there.
    assert store.set_max_keyframes_per_map(1) == 2
    assert [k.keyframe_id for k in store.keyframes(key)] == [4] and store.map_summary(key).evicted == 4
    assert store.set_max_keyframes_per_map(10) == 0
    with pytest.raises(MapStoreError):
        store.set_max_keyframes_per_map(0)


def test_a_new_epoch_starts_a_new_map_and_keeps_the_old_ones():
    store = KeyframeStore(max_keyframes_per_map=2)
    for i in range(3):
        store.add("phone1", "orb", 0, keyframe(i))
    store.add("phone1", "orb", 1, keyframe(0))  # the engine reset: its keyframe ids start again
    store.add("phone1", "vio", 0, keyframe(10))
    store.add("phone2", "orb", 0, keyframe(20))
    store.add("phone1", "orb", 0, keyframe(3))  # a late keyframe of the old epoch still lands in its own map
    assert store.maps() == [("phone1", "orb", 0), ("phone1", "orb", 1), ("phone1", "vio", 0), ("phone2", "orb", 0)]
    assert [k.keyframe_id for k in store.keyframes(("phone1", "orb", 0))] == [2, 3]
    assert [k.keyframe_id for k in store.keyframes(("phone1", "orb", 1))] == [0]
    assert store.latest_epoch("phone1", "orb") == 1 and store.latest_epoch("phone2", "vio") is None
    assert store.keyframes(("nobody", "orb", 0)) == []
    summary = store.summary()
    assert (summary.maps, summary.keyframes, summary.evicted) == (4, 5, 2)


@pytest.mark.parametrize(
    ("overrides", "reason"),
    [
        ({"position_m": (0.0, float("nan"), 0.0)}, "bad_pose"),
        ({"quat_wxyz": (1.0, 0.0, 0.0, float("inf"))}, "bad_pose"),
        ({"quat_wxyz": (0.0, 0.0, 0.0, 0.0)}, "bad_quaternion"),  # an unset Pose message
        ({"quat_wxyz": (1.0, 0.1, 0.0, 0.0)}, "bad_quaternion"),
        # finite but far beyond any room: their squares overflow the graph's and the matcher's sums
        ({"position_m": (0.0, 3e5, 0.0)}, "bad_pose"),
        ({"quat_wxyz": (1e300, 0.0, 0.0, 0.0)}, "bad_quaternion"),
        ({"landmarks": {7: (0.0, 1e200, 1.0)}}, "bad_landmarks"),
        ({"descriptors": b"\x00" * 95}, "bad_descriptors"),
        ({"descriptor_bytes": 0, "descriptors": b""}, "bad_descriptors"),
        ({"keypoints_px": [(1.0, float("nan"))] * 3}, "bad_keypoints"),
        ({"keypoints_px": np.zeros((3, 3))}, "bad_keypoints"),
        ({"landmark_ids": [1, 2]}, "bad_keypoints"),
        ({"landmarks": {7: (0.0, float("nan"), 1.0)}}, "bad_landmarks"),
        ({"intrinsics_px": (float("nan"), 1.0, 1.0, 1.0)}, "bad_intrinsics"),
    ],
)
def test_invalid_keyframes_are_refused_with_a_reason(overrides, reason):
    with np.errstate(all="raise"), pytest.raises(MapStoreError) as raised:  # refused, not computed with first
        keyframe(1, **overrides)
    assert raised.value.reason == reason and isinstance(raised.value, ArcoordError)


def test_a_quaternion_slightly_off_unit_is_normalised():
    T = transform_of((0, 0, 0), (1.0 + 5e-4, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(T, np.eye(4), atol=1e-12)
    assert keyframe(1, n=0, descriptors=b"", descriptor_bytes=0).descriptors.shape == (0, 0)


def test_ids_and_epochs_are_checked():
    store = KeyframeStore()
    for device, engine, epoch, reason in (("a/b", "orb", 0, "bad_id"), ("a", "*", 0, "bad_id"),
                                          ("a", "orb", -1, "bad_epoch")):  # fmt: skip
        with pytest.raises(MapStoreError) as raised:
            store.add(device, engine, epoch, keyframe(1))
        assert raised.value.reason == reason
    assert store.maps() == []


def test_body_pose_metric_and_gravity_are_kept_and_a_device_can_be_removed():
    kf = keyframe(2, body_position_m=(0.02, -0.05, 0.01), body_quat_wxyz=(0.0, 1.0, 0.0, 0.0), metric=True,
                  gravity_aligned=True, scale_factor=1.2)  # fmt: skip
    np.testing.assert_allclose(kf.T_body_cam[:3, 3], (0.02, -0.05, 0.01))
    np.testing.assert_allclose(kf.T_body_cam[:3, :3], np.diag([1.0, -1.0, -1.0]))
    assert kf.metric and kf.gravity_aligned and kf.scale_factor == pytest.approx(1.2)
    with pytest.raises(MapStoreError):
        keyframe(3, scale_factor=0.5)
    store = KeyframeStore(max_keyframes_per_map=2)
    for i in range(3):
        store.add("phone1", "vio", 0, keyframe(i))
    store.add("phone2", "vio", 0, keyframe(9))
    assert store.take_evicted(("phone1", "vio", 0)) == [0] and store.take_evicted(("phone1", "vio", 0)) == []
    assert store.get(("phone1", "vio", 0), 2).keyframe_id == 2 and store.get(("phone1", "vio", 0), 0) is None
    assert store.remove_device("phone1") == 2
    assert store.maps() == [("phone2", "vio", 0)] and store.latest_epoch("phone1", "vio") is None

"""Landmarks the global map triangulates between two keyframes of one map, on synthetic keyframes of known geometry."""

from __future__ import annotations

import dataclasses

import numpy as np

from arcoord.common.geometry import invert_transform
from arcoord.globalmap.testing import WalkingDevice
from arcoord.globalmap.triangulate import TRIANGULATED_ID_BASE, TriangulateSettings, baseline_m, extend, first_id

WALL_LANDMARKS = 600  # WalkingDevice's keypoints before its clutter


def bare(keyframe):
    """The keyframe as an engine with no landmarks on it would publish it."""
    ids = np.full(len(keyframe), -1, np.int64)
    ids.setflags(write=False)
    return dataclasses.replace(keyframe, landmark_ids=ids, landmark_positions_local_m={})


def keyframe_of(device: WalkingDevice, t_s: float):
    """(a keyframe of ``device`` at ``t_s``, the world landmark row of each of its keypoints (-1: clutter))."""
    kf = device.keyframe(t_s)
    rows = np.where(kf.landmark_ids >= 0, kf.landmark_ids - 1_000_000 * (device.seed + 1), -1)  # the engine's ids
    return kf, rows


def truth_local(device: WalkingDevice, world_rows: np.ndarray) -> np.ndarray:
    """Where world landmarks truly are in the device's local frame."""
    T_local_world = invert_transform(device.T_world_local)
    return device.world.positions_m[world_rows] @ T_local_world[:3, :3].T + T_local_world[:3, 3]


def test_free_keypoints_of_two_keyframes_become_landmarks_where_the_walls_are(world):
    device = WalkingDevice("a", world, np.eye(4), seed=3, pixel_noise_px=0.5)
    (old_full, old_rows), (new_full, new_rows) = keyframe_of(device, 0.0), keyframe_of(device, 2.0)
    assert baseline_m(old_full, new_full) > TriangulateSettings().min_baseline_m
    old, new = bare(old_full), bare(new_full)
    start = first_id(7)
    new2, old2, next_id = extend(new, old, start)
    made = next_id - start
    shared = len(set(old_rows[old_rows >= 0].tolist()) & set(new_rows[new_rows >= 0].tolist()))
    assert shared > 50 and made >= 0.8 * shared  # most of what the two views share
    rows = np.flatnonzero(new2.landmark_ids >= 0)
    assert len(rows) == made and new2.landmark_ids[rows].min() >= TRIANGULATED_ID_BASE
    assert set(new2.landmark_ids[rows].tolist()) == set(old2.landmark_ids[old2.landmark_ids >= 0].tolist())
    assert rows.max() < WALL_LANDMARKS  # clutter (random descriptors, random places) never becomes a landmark
    positions = np.array([new2.landmark_positions_local_m[int(i)] for i in new2.landmark_ids[rows]])
    error_m = np.linalg.norm(positions - truth_local(device, new_rows[rows]), axis=1)
    assert np.median(error_m) < 0.03 and np.percentile(error_m, 90) < 0.10
    # the same physical point: the old keyframe's keypoint on that landmark sees the same wall landmark
    row_of_old = {int(i): r for r, i in enumerate(old2.landmark_ids.tolist()) if i >= 0}
    landmarks = new2.landmark_ids[rows].tolist()
    same = [old_rows[row_of_old[int(i)]] == new_rows[r] for r, i in zip(rows.tolist(), landmarks)]
    assert np.mean(same) > 0.97
    assert new.landmark_ids.max() == -1  # the inputs are left as they were


def test_a_match_on_a_landmark_the_older_keyframe_holds_takes_that_landmark(world):
    device = WalkingDevice("a", world, np.eye(4), seed=4)
    old, new = keyframe_of(device, 0.0)[0], bare(keyframe_of(device, 2.0)[0])
    new2, old2, next_id = extend(new, old, first_id(1))
    held = set(old.landmark_positions_local_m)
    taken = [int(i) for i in new2.landmark_ids.tolist() if i >= 0]
    assert len(taken) >= 40 and set(taken) <= held and next_id == first_id(1)  # nothing new: all were held
    assert old2 is old
    for i in taken[:20]:
        assert np.array_equal(new2.landmark_positions_local_m[i], old.landmark_positions_local_m[i])


def test_keyframes_too_close_or_with_a_wrong_relative_pose_triangulate_little(world):
    device = WalkingDevice("a", world, np.eye(4), seed=5)
    old, near, far = (bare(keyframe_of(device, t)[0]) for t in (0.0, 0.2, 2.0))
    assert extend(near, old, 0)[2] == 0  # 4 cm apart: no baseline to triangulate on
    good = extend(far, old, 0)[2]
    # the newer camera pitched 3 degrees off where it was: its rays no longer meet the older camera's
    turned = far.T_local_cam.copy()
    c, s = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
    turned[:3, :3] = turned[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    turned.setflags(write=False)
    wrong = extend(dataclasses.replace(far, T_local_cam=turned), old, 0)[2]
    assert good >= 60 and wrong < good / 5

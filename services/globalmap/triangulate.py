"""More landmarks for a map's keyframes: ORB keypoints matched between two of its keyframes and triangulated.

Pure (numpy, OpenCV's matcher). An engine attaches landmarks to the keypoints its own map tracks, which is few
for a filter-style VIO (about a hundred of a keyframe's thousand keypoints), and verification can only count
inliers on landmarks. Two keyframes of one metric map have a relative pose the engine measured, so their
keypoints without landmarks can be matched by descriptor and kept where the geometry agrees: a keypoint whose
match carries a landmark takes that landmark if it reprojects there (one id per physical point across the map's
keyframes: verification's ratio test would otherwise see two near-identical descriptors for one place), and a
pair of free keypoints becomes a new landmark when its triangulation lies in front of both cameras, reprojects
within ``max_error_px`` (times the keypoint's pyramid scale) in both, and is seen from views at least
``min_parallax_deg`` apart.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from arcoord.common.geometry import invert_transform
from arcoord.globalmap.store import StoredKeyframe

# ids of the landmarks the global map triangulates: above any an engine gives, one range per node
TRIANGULATED_ID_BASE = 1 << 52
IDS_PER_NODE = 1 << 16


@dataclass(frozen=True)
class TriangulateSettings:
    max_hamming: int = 50  # of 256 bits
    ratio: float = 0.8  # Lowe's ratio test
    max_error_px: float = 3.0  # reprojection in both views, at pyramid level 0 (as verification counts inliers)
    min_parallax_deg: float = 5.0
    min_depth_m: float = 0.1
    max_depth_m: float = 20.0
    min_baseline_m: float = 0.25  # two keyframes closer than this triangulate nothing


def first_id(node_id: int) -> int:
    """The first landmark id the global map gives to the landmarks it triangulates at node ``node_id``."""
    return TRIANGULATED_ID_BASE + int(node_id) * IDS_PER_NODE


def is_triangulated(landmark_ids: np.ndarray) -> np.ndarray:
    """Which of these landmarks the global map triangulated (the others are an engine's)."""
    return np.asarray(landmark_ids) >= TRIANGULATED_ID_BASE


def baseline_m(a: StoredKeyframe, b: StoredKeyframe) -> float:
    """How far apart two keyframes' cameras are."""
    return float(np.linalg.norm(a.T_local_cam[:3, 3] - b.T_local_cam[:3, 3]))


def _K(keyframe: StoredKeyframe) -> np.ndarray | None:
    fx, fy, cx, cy = keyframe.intrinsics_px
    if fx <= 0 or fy <= 0:
        return None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _reprojection_px(K: np.ndarray, T_cam_local: np.ndarray, points_m: np.ndarray, keypoints_px: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(pixel error (M,), depth (M,)) of local points against keypoints, seen at ``T_cam_local``."""
    p = points_m @ T_cam_local[:3, :3].T + T_cam_local[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    error = np.linalg.norm(uv - keypoints_px, axis=1)
    return np.where(np.isfinite(error), error, np.inf), z


def _pairs(query: np.ndarray, train: np.ndarray, settings: TriangulateSettings) -> np.ndarray:
    """(K, 2) rows (query, train): the ratio test, each train row taken once (by its nearest query)."""
    if len(query) < 1 or len(train) < 2:
        return np.empty((0, 2), np.int64)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(query, train, k=2)
    kept = [(a.distance, a.queryIdx, a.trainIdx) for a, b in (m for m in knn if len(m) == 2)
            if a.distance <= settings.max_hamming and a.distance < settings.ratio * b.distance]  # fmt: skip
    taken, out = set(), []
    for _, q, t in sorted(kept):
        if t not in taken:
            taken.add(t)
            out.append((q, t))
    return np.array(out, np.int64).reshape(-1, 2)


def extend(new: StoredKeyframe, old: StoredKeyframe, next_id: int, settings: TriangulateSettings = TriangulateSettings()
           ) -> tuple[StoredKeyframe, StoredKeyframe, int]:  # fmt: skip
    """(``new`` and ``old`` with the landmarks their free keypoints gain, the next unused id): ``new``'s keypoints
    without a landmark matched to ``old``'s; both keyframes of one map (their poses in one local frame)."""
    K = _K(new)
    if K is None or _K(old) is None or new.descriptor_bytes != 32 or old.descriptor_bytes != 32:
        return new, old, next_id
    T_new, T_old = invert_transform(new.T_local_cam), invert_transform(old.T_local_cam)  # cameras from local
    free_new = np.flatnonzero(new.landmark_ids < 0)
    if baseline_m(new, old) < settings.min_baseline_m or not len(free_new):
        return new, old, next_id
    pairs = _pairs(new.descriptors[free_new], old.descriptors, settings)
    if not len(pairs):
        return new, old, next_id
    rows_new, rows_old = free_new[pairs[:, 0]], pairs[:, 1]
    scale_new = new.scale_factor ** new.octaves[rows_new].astype(float)
    scale_old = old.scale_factor ** old.octaves[rows_old].astype(float)
    ids_new, ids_old = new.landmark_ids.copy(), old.landmark_ids.copy()
    held_new, held_old = dict(new.landmark_positions_local_m), dict(old.landmark_positions_local_m)
    on_new = set(ids_new[ids_new >= 0].tolist())

    # a match on one of old's landmarks: that landmark, where it reprojects
    old_ids = ids_old[rows_old]
    known = np.flatnonzero([(i >= 0 and int(i) in held_old and int(i) not in on_new) for i in old_ids.tolist()])
    if len(known):
        points = np.array([held_old[int(i)] for i in old_ids[known].tolist()], float).reshape(-1, 3)
        error, z = _reprojection_px(K, T_new, points, new.keypoints_px[rows_new[known]].astype(float))
        for j in known[(error <= settings.max_error_px * scale_new[known]) & (z > settings.min_depth_m)].tolist():
            landmark = int(old_ids[j])
            if landmark not in on_new:
                ids_new[rows_new[j]] = landmark
                held_new[landmark] = held_old[landmark]
                on_new.add(landmark)

    # a match of two free keypoints: a new landmark where the geometry holds
    free = np.flatnonzero(old_ids < 0)
    if len(free):
        a, b = rows_new[free], rows_old[free]
        P_new, P_old = K @ T_new[:3], _K(old) @ T_old[:3]
        px_new, px_old = new.keypoints_px[a].astype(float), old.keypoints_px[b].astype(float)
        X = cv2.triangulatePoints(P_new, P_old, px_new.T, px_old.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            points = (X[:3] / X[3]).T
        error_new, z_new = _reprojection_px(K, T_new, points, px_new)
        error_old, z_old = _reprojection_px(_K(old), T_old, points, px_old)
        ray_new = points - new.T_local_cam[:3, 3]
        ray_old = points - old.T_local_cam[:3, 3]
        lengths = np.linalg.norm(ray_new, axis=1) * np.linalg.norm(ray_old, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            cos = np.sum(ray_new * ray_old, axis=1) / lengths
        good = (
            np.isfinite(points).all(axis=1)
            & (z_new > settings.min_depth_m) & (z_new < settings.max_depth_m)
            & (z_old > settings.min_depth_m) & (z_old < settings.max_depth_m)
            & (error_new <= settings.max_error_px * scale_new[free])
            & (error_old <= settings.max_error_px * scale_old[free])
            & (cos < np.cos(np.radians(settings.min_parallax_deg)))
        )  # fmt: skip
        for j in np.flatnonzero(good).tolist():
            landmark = next_id
            next_id += 1
            ids_new[a[j]], ids_old[b[j]] = landmark, landmark
            position = points[j].copy()
            position.setflags(write=False)
            held_new[landmark] = held_old[landmark] = position
    return _with(new, ids_new, held_new), _with(old, ids_old, held_old), next_id


def _with(keyframe: StoredKeyframe, ids: np.ndarray, held: dict) -> StoredKeyframe:
    """``keyframe`` with these landmarks (itself when they are its own)."""
    if np.array_equal(ids, keyframe.landmark_ids):
        return keyframe
    ids.setflags(write=False)
    return replace(keyframe, landmark_ids=ids, landmark_positions_local_m=held)

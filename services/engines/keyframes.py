"""Keyframe features for the global map, shared by the engines: ORB on the raw image, landmarks attached by projection.

Pure (numpy, OpenCV). cv2's ORB detects and describes multi-scale keypoints on the raw (distorted) image; their
positions are undistorted to the calibration's ideal pinhole camera (the bus ``Keypoint`` convention); each map
point the engine knows is projected through that pinhole camera with the keyframe's pose and attached to the
nearest keypoint within ``attach_px`` x the keypoint's scale (one landmark per keypoint, nearest first).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from arcoord.common.calibration import undistort_pixels
from arcoord.common.datasets.euroc import CameraCalibration
from arcoord.common.geometry import invert_transform


@dataclass(frozen=True)
class OrbFeatures:
    """What cv2's ORB is asked for (ORB-SLAM3's pyramid by default)."""

    n_features: int = 1000
    scale_factor: float = 1.2
    n_levels: int = 8
    fast_threshold: int = 20

    def make(self) -> cv2.ORB:
        return cv2.ORB_create(self.n_features, self.scale_factor, self.n_levels, 31, 0, 2, cv2.ORB_HARRIS_SCORE, 31,
                              self.fast_threshold)  # fmt: skip


@dataclass(frozen=True, eq=False)
class Features:
    keypoints_px: np.ndarray  # (N, 2) float32, undistorted
    octaves: np.ndarray  # (N,) int64
    angles_deg: np.ndarray  # (N,) float32
    descriptors: np.ndarray  # (N, 32) uint8


def detect(orb: cv2.ORB, gray: np.ndarray, camera: CameraCalibration) -> Features:
    """ORB keypoints of the raw image with their descriptors; positions undistorted."""
    keypoints, descriptors = orb.detectAndCompute(gray, None)
    n = len(keypoints)
    if descriptors is None or not n:
        return Features(np.zeros((0, 2), np.float32), np.zeros(0, np.int64), np.zeros(0, np.float32),
                        np.zeros((0, 32), np.uint8))  # fmt: skip
    raw = np.array([k.pt for k in keypoints], np.float32).reshape(n, 2)
    return Features(
        undistort_pixels(camera, raw),
        np.array([k.octave for k in keypoints], np.int64),
        np.array([k.angle for k in keypoints], np.float32),
        np.asarray(descriptors, np.uint8).reshape(n, 32),
    )


def project(K: np.ndarray, T_cam_local: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """(N, 2) pinhole pixels of local points (rows behind the camera come out far away, never near a keypoint)."""
    p = points_local @ T_cam_local[:3, :3].T + T_cam_local[:3, 3]
    z = np.where(p[:, 2] > 1e-9, p[:, 2], np.nan)
    uv = (p[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return np.nan_to_num(uv, nan=-1e9)


def attach(
    keypoints_px: np.ndarray, octaves: np.ndarray, scale_factor: float, K: np.ndarray, T_local_cam: np.ndarray,
    landmark_ids: np.ndarray, landmarks_local_m: np.ndarray, attach_px: float = 2.5,
) -> np.ndarray:  # fmt: skip
    """(N,) landmark id of each keypoint (-1: none): each landmark on the nearest keypoint its projection lands
    within ``attach_px`` x that keypoint's scale of, one landmark per keypoint, nearest first."""
    n = len(keypoints_px)
    out = np.full(n, -1, np.int64)
    if not n or not len(landmark_ids):
        return out
    uv = project(K, invert_transform(T_local_cam), np.asarray(landmarks_local_m, float).reshape(-1, 3))
    dist, index = cKDTree(keypoints_px).query(uv)
    radius = attach_px * scale_factor ** octaves[np.minimum(index, n - 1)]
    hit = np.flatnonzero(np.isfinite(dist) & (dist <= radius))
    for i in hit[np.argsort(dist[hit])]:
        if out[index[i]] < 0:
            out[index[i]] = landmark_ids[i]
    return out

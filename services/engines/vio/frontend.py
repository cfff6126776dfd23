"""The vio front end: sparse corners tracked frame to frame with pyramidal KLT, outliers removed by RANSAC.

Each track has a stable integer id. ``track`` runs on every frame: KLT from the previous frame (seeded
with a gyro-predicted position when a rotation is given, which keeps fast turns inside KLT's basin),
a forward-backward check, then a fundamental-matrix RANSAC on undistorted pixels. ``detect`` tops the
tracks up with Shi-Tomasi corners away from existing ones; the engine calls it on keyframes only.
Pixels: ``raw`` are image pixels (distorted), ``undistorted`` are pixels of the ideal pinhole camera K.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from arcoord.common.calibration import undistort_pixels
from arcoord.common.datasets.euroc import CameraCalibration
from arcoord.engines.vio.settings import VioSettings

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TrackedFeatures:
    """The tracks alive in one frame: ids (N,) int64, raw and undistorted pixels (N, 2) float32.

    ``tracked``: tracks KLT followed into this frame (before RANSAC), ``inliers``: those RANSAC kept.
    """

    ids: np.ndarray
    raw_px: np.ndarray
    undistorted_px: np.ndarray
    tracked: int
    inliers: int

    def __len__(self) -> int:
        return int(self.ids.shape[0])


ORB_PATCH_RADIUS_PX = 15  # ORB's 31 px patch


def _disc_offsets(radius: int) -> tuple[np.ndarray, np.ndarray]:
    y, x = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    inside = x * x + y * y <= radius * radius + radius  # the rounded disc, as ORB's umax
    return x[inside], y[inside]


_DISC_X, _DISC_Y = _disc_offsets(ORB_PATCH_RADIUS_PX)


def intensity_centroid_angles_deg(gray: np.ndarray, px: np.ndarray) -> np.ndarray:
    """ORB's orientation of corners at ``px`` (N, 2) of ``gray``: the angle of the disc's intensity centroid.

    Degrees in [0, 360), image axes (x right, y down), as ``cv2.ORB`` sets ``KeyPoint.angle`` when it detects;
    ORB's ``compute`` on given keypoints keeps their angle instead, so a tracked corner gets it from here.
    Pixels are rounded; the image is taken as edge-padded, so corners near the border get an angle too.
    """
    px = np.asarray(px, float).reshape(-1, 2)
    if px.size == 0:
        return np.empty(0, np.float32)
    h, w = gray.shape
    cx, cy = np.rint(px[:, 0]).astype(np.int64), np.rint(px[:, 1]).astype(np.int64)
    rows = np.clip(cy[:, None] + _DISC_Y[None, :], 0, h - 1)  # clipping: the edge-padded image
    cols = np.clip(cx[:, None] + _DISC_X[None, :], 0, w - 1)
    patches = gray[rows, cols].astype(np.float32)  # (N, disc)
    m10 = patches @ _DISC_X.astype(np.float32)
    m01 = patches @ _DISC_Y.astype(np.float32)
    return (np.degrees(np.arctan2(m01, m10)) % 360.0).astype(np.float32)


class KltFrontend:
    """Tracks corners through a camera's frames; one instance per camera stream."""

    def __init__(self, camera: CameraCalibration, settings: VioSettings = VioSettings()):
        self.camera = camera
        self.settings = settings
        self.K = camera.K
        self.K_inv = np.linalg.inv(self.K)
        self.distortion = np.asarray(camera.distortion_coefficients, dtype=np.float64)
        self._next_id = 0
        self._prev_pyramid: list[np.ndarray] | None = None
        self._prev_gray: np.ndarray | None = None
        self.ids = np.empty(0, np.int64)
        self.raw_px = np.empty((0, 2), np.float32)
        self.undistorted_px = np.empty((0, 2), np.float32)
        s = settings
        self._lk = dict(
            winSize=(s.klt_window_px, s.klt_window_px),
            maxLevel=s.klt_levels,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, s.klt_max_iterations, 0.01),
        )

    def reset(self) -> None:
        """Forget every track (ids keep counting up, so an id is never reused)."""
        self._prev_pyramid = None
        self._prev_gray = None
        self.ids = np.empty(0, np.int64)
        self.raw_px = np.empty((0, 2), np.float32)
        self.undistorted_px = np.empty((0, 2), np.float32)

    def undistort(self, raw_px: np.ndarray) -> np.ndarray:
        """Undistorted pixels of raw ones (the identity when the calibration has no distortion)."""
        return undistort_pixels(self.camera, raw_px)

    def distort(self, undistorted_px: np.ndarray) -> np.ndarray:
        """Raw pixels of undistorted ones."""
        undistorted_px = np.asarray(undistorted_px, np.float64).reshape(-1, 2)
        if not self.camera.is_distorted or undistorted_px.size == 0:
            return undistorted_px.astype(np.float32)
        rays = np.column_stack([undistorted_px, np.ones(len(undistorted_px))]) @ self.K_inv.T
        raw, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.K, self.distortion)
        return raw.reshape(-1, 2).astype(np.float32)

    def _pyramid(self, gray: np.ndarray) -> np.ndarray:
        # OpenCV 5's Python binding takes no prebuilt pyramid (a list is not a Mat): KLT builds its own
        return gray

    def _inside(self, px: np.ndarray) -> np.ndarray:
        b = self.settings.border_px
        w, h = self.camera.width, self.camera.height
        return (px[:, 0] >= b) & (px[:, 0] < w - b) & (px[:, 1] >= b) & (px[:, 1] < h - b)

    def track(self, gray: np.ndarray, R_cur_prev_cam: np.ndarray | None = None) -> TrackedFeatures:
        """Follow the tracks into ``gray``; ``R_cur_prev_cam`` (previous camera in the current one) seeds KLT."""
        pyramid = self._pyramid(gray)
        prev_pyramid, self._prev_pyramid, self._prev_gray = self._prev_pyramid, pyramid, gray
        if prev_pyramid is None or len(self.ids) == 0:
            return self._current(0, 0)
        prev_raw = self.raw_px.reshape(-1, 1, 2)
        flags = 0
        guess = prev_raw.copy()
        if R_cur_prev_cam is not None:
            H = self.K @ np.asarray(R_cur_prev_cam, float) @ self.K_inv  # infinite homography
            rays = np.column_stack([self.undistorted_px, np.ones(len(self.ids))]) @ H.T
            with np.errstate(divide="ignore", invalid="ignore"):
                predicted = rays[:, :2] / rays[:, 2:3]
            ok = np.all(np.isfinite(predicted), axis=1) & (rays[:, 2] > 0)
            predicted_raw = self.distort(np.where(ok[:, None], predicted, self.undistorted_px))
            guess = np.where(ok[:, None], predicted_raw, self.raw_px).reshape(-1, 1, 2).astype(np.float32)
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        cur, status, _ = cv2.calcOpticalFlowPyrLK(prev_pyramid, pyramid, prev_raw, guess.copy(), flags=flags,
                                                  **self._lk)  # fmt: skip
        back, status_back, _ = cv2.calcOpticalFlowPyrLK(pyramid, prev_pyramid, cur, prev_raw.copy(),
                                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **self._lk)  # fmt: skip
        cur = cur.reshape(-1, 2)
        fb = np.linalg.norm(back.reshape(-1, 2) - self.raw_px, axis=1)
        keep = (status.ravel() == 1) & (status_back.ravel() == 1) & (fb < self.settings.forward_backward_px)
        keep &= self._inside(cur)
        tracked = int(keep.sum())
        prev_und = self.undistorted_px[keep]
        cur_raw = cur[keep].astype(np.float32)
        cur_und = self.undistort(cur_raw)
        ids = self.ids[keep]
        inlier = np.ones(len(ids), bool)
        if len(ids) >= 8:
            _, mask = cv2.findFundamentalMat(prev_und, cur_und, cv2.FM_RANSAC, self.settings.ransac_threshold_px, 0.999)
            if mask is not None:
                inlier = mask.ravel().astype(bool)
        self.ids, self.raw_px, self.undistorted_px = ids[inlier], cur_raw[inlier], cur_und[inlier]
        return self._current(tracked, int(inlier.sum()))

    def detect(self, gray: np.ndarray | None = None) -> int:
        """Add corners of ``gray`` (default: the last tracked frame) up to ``max_features``; returns how many."""
        gray = self._prev_gray if gray is None else gray
        if gray is None:
            return 0
        if self._prev_pyramid is None:
            self._prev_pyramid, self._prev_gray = self._pyramid(gray), gray
        s = self.settings
        want = s.max_features - len(self.ids)
        if want <= 0:
            return 0
        mask = np.zeros(gray.shape, np.uint8)
        b = s.border_px
        mask[b:-b, b:-b] = 255
        for x, y in self.raw_px:
            cv2.circle(mask, (int(x), int(y)), s.min_feature_distance_px, 0, -1)
        corners = cv2.goodFeaturesToTrack(gray, want, s.corner_quality, s.min_feature_distance_px, mask=mask,
                                          blockSize=5)  # fmt: skip
        if corners is None:
            return 0
        raw = corners.reshape(-1, 2).astype(np.float32)
        new_ids = np.arange(self._next_id, self._next_id + len(raw), dtype=np.int64)
        self._next_id += len(raw)
        self.ids = np.concatenate([self.ids, new_ids])
        self.raw_px = np.concatenate([self.raw_px, raw])
        self.undistorted_px = np.concatenate([self.undistorted_px, self.undistort(raw)])
        return len(raw)

    def drop(self, ids) -> int:
        """Stop the tracks of ``ids`` (e.g. the smoother's rejected ones); returns how many were dropped."""
        if not ids or len(self.ids) == 0:
            return 0
        keep = ~np.isin(self.ids, np.fromiter(ids, np.int64))
        self.ids, self.raw_px, self.undistorted_px = self.ids[keep], self.raw_px[keep], self.undistorted_px[keep]
        return int((~keep).sum())

    def _current(self, tracked: int, inliers: int) -> TrackedFeatures:
        return TrackedFeatures(self.ids.copy(), self.raw_px.copy(), self.undistorted_px.copy(), tracked, inliers)

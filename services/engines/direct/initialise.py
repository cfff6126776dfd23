"""The first keyframe's depths: a two-view start from corners tracked by KLT, before direct tracking takes over.

Direct alignment against a keyframe of unknown depth is ill-posed (rotation and translation trade off
while every depth is a guess), so a map starts the way most monocular systems do: corners of the first
frame are followed by pyramidal KLT (seeded by the gyroscope's rotation) until their parallax, with the
rotation taken out, is large enough; the essential matrix (RANSAC) then gives the relative pose and the
corners' depths. Their inverse depths seed the keyframe's high-gradient points (the median of the
corners near each), with a moderate variance the epipolar filter then narrows. The scale is arbitrary:
the median inverse depth is set to ``initial_inverse_depth``. Pure numpy/OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_CORNERS = 40


@dataclass(frozen=True)
class TwoViewStart:
    """What a successful start found: the frame's pose from the first one and the corners' inverse depths."""

    T_cur_first: np.ndarray  # 4x4, translation scaled so the median inverse depth is the settings' initial one
    corners_px: np.ndarray  # (M, 2) full-resolution pixels in the first frame
    inverse_depths: np.ndarray  # (M,)
    inliers: int
    parallax_px: float


class TwoViewBootstrap:
    """Follows the first frame's corners through later frames until a two-view start succeeds (``add``)."""

    def __init__(self, first_gray: np.ndarray, K: np.ndarray, settings):
        self.K = K
        self.settings = settings
        self.first = first_gray
        corners = cv2.goodFeaturesToTrack(first_gray, maxCorners=300, qualityLevel=0.01, minDistance=12, blockSize=7)
        self.first_px = np.empty((0, 2), np.float32) if corners is None else corners.reshape(-1, 2)
        self.prev_gray = first_gray
        self.prev_px = self.first_px.copy()
        self.R_cur_first = np.eye(3)
        self.frames = 0

    @property
    def usable(self) -> bool:
        return len(self.first_px) >= MIN_CORNERS

    def add(self, gray: np.ndarray, R_cur_prev: np.ndarray | None) -> TwoViewStart | None:
        """Track the corners into ``gray``; a start once the derotated parallax suffices, else None."""
        self.frames += 1
        if R_cur_prev is not None:
            self.R_cur_first = R_cur_prev @ self.R_cur_first
        if len(self.prev_px) < MIN_CORNERS:
            return None
        # predict with the gyroscope's rotation (a pure rotation moves pixels by K R K^-1)
        H = self.K @ (R_cur_prev if R_cur_prev is not None else np.eye(3)) @ np.linalg.inv(self.K)
        guess = cv2.perspectiveTransform(self.prev_px.reshape(-1, 1, 2).astype(np.float32), H)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            self.prev_gray, gray, self.prev_px.reshape(-1, 1, 2).astype(np.float32), guess.copy(),
            winSize=(21, 21), maxLevel=3, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )  # fmt: skip
        ok = status.reshape(-1).astype(bool)
        h, w = gray.shape
        nxt = nxt.reshape(-1, 2)
        ok &= (nxt[:, 0] >= 0) & (nxt[:, 0] < w) & (nxt[:, 1] >= 0) & (nxt[:, 1] < h)
        self.first_px, self.prev_px = self.first_px[ok], nxt[ok]
        self.prev_gray = gray
        if len(self.prev_px) < MIN_CORNERS:
            return None
        # parallax with the rotation taken out
        H_first = self.K @ self.R_cur_first @ np.linalg.inv(self.K)
        derotated = cv2.perspectiveTransform(self.first_px.reshape(-1, 1, 2).astype(np.float32), H_first).reshape(-1, 2)
        parallax = float(np.median(np.linalg.norm(self.prev_px - derotated, axis=1)))
        if parallax < self.settings.init_parallax_px:
            return None
        return self._two_view(parallax)

    def _two_view(self, parallax: float) -> TwoViewStart | None:
        p0, p1 = self.first_px.astype(np.float64), self.prev_px.astype(np.float64)
        E, mask = cv2.findEssentialMat(p0, p1, self.K, cv2.RANSAC, 0.999, 1.0)
        if E is None or E.shape != (3, 3):
            return None
        inliers, R, t, mask = cv2.recoverPose(E, p0, p1, self.K, mask=mask)
        keep = mask.reshape(-1).astype(bool)
        if inliers < MIN_CORNERS:
            return None
        P0 = self.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        P1 = self.K @ np.hstack([R, t.reshape(3, 1)])
        X = cv2.triangulatePoints(P0, P1, p0[keep].T, p1[keep].T)
        X = (X[:3] / X[3]).T
        z0 = X[:, 2]
        z1 = (X @ R.T + t.reshape(1, 3))[:, 2]
        front = (z0 > 0) & (z1 > 0)
        if np.count_nonzero(front) < MIN_CORNERS:
            return None
        rho = 1.0 / z0[front]
        factor = self.settings.initial_inverse_depth / float(np.median(rho))
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t.reshape(3) / factor  # depths scale by 1/factor: so does the translation
        return TwoViewStart(T, p0[keep][front], rho * factor, int(np.count_nonzero(front)), parallax)

"""Place recognition's second step: is a retrieved keyframe really the same place? Descriptors, then geometry.

Pure (numpy, OpenCV's matcher, a PnP solver): no bus, no threads. The query keyframe's keypoints (undistorted
pixels of its own pinhole camera, the bus convention) are matched by descriptor to the candidate's keypoints
that carry landmarks (Hamming distance, Lowe's ratio test, mutual best); the 2D-3D pairs go to a PnP solver
with RANSAC, which gives the query camera's pose in the candidate map's local frame. A match is accepted with
at least ``min_inliers`` inliers within ``max_error_px`` spread over at least ``min_quadrants`` image quadrants;
between two gravity-aligned metric maps, the relative transform's roll and pitch must agree within
``max_tilt_deg`` (both frames have z up: only a yaw and a shift can relate them).

PnP solvers share one interface, chosen by name (``SOLVERS``): ``poselib`` (P3P in LO-RANSAC with a
non-linear refinement), ``pycolmap`` (COLMAP's), ``opencv`` (solvePnPRansac with SQPnP, then
Levenberg-Marquardt on the inliers). They were measured on the standard suite's multi-device scenes
(``DEFAULT_SOLVER`` is the pick; the comparison is in the commit history and the tests check all three).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import cv2
import numpy as np

from arcoord.common.errors import ArcoordError
from arcoord.common.geometry import invert_transform, make_transform


class VerifyError(ArcoordError):
    """Inputs verification cannot take (mismatched arrays, an unknown solver)."""


@dataclass(frozen=True)
class VerifySettings:
    ratio: float = 0.8  # Lowe's ratio test on Hamming distances
    max_hamming: int = 64  # of 256 bits
    mutual: bool = False  # keep a pair only when each is the other's nearest (10 % fewer accepted matches, measured)
    min_correspondences: int = 20  # 2D-3D pairs needed to try a PnP at all
    max_error_px: float = 3.0  # RANSAC's inlier threshold (and the acceptance's)
    min_inliers: int = 30
    min_quadrants: int = 3
    max_tilt_deg: float = 2.0  # roll/pitch disagreement allowed between gravity-aligned maps
    max_sigma_m: float = 0.025  # the pose the inliers give must be pinned down this well (1 px noise)
    ransac_iterations: int = 1000
    solver: str = "poselib"


@dataclass(frozen=True, eq=False)
class Camera:
    """A keyframe's ideal pinhole camera (its keypoints are undistorted to it)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0  # 0: unknown (the quadrants then split at the principal point)
    height: int = 0


@dataclass(frozen=True, eq=False)
class View:
    """What matching needs of a keyframe: keypoints, descriptors, landmark ids and the camera."""

    keypoints_px: np.ndarray  # (N, 2) undistorted
    descriptors: np.ndarray  # (N, 32) uint8
    camera: Camera


@dataclass(frozen=True, eq=False)
class Points:
    """The candidate side: landmark positions (its map's local frame) with the descriptor each was seen with."""

    positions_local_m: np.ndarray  # (M, 3)
    descriptors: np.ndarray  # (M, 32) uint8
    landmark_ids: np.ndarray  # (M,) int64 (for telling places apart later)


@dataclass(frozen=True, eq=False)
class PnpResult:
    T_cam_local: np.ndarray  # 4x4: the candidate map's local frame in the query camera
    inliers: np.ndarray  # (K,) bool over the correspondences


@dataclass(frozen=True, eq=False)
class Verification:
    """The outcome of verifying one candidate: accepted or not, and why."""

    accepted: bool
    reason: str  # "ok", or what failed: "few_correspondences", "pnp_failed", "few_inliers", "quadrants",
    # "weak_geometry", "tilt"
    correspondences: int = 0
    inliers: int = 0
    quadrants: int = 0
    T_local_cam: np.ndarray | None = None  # the query camera in the candidate map's local frame
    inlier_landmark_ids: np.ndarray | None = None
    inlier_points_local_m: np.ndarray | None = None
    tilt_deg: float | None = None
    sigma_m: float = np.inf  # the query camera position's 1-sigma uncertainty from the inliers' geometry
    sigma_deg: float = np.inf


class PnpSolver(abc.ABC):
    name: str

    @abc.abstractmethod
    def solve(self, points_px: np.ndarray, points_m: np.ndarray, camera: Camera, settings: VerifySettings
              ) -> PnpResult | None:  # fmt: skip
        """The pose of the 3D points' frame in the camera from 2D-3D pairs, with RANSAC; None when it fails."""


class PoselibSolver(PnpSolver):
    name = "poselib"

    def solve(self, points_px, points_m, camera, settings):
        import poselib

        cam = {"model": "PINHOLE", "width": int(camera.width or 2 * camera.cx),
               "height": int(camera.height or 2 * camera.cy),
               "params": [camera.fx, camera.fy, camera.cx, camera.cy]}  # fmt: skip
        options = {"max_reproj_error": settings.max_error_px, "max_iterations": settings.ransac_iterations}
        pose, info = poselib.estimate_absolute_pose(points_px, points_m, cam, options, {})
        inliers = np.asarray(info.get("inliers", []), bool)
        if inliers.size != len(points_px) or not inliers.any():
            return None
        return PnpResult(make_transform(np.asarray(pose.R), np.asarray(pose.t)), inliers)


class PycolmapSolver(PnpSolver):
    name = "pycolmap"

    def solve(self, points_px, points_m, camera, settings):
        import pycolmap

        cam = pycolmap.Camera(model="PINHOLE", width=int(camera.width or 2 * camera.cx),
                              height=int(camera.height or 2 * camera.cy),
                              params=[camera.fx, camera.fy, camera.cx, camera.cy])  # fmt: skip
        options = pycolmap.AbsolutePoseEstimationOptions()
        options.ransac.max_error = settings.max_error_px
        options.ransac.max_num_trials = settings.ransac_iterations
        out = pycolmap.estimate_and_refine_absolute_pose(points_px, points_m, cam, options)
        if out is None:
            return None
        rigid = out["cam_from_world"]
        return PnpResult(np.vstack([rigid.matrix(), [0.0, 0.0, 0.0, 1.0]]), np.asarray(out["inlier_mask"], bool))


class OpencvSolver(PnpSolver):
    name = "opencv"

    def solve(self, points_px, points_m, camera, settings):
        K = np.array([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy], [0.0, 0.0, 1.0]])
        ok, rvec, tvec, index = cv2.solvePnPRansac(
            points_m.astype(np.float64), points_px.astype(np.float64), K, None,
            iterationsCount=settings.ransac_iterations, reprojectionError=settings.max_error_px, confidence=0.999,
            flags=cv2.SOLVEPNP_SQPNP,
        )  # fmt: skip
        if not ok or index is None or len(index) < 4:
            return None
        inliers = np.zeros(len(points_px), bool)
        inliers[index.ravel()] = True
        rvec, tvec = cv2.solvePnPRefineLM(points_m[inliers].astype(np.float64), points_px[inliers].astype(np.float64),
                                          K, None, rvec, tvec)  # fmt: skip
        R = cv2.Rodrigues(rvec)[0]
        # the refined pose's inliers at the same threshold
        p = points_m @ R.T + tvec.ravel()
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p[:, :2] / p[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
        error = np.linalg.norm(uv - points_px, axis=1)
        inliers = (p[:, 2] > 0) & (error <= settings.max_error_px)
        return PnpResult(make_transform(R, tvec.ravel()), inliers)


SOLVERS: dict[str, type[PnpSolver]] = {"poselib": PoselibSolver, "pycolmap": PycolmapSolver, "opencv": OpencvSolver}
DEFAULT_SOLVER = "poselib"


def solver(name: str) -> PnpSolver:
    try:
        return SOLVERS[name]()
    except KeyError:
        raise VerifyError(f"unknown PnP solver {name!r}; known: {', '.join(SOLVERS)}") from None


def match_descriptors(query: np.ndarray, train: np.ndarray, settings: VerifySettings) -> np.ndarray:
    """(K, 2) index pairs (query row, train row): the ratio test and mutual best matches."""
    if len(query) < 2 or len(train) < 2:
        return np.empty((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    forward = matcher.knnMatch(query, train, k=2)
    backward = {}
    if settings.mutual:
        backward = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(train, query, k=1) if m}
    pairs = [
        (a.queryIdx, a.trainIdx)
        for a, b in (m for m in forward if len(m) == 2)
        if a.distance <= settings.max_hamming and a.distance < settings.ratio * b.distance
        and (not settings.mutual or backward.get(a.trainIdx) == a.queryIdx)
    ]
    return np.array(pairs, np.int64).reshape(-1, 2)


def pose_sigmas(T_cam_local: np.ndarray, points_m: np.ndarray, camera: Camera, pixel_sigma: float = 1.0
                ) -> tuple[float, float]:  # fmt: skip
    """The 1-sigma uncertainty (m, deg) of a camera pose given by ``points_m`` (its inliers, local frame), from the
    Gauss-Newton normal equations of their reprojection at ``pixel_sigma`` px: how well the geometry of the points
    pins the pose down (few, distant or bunched points pin it badly)."""
    p = points_m @ T_cam_local[:3, :3].T + T_cam_local[:3, 3]
    z = p[:, 2]
    front = z > 1e-6
    p, z = p[front], z[front]
    if len(p) < 4:
        return np.inf, np.inf
    x, y = p[:, 0], p[:, 1]
    zeros = np.zeros_like(z)
    # d(uv)/d(p_cam) (2x3 per point) times d(p_cam)/d(rotation, translation) = [-[p]x, I]
    du = np.stack([camera.fx / z, zeros, -camera.fx * x / z**2], axis=1)
    dv = np.stack([zeros, camera.fy / z, -camera.fy * y / z**2], axis=1)
    def rows(d):  # noqa: E306 - one point's row of the Jacobian over (omega, v)
        return np.concatenate([np.cross(p, d), d], axis=1)  # d . (-[p]x w) = (p x d) . w
    J = np.concatenate([rows(du), rows(dv)])
    try:
        cov = pixel_sigma**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.inf, np.inf
    return float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))), float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))


def quadrants(points_px: np.ndarray, camera: Camera) -> int:
    """How many of the image's four quadrants hold at least one of the points."""
    cx = camera.width / 2.0 if camera.width else camera.cx
    cy = camera.height / 2.0 if camera.height else camera.cy
    q = (points_px[:, 0] >= cx).astype(int) * 2 + (points_px[:, 1] >= cy).astype(int)
    return len(set(q.tolist()))


def tilt_deg(T_a_b: np.ndarray) -> float:
    """How far a transform between two frames tilts one's z axis off the other's (roll and pitch, degrees)."""
    return float(np.degrees(np.arccos(np.clip(T_a_b[2, 2], -1.0, 1.0))))


def verify(
    query: View,
    points: Points,
    settings: VerifySettings = VerifySettings(),
    T_query_local_cam: np.ndarray | None = None,
    gravity_aligned: bool = False,
    pnp: PnpSolver | None = None,
) -> Verification:
    """Verify that ``query`` sees ``points`` (see the module docstring).

    ``T_query_local_cam``: the query camera in its own map's local frame; with it and ``gravity_aligned``
    (both maps are), the relative transform's tilt is checked.
    """
    if len(query.keypoints_px) != len(query.descriptors) or len(points.positions_local_m) != len(points.descriptors):
        raise VerifyError("every keypoint needs a descriptor, every landmark a descriptor")
    pairs = match_descriptors(query.descriptors, points.descriptors, settings)
    if len(pairs) < settings.min_correspondences:
        return Verification(False, "few_correspondences", correspondences=len(pairs))
    px = query.keypoints_px[pairs[:, 0]].astype(np.float64)
    pm = points.positions_local_m[pairs[:, 1]].astype(np.float64)
    result = (pnp or solver(settings.solver)).solve(px, pm, query.camera, settings)
    if result is None:
        return Verification(False, "pnp_failed", correspondences=len(pairs))
    inliers = result.inliers
    n = int(inliers.sum())
    spread = quadrants(px[inliers], query.camera) if n else 0
    T_local_cam = invert_transform(result.T_cam_local)
    sigma_m, sigma_deg = pose_sigmas(result.T_cam_local, pm[inliers], query.camera) if n >= 4 else (np.inf, np.inf)
    common = dict(correspondences=len(pairs), inliers=n, quadrants=spread, T_local_cam=T_local_cam,
                  inlier_landmark_ids=points.landmark_ids[pairs[inliers, 1]], inlier_points_local_m=pm[inliers],
                  sigma_m=sigma_m, sigma_deg=sigma_deg)  # fmt: skip
    if n < settings.min_inliers:
        return Verification(False, "few_inliers", **common)
    if spread < settings.min_quadrants:
        return Verification(False, "quadrants", **common)
    if sigma_m > settings.max_sigma_m:
        return Verification(False, "weak_geometry", **common)
    tilt = None
    if T_query_local_cam is not None:
        # the candidate map's frame from the query map's: T_cand_query = T_cand_cam T_query_cam^-1
        tilt = tilt_deg(T_local_cam @ invert_transform(T_query_local_cam))
        if gravity_aligned and tilt > settings.max_tilt_deg:
            return Verification(False, "tilt", tilt_deg=tilt, **common)
    return Verification(True, "ok", tilt_deg=tilt, **common)

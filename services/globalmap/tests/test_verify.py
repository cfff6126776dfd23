"""Verification: descriptors matched, PnP with RANSAC (every solver), the acceptance rules and the tilt check."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.geometry import invert_transform, make_transform, so3_exp
from arcoord.globalmap.testing import CX, CY, FX, FY
from arcoord.globalmap.verify import (
    SOLVERS,
    Camera,
    Points,
    VerifyError,
    VerifySettings,
    View,
    pose_sigmas,
    quadrants,
    solver,
    tilt_deg,
    verify,
)  # fmt: skip

CAMERA = Camera(FX, FY, CX, CY, 640, 480)


def scene(n=200, rng=None, depth=(2.0, 5.0), outliers=0.3, spread=1.0):
    """Landmarks in a candidate map's frame, a query camera seeing them, the 2D keypoints (noise 0.5 px, a share
    of wrong descriptors), and the true T_local_cam."""
    rng = rng or np.random.default_rng(0)
    T_local_cam = make_transform(so3_exp(np.array([0.1, -0.3, 0.2])), [0.5, -0.2, 1.3])
    uv = rng.uniform([CX - 320 * spread, CY - 240 * spread], [CX + 320 * spread - 1, CY + 240 * spread - 1], (n, 2))
    z = rng.uniform(*depth, n)
    p_cam = np.column_stack([(uv - [CX, CY]) / [FX, FY] * z[:, None], z])
    points_local = p_cam @ T_local_cam[:3, :3].T + T_local_cam[:3, 3]
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    query_descriptors = descriptors.copy()
    wrong = rng.random(n) < outliers
    query_descriptors[wrong] = rng.integers(0, 256, (int(wrong.sum()), 32), dtype=np.uint8)
    px = uv + rng.normal(0, 0.5, uv.shape)
    return View(px.astype(np.float32), query_descriptors, CAMERA), Points(points_local, descriptors,
                                                                         np.arange(n, dtype=np.int64)), T_local_cam


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_every_solver_recovers_the_pose(name):
    view, points, T_true = scene()
    result = verify(view, points, VerifySettings(solver=name))
    assert result.accepted and result.reason == "ok", result.reason
    assert result.inliers >= 120 and result.quadrants == 4
    T = result.T_local_cam
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.01
    assert np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ T_true[:3, :3]) - 1) / 2, -1, 1))) < 0.2
    assert 0 < result.sigma_m < 0.01 and set(result.inlier_landmark_ids.tolist()) <= set(range(200))


def test_too_few_inliers_one_quadrant_and_weak_geometry_are_refused():
    view, points, _ = scene(n=28, outliers=0.0)
    assert verify(view, points).reason == "few_inliers"
    # every keypoint in the top-left quadrant
    view, points, _ = scene(n=200, spread=0.5)
    left = View(view.keypoints_px - [160, 120], view.descriptors, CAMERA)
    result = verify(left, points, VerifySettings(min_quadrants=3))
    assert result.reason in ("quadrants", "pnp_failed", "few_inliers")
    # points 40-60 m away: PnP fits, but they pin the position down badly
    view, points, _ = scene(depth=(40.0, 60.0))
    result = verify(view, points)
    assert result.reason == "weak_geometry" and result.sigma_m > 0.025
    view, points, _ = scene(n=10)
    assert verify(view, points).reason == "few_correspondences"
    with pytest.raises(VerifyError):
        verify(View(view.keypoints_px[:3], view.descriptors, CAMERA), points)
    with pytest.raises(VerifyError):
        solver("nope")


def test_gravity_aligned_maps_refuse_a_tilted_relative_pose():
    view, points, T_true = scene()
    # the query's own map: a yaw and a shift away from the candidate's (both gravity-aligned): accepted
    T_cand_query = make_transform(so3_exp(np.array([0.0, 0.0, 0.8])), [1.0, 2.0, 0.0])
    T_query_local_cam = invert_transform(T_cand_query) @ T_true
    result = verify(view, points, T_query_local_cam=T_query_local_cam, gravity_aligned=True)
    assert result.accepted and result.tilt_deg < 0.3
    # the same match against a map tilted by 4 degrees: refused for gravity-aligned maps only
    tilted = make_transform(so3_exp(np.array([np.radians(4.0), 0.0, 0.8])), [1.0, 2.0, 0.0])
    T_query_local_cam = invert_transform(tilted) @ T_true
    result = verify(view, points, T_query_local_cam=T_query_local_cam, gravity_aligned=True)
    assert result.reason == "tilt" and result.tilt_deg == pytest.approx(4.0, abs=0.3)
    assert verify(view, points, T_query_local_cam=T_query_local_cam, gravity_aligned=False).accepted


def test_geometry_helpers():
    assert quadrants(np.array([[10.0, 10.0], [600.0, 10.0], [10.0, 400.0]]), CAMERA) == 3
    assert tilt_deg(make_transform(so3_exp(np.array([0.0, 0.0, 2.0])), [1, 2, 3])) == pytest.approx(0.0, abs=1e-9)
    assert tilt_deg(make_transform(so3_exp(np.array([np.radians(10.0), 0.0, 0.0])), [0, 0, 0])) == pytest.approx(10.0)
    # more and nearer points pin a pose better
    _, points, T = scene(n=200)
    few = pose_sigmas(invert_transform(T), points.positions_local_m[:20], CAMERA)
    many = pose_sigmas(invert_transform(T), points.positions_local_m, CAMERA)
    assert many[0] < few[0] and many[1] < few[1]

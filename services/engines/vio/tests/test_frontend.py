"""The KLT front end on synthetic images: sub-pixel tracks, gyro-seeded fast turns, RANSAC, detection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from arcoord.common.datasets.euroc import CameraCalibration
from arcoord.common.geometry import so3_exp
from arcoord.engines.vio.frontend import KltFrontend
from arcoord.engines.vio.settings import VioSettings

W, H = 640, 480


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    """A large smooth random texture (blobs at several scales) to cut views from."""
    rng = np.random.default_rng(1)
    big = np.zeros((2 * H, 2 * W), np.float32)
    for sigma in (2.0, 5.0, 12.0):
        big += cv2.GaussianBlur(rng.random((2 * H, 2 * W)).astype(np.float32), (0, 0), sigma) * sigma
    big = (big - big.min()) / (big.max() - big.min()) * 255
    return big.astype(np.uint8)


def view(texture: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """The W x H window of ``texture`` at offset (W/2 + dx, H/2 + dy), sub-pixel."""
    M = np.array([[1.0, 0.0, W / 2 + dx], [0.0, 1.0, H / 2 + dy]])
    return cv2.warpAffine(texture, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)


def camera(**kw) -> CameraCalibration:
    return CameraCalibration(W, H, 450.0, 450.0, 319.5, 239.5, rate_hz=30.0, **kw)


def test_tracks_follow_a_known_subpixel_shift_and_keep_their_ids(texture):
    fe = KltFrontend(camera())
    fe.track(view(texture, 0, 0))
    assert fe.detect() > 100
    start = fe.raw_px.copy()
    ids = fe.ids.copy()
    feats = fe.track(view(texture, 3.4, -1.7))  # the content moves by (-3.4, +1.7) px
    kept = np.isin(ids, feats.ids)
    assert kept.mean() > 0.9
    moved = feats.raw_px - start[kept]
    assert np.median(np.abs(moved - [-3.4, 1.7])) < 0.05
    assert np.percentile(np.linalg.norm(moved - [-3.4, 1.7], axis=1), 95) < 0.2


def test_detection_respects_the_budget_and_spacing(texture):
    s = VioSettings(max_features=80, min_feature_distance_px=30)
    fe = KltFrontend(camera(), s)
    fe.track(view(texture, 0, 0))
    assert 40 < fe.detect() <= 80
    d = np.linalg.norm(fe.raw_px[:, None] - fe.raw_px[None], axis=2) + np.eye(len(fe.ids)) * 1e3
    assert d.min() >= 29.0
    assert fe.detect() == 0  # full
    assert fe.drop(set(fe.ids[:10].tolist())) == 10 and len(fe.ids) == len(set(fe.ids.tolist())) > 0
    new = fe.detect()
    assert new > 0 and fe.ids[-new:].min() > fe.ids[:-new].max()  # ids are never reused


def test_a_gyro_seed_keeps_tracks_through_a_fast_turn(texture):
    """A 12 deg turn between frames (~95 px of flow, beyond KLT's basin) is tracked when seeded with the rotation."""
    cam = camera()
    K = cam.K
    R_cur_prev = so3_exp(np.array([0.0, np.radians(12.0), 0.0]))
    first = view(texture, 0, 0)
    second = cv2.warpPerspective(first, K @ R_cur_prev @ np.linalg.inv(K), (W, H))
    results = {}
    for seeded in (False, True):
        fe = KltFrontend(cam)
        fe.track(first)
        fe.detect()
        before = dict(zip(fe.ids.tolist(), fe.undistorted_px))
        feats = fe.track(second, R_cur_prev if seeded else None)
        rays = np.column_stack([np.array([before[i] for i in feats.ids.tolist()]).reshape(-1, 2), np.ones(len(feats))])
        expected = rays @ (K @ R_cur_prev @ np.linalg.inv(K)).T
        expected = expected[:, :2] / expected[:, 2:3]
        error = np.linalg.norm(feats.undistorted_px - expected, axis=1)
        results[seeded] = (len(feats), float(np.median(error)) if len(feats) else np.inf)
    count, error = results[True]
    assert count > 60 and error < 0.3
    assert results[False][0] < 0.5 * count or results[False][1] > 2.0  # unseeded KLT loses or mis-tracks most


def test_ransac_removes_an_independently_moving_patch(texture):
    """The scene shifts along x; a patch of four blocks moving four ways (no one epipolar geometry) is rejected.

    (One block moving another way would not do: two planar motions always fit some fundamental matrix.)
    """
    fe = KltFrontend(camera(), VioSettings(max_features=200, min_feature_distance_px=15))
    first = view(texture, 0, 0)
    fe.track(first)
    fe.detect()
    ids0 = dict(zip(fe.ids.tolist(), fe.raw_px))
    second = view(texture, 4.0, 0.0)
    x0, y0, size = 240, 160, 160
    half = size // 2
    for (bx, by), (dx, dy) in zip(((0, 0), (1, 0), (0, 1), (1, 1)), ((-8, -8), (8, -8), (-8, 8), (8, 8))):
        xs, ys = x0 + bx * half, y0 + by * half
        second[ys : ys + half, xs : xs + half] = view(texture, dx, dy)[ys : ys + half, xs : xs + half]
    feats = fe.track(second)
    in_patch = [i for i, p in ids0.items() if x0 + 12 < p[0] < x0 + size - 12 and y0 + 12 < p[1] < y0 + size - 12
                and abs(p[0] - x0 - half) > 12 and abs(p[1] - y0 - half) > 12]
    assert len(in_patch) >= 8
    assert feats.tracked - feats.inliers >= 0.4 * len(in_patch)  # RANSAC, not only KLT, removed them
    assert np.isin(in_patch, feats.ids).mean() < 0.5  # without RANSAC all would stay (KLT tracks them well)
    assert feats.inliers > 100


def test_undistortion_round_trips_pixels():
    fe = KltFrontend(camera(distortion_coefficients=(-0.28, 0.07, 2e-4, 2e-5)))
    raw = np.array([[30.0, 40.0], [320.0, 240.0], [600.0, 450.0]], np.float32)
    und = fe.undistort(raw)
    assert np.linalg.norm(und[0] - raw[0]) > 5.0  # a corner moves a lot under k1 = -0.28
    assert np.allclose(fe.distort(und), raw, atol=0.05)


def test_orientations_are_orbs_and_make_descriptors_rotation_invariant(texture):
    """Our intensity-centroid angles equal cv2.ORB's own, and with them a corner's descriptor survives a 50 deg turn."""
    from arcoord.engines.vio.frontend import intensity_centroid_angles_deg

    orb = cv2.ORB_create(nlevels=1, edgeThreshold=15, patchSize=31)
    image = view(texture, 0, 0)
    detected = orb.detect(image, None)
    px = np.array([k.pt for k in detected])
    ours = intensity_centroid_angles_deg(image, px)
    assert np.allclose((ours - [k.angle for k in detected] + 180) % 360 - 180, 0, atol=0.05)

    centre = (W / 2, H / 2)
    M = cv2.getRotationMatrix2D(centre, 50.0, 1.0)
    turned = cv2.warpAffine(image, M, (W, H), flags=cv2.INTER_LINEAR)
    near = np.linalg.norm(px - centre, axis=1) < 120  # stay inside the turned view
    px, moved = px[near], (np.column_stack([px[near], np.ones(near.sum())]) @ M.T)

    def describe(img, points, angles):
        kps = [cv2.KeyPoint(float(x), float(y), 31.0, float(a), 0.0, 0, i) for i, ((x, y), a) in
               enumerate(zip(points, angles))]  # fmt: skip
        kps, d = orb.compute(img, kps)
        return {k.class_id: row for k, row in zip(kps, d)}

    def median_distance(angles_a, angles_b):
        a, b = describe(image, px, angles_a), describe(turned, moved, angles_b)
        common = sorted(set(a) & set(b))
        assert len(common) > 20
        return np.median([cv2.norm(a[i], b[i], cv2.NORM_HAMMING) for i in common])

    oriented = median_distance(intensity_centroid_angles_deg(image, px), intensity_centroid_angles_deg(turned, moved))
    unoriented = median_distance(-np.ones(len(px)), -np.ones(len(px)))
    assert oriented < 40 < unoriented  # of 256 bits (measured 17 and 103); unrelated ones differ in ~128

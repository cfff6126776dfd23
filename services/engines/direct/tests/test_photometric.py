"""Direct alignment and the depth filter on a rendered walk, against its exact camera poses."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import invert_transform, so3_log
from arcoord.engines.direct.depth import first_keyframe, refresh_tracking, update_depths
from arcoord.engines.direct.photometric import align, pyramid, select_points, steering_variance
from arcoord.engines.direct.settings import DirectSettings

S = DirectSettings()


def _levels(walk, i):
    return pyramid(walk.image(i), S.coarsest_level + 1)


def filtered_keyframe(walk, camera_poses, frames: int = 10):
    """Frame 0 as a keyframe whose flat first guess was filtered by epipolar search over frames 1..``frames``
    at their true poses."""
    K = walk.camera.K
    kf = first_keyframe(0, 0, _levels(walk, 0), K, S, 0)
    for i in range(1, frames + 1):
        levels = _levels(walk, i)
        T_cur_kf = invert_transform(camera_poses[i]) @ camera_poses[0]
        refresh_tracking(kf, S)
        brightness = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, K, T_cur_kf, (0.0, 0.0), T_cur_kf[:3, :3],
                           S).affine  # fmt: skip
        update_depths(kf, levels, T_cur_kf, brightness, K, S)
    return kf


def test_points_are_strong_gradients_one_per_cell(walk):
    image = _levels(walk, 0)[S.depth_level]
    u, v, strength = select_points(image, S.grid_px, S.min_gradient, S.max_points)
    assert 300 < len(u) <= S.max_points
    assert np.all(strength > S.min_gradient) and np.all(np.diff(strength) <= 0)
    cells = set(zip((u // S.grid_px).astype(int).tolist(), (v // S.grid_px).astype(int).tolist()))
    assert len(cells) == len(u)


def test_a_frame_aligned_to_itself_returns_to_the_identity(walk):
    levels = _levels(walk, 0)
    kf = first_keyframe(0, 0, levels, walk.camera.K, S, 0)
    start = np.eye(4)
    start[:3, 3] = [0.02, -0.01, 0.01]
    result = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, walk.camera.K, start, (0.0, 0.0), np.eye(3), S)
    assert np.linalg.norm(result.T_cur_kf[:3, 3]) < 1e-3
    assert result.inliers > 0.95 * result.visible and abs(result.affine[0]) < 0.01


def test_depths_filtered_over_true_poses_let_a_later_frame_be_found(walk, camera_poses):
    """Ten frames of epipolar search (true poses) make the flat first guess a depth map that tracks frame 14."""
    K = walk.camera.K
    kf = filtered_keyframe(walk, camera_poses)
    alive = kf.alive
    assert alive.mean() > 0.6
    converged = np.sqrt(kf.sigma2[alive]) < 0.15 * kf.rho[alive]
    assert converged.mean() > 0.2  # from 60 % sigma to under 15 % (measured: 29 % of the points in ten frames)
    refresh_tracking(kf, S)
    true = invert_transform(camera_poses[14]) @ camera_poses[0]
    start = np.eye(4)
    start[:3, :3] = true[:3, :3]  # the gyroscope's rotation; the translation is left to be found
    result = align(_levels(walk, 14), kf.tracking, kf.x_n, kf.rho, kf.sigma2, K, start, (0.0, 0.0), true[:3, :3], S)
    assert np.linalg.norm(true[:3, 3]) > 0.01  # the frame did move (1.5 cm)
    assert np.linalg.norm(result.T_cur_kf[:3, 3] - true[:3, 3]) < 0.25 * np.linalg.norm(true[:3, 3])
    assert np.degrees(np.linalg.norm(so3_log(result.T_cur_kf[:3, :3] @ true[:3, :3].T))) < 0.3


def test_unsure_points_are_kept_from_steering_only_while_enough_sure_ones_remain():
    rho = np.array([1.0, 1.0, 2.0, 2.0])
    sigma2 = np.array([0.01, 0.25, 0.04, 1.0])  # sigma / rho: 0.1, 0.5, 0.1, 0.5
    s2 = steering_variance(rho, sigma2, 0.15, 2)
    assert np.array_equal(s2[[0, 2]], sigma2[[0, 2]]) and np.all(s2[[1, 3]] > 1e5)
    assert np.array_equal(steering_variance(rho, sigma2, 0.15, 3), sigma2)  # too few sure points: all steer
    assert np.array_equal(steering_variance(rho, sigma2, 0.0, 2), sigma2)  # off


def test_a_pose_steered_by_sure_depths_has_the_right_length(walk, camera_poses):
    """Errors in the variables: fitted to unsure inverse depths a translation comes out of the wrong length
    (here, ten frames of filtering over true poses, frames 11-20: 1.8 % long on average), with only the
    sure points steering it right on average (0.1 %)."""
    K = walk.camera.K
    kf = filtered_keyframe(walk, camera_poses)
    refresh_tracking(kf, S)
    ratios = {"all": [], "sure": []}
    loose = S.with_options(gyro_prior_sigma_deg=0.05)  # a looser rotation prior: the length is the image's
    for i in range(11, 21):
        true = invert_transform(camera_poses[i]) @ camera_poses[0]
        start = np.eye(4)
        start[:3, :3] = true[:3, :3]
        t = true[:3, 3]
        for name, s2 in (("all", kf.sigma2), ("sure", steering_variance(kf.rho, kf.sigma2, 0.15, 100))):
            found = align(_levels(walk, i), kf.tracking, kf.x_n, kf.rho, s2, K, start, (0.0, 0.0), true[:3, :3], loose)
            ratios[name].append(float(found.T_cur_kf[:3, 3] @ t / (t @ t)))
    assert abs(np.mean(ratios["sure"]) - 1) < abs(np.mean(ratios["all"]) - 1)


def test_a_translation_prior_holds_the_pose_where_the_depths_are_guesses(walk, camera_poses):
    """On the first keyframe's flat guess of depth (nothing filtered yet, as after a fast turn) frame 14's
    translation comes out wrong; the IMU's translation as a prior pulls it toward the truth as far as its
    sigma weighs against the photometric evidence, and not at all when off."""
    K = walk.camera.K
    kf = first_keyframe(0, 0, _levels(walk, 0), K, S, 0)
    refresh_tracking(kf, S)
    true = invert_transform(camera_poses[14]) @ camera_poses[0]
    start = np.eye(4)
    start[:3, :3] = true[:3, :3]
    levels = _levels(walk, 14)

    def error_m(settings, prior):
        found = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, K, start, (0.0, 0.0), true[:3, :3], settings,
                      prior)  # fmt: skip
        return float(np.linalg.norm(found.T_cur_kf[:3, 3] - true[:3, 3]))

    free = error_m(S, None)
    loose = error_m(S.with_options(imu_translation_sigma_m=0.01), true[:3, 3])
    tight = error_m(S.with_options(imu_translation_sigma_m=0.0005), true[:3, 3])
    off = error_m(S.with_options(imu_translation_sigma_m=0.0), true[:3, 3])
    assert off == free
    # measured: free 3.4 mm of 15 mm, the default 1 cm prior 3.4 (900 points outweigh it), 0.5 mm 1.8
    assert tight < 0.6 * free and tight < loose <= free


def test_tracking_is_judged_on_the_points_of_known_depth_or_on_all_where_those_agree_better(walk):
    """A frame at the keyframe's own pose, where some points' intensities are made wrong: judged on the 60 known
    points when the wrong ones are among the rest, on all of them when the known ones are the wrong ones (a young
    keyframe's few known points were room2's losses)."""
    levels = _levels(walk, 0)
    finest = S.finest_level

    def judged(corrupt_known: bool):
        kf = first_keyframe(0, 0, levels, walk.camera.K, S, 0)
        pts = kf.tracking[finest]
        known = np.arange(0, 120, 2)  # 60 of the finest level's points get a sure depth
        kf.sigma2[pts.index[known]] = (0.01 * kf.rho[pts.index[known]]) ** 2
        fresh = np.setdiff1d(np.arange(pts.index.size), known)
        wrong = known if corrupt_known else fresh[: int(0.6 * fresh.size)]
        pts.intensity[wrong] += 60.0  # far beyond the Huber threshold: these points disagree
        result = align(levels, kf.tracking, kf.x_n, kf.rho, kf.sigma2, walk.camera.K, np.eye(4), (0.0, 0.0),
                       np.eye(3), S)  # fmt: skip
        return result, pts.index.size

    result, n = judged(corrupt_known=False)
    assert result.points == 60 and result.inliers >= 0.95 * result.visible
    result, n = judged(corrupt_known=True)
    assert result.points == n and result.inliers > 0.85 * result.visible

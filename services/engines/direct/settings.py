"""Tunables of the direct engine, with the defaults measured on the rendered suite (640x480, 30 FPS).

Pyramid level 0 is the full (undistorted) image, level l is 2^l times smaller. Intensities are grey
levels of the 8-bit frame; inverse depths are 1/m of the engine's own (up-to-scale) map frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from arcoord.engines.base import with_options


@dataclass(frozen=True)
class DirectSettings:
    """Every knob of tracking, depth filtering, keyframes and scale (``DirectEngine(**options)`` overrides them)."""

    # points: high-gradient pixels of the keyframe, one per grid cell at most, on the depth level
    depth_level: int = 1  # points live (and depth is filtered) on this level: 320x240 for VGA
    grid_px: int = 6  # cell size on the depth level
    min_gradient: float = 7.0  # grey levels per pixel (Scharr / 32) a point needs at least
    max_points: int = 900  # (1500 was slower and no better: walk 16.6 against 12.0 cm, table1 29 against 20)
    # tracking: coarse to fine Gauss-Newton / Levenberg-Marquardt on SE3 + affine brightness
    coarsest_level: int = 3
    finest_level: int = 1
    points_per_level: tuple[int, ...] = (900, 900, 450, 200)  # at most, per level (by index)
    iterations: tuple[int, ...] = (4, 6, 8, 10)  # at most, per level
    converged_step: float = 2e-5  # a step smaller than this (map units, radians) ends a level
    steer_sigma_ratio: float = 0.15  # points with sigma / inverse depth above this do not steer the pose ...
    min_steering_points: int = 100  # ... if at least this many others do (see photometric.steering_variance)
    huber_grey: float = 9.0  # Huber threshold of the photometric residual
    sigma_grey: float = 4.0  # image noise, for the depth-weighted residual variance
    gyro_prior_sigma_deg: float = 0.01  # the gyroscope's rotation since the last frame, as a prior (vision alone
    # mistakes rotation for translation: 3-18 deg error per 2 s on the arc at 0.5 deg, 0.1-1.5 at 0.05); with the
    # bias tracked (gyro_bias_track_gain), offline through H.264 (3.3/3.5/3.7 Mbit/s), SE3 ATE sum of the 9 suite
    # sequences, cm: 0.05 63.0/64.6/61.0, 0.01 42.6/37.1/45.1, 0.005 50.4/36.8/46.9
    imu_translation_sigma_m: float = 0.01  # the IMU's translation since the last frame as a prior (0: off), once a
    # sure scale window gave the velocity (room2's young map lost 3/4 of its scale on a turn without it); offline
    # through H.264 3.5 Mbit/s, SE3 ATE sum of the 9, cm: off 37.1, 0.01 32.8 (without the sure-window gate 36.3,
    # walk 7.3 -> 14.2), 0.02 ungated 46.8; with the keyframes left in place, at 3.3/3.5/3.7 Mbit/s: 0.01 29.2/26.0/
    # 23.8, 0.005 32.9/21.2/23.9 (what direct adds to the relative oracle 5.2/6.9/3.3 % against 4.6/6.6/3.9), 0.003
    # at 3.5 23.1; the carried velocity corrected by 5-20 % of each frame's miss: no gain (3.5: 24.3-29.0)
    max_log_gain: float = 1.0  # |a| at most (exposure within e^-1..e^1 of the keyframe's) ...
    max_offset_grey: float = 40.0  # ... and |b|
    min_inlier_ratio: float = 0.45  # of the visible points with |r| < huber: below -> tracking failed
    min_visible_ratio: float = 0.25  # of the keyframe's points visible in the frame
    judge_sigma_ratio: float = 0.15  # tracking is judged on the points with sigma / inverse depth below
    # ... or on all of them where those agree better (room2's fast turns: a keyframe 2 frames old had 61 known
    # points, 27 agreeing, and 900 in all, 476 agreeing; judged on the known ones it was lost 4 times in 12 s)
    # start: KLT corners until this median parallax (full-resolution px, rotation taken out), then two views
    init_parallax_px: float = 12.0
    init_max_frames: int = 60  # a start not found by then begins again from the current frame
    seed_sigma_ratio: float = 0.3  # sigma / inverse depth of the points seeded by the two-view start
    # depth filter: inverse depth per point, Gaussian, fused over frames by epipolar line search
    initial_inverse_depth: float = 0.5  # 1/m, the first keyframe's flat guess (a room: 2 m)
    initial_sigma_ratio: float = 0.6  # sigma of a new point's inverse depth / its inverse depth
    depth_update_every: int = 3  # frames between epipolar searches; tried, not kept: skipping them below a translation
    # parallax (|t| x mean inverse depth) of 0.01, offline through H.264 at 3.3/3.5/3.7 Mbit/s: SE3 ATE sum of the 9
    # (largest) 26.9 (5.5)/21.2 (4.4)/28.5 (7.7) cm against 29.2 (7.6)/26.0 (6.3)/23.8 (6.5), what direct adds to the
    # relative oracle 5.5/6.0/4.8 % against 4.6/6.6/3.9: within the bitrate's noise (0.005 and 0.02 at 3.5: 25.8 and
    # 28.3 cm)
    max_search_samples: int = 24  # epipolar search positions at most (>= 1 px apart)
    min_search_px: float = 1.0  # shorter search segments (too little baseline) are skipped
    min_epipolar_gradient: float = 5.0  # gradient along the epipolar line a search needs (grey/px)
    match_ssd_grey: float = 12.0  # RMS grey-level difference of an accepted match, at most
    pixel_sigma: float = 0.5  # geometric uncertainty of a match along the line (px)
    outlier_sigmas: float = 2.5  # an observation further from the estimate is an outlier
    max_outliers: int = 3  # a point with more outlier observations than inliers + this is dropped
    converged_sigma_ratio: float = 0.02  # sigma / inverse depth below which a point needs no more search
    # keyframes
    keyframe_flow_ratio: float = 0.10  # |t| * mean inverse depth (translation parallax) above -> keyframe
    keyframe_visible_ratio: float = 0.70  # fewer keyframe points visible -> keyframe
    keyframe_inlier_ratio: float = 0.7  # fewer of the judged points agreeing -> keyframe (before tracking fails)
    keyframe_min_frames: int = 3
    max_keyframes: int = 80  # kept for reuse (about 0.4 MB each)
    reuse_parallax: float = 0.3  # an older keyframe this close (distance x its inverse depth) ...
    reuse_angle_deg: float = 35.0  # ... and viewing within this angle is tried before making a new one
    reuse_tries: int = 4  # older keyframes tried, nearest first (0: off); offline on the suite, SE3 ATE cm without
    # -> with: arc 0.9 -> 0.5, house 5.0 -> 6.5, walk 12.0 -> 8.8, room1 11.3 -> 15.3, table1 20.2 -> 15.8,
    # room2 27.2 -> 19.8, v101 12.2 -> 11.1, multi2 14.0 -> 13.6, multi3 15.5 -> 17.5 (sum 118 -> 109)
    reuse_visible_ratio: float = 0.7  # it is taken if this share of its points is seen ...
    reuse_inlier_ratio: float = 0.75  # ... and this share of those agree
    reuse_max_drift_ratio: float = 0.03  # ... and it moves the frame by at most this share of the path since it ...
    reuse_max_rotation_deg: float = 2.0  # ... and turns it by at most this
    snap_rate_m_s: float = 0.1  # the output takes a reused keyframe's drift correction at most this fast; offline
    # through H.264 at 3.5 Mbit/s, SE3 ATE sum of the 9 (largest) and what direct adds to the relative oracle: 0 (never)
    # 72.4 cm (25.2)/7.0 %, 0.03 30.6 (11.4)/6.4 %, 0.1 26.0 (6.3)/6.6 %, 0.3 27.9 (6.4)/7.0 %: the windows a
    # correction crosses (336 of 810) are lost to the drift it corrects, not to how fast it is taken
    propagation_sigma_ratio: float = 0.05  # inverse-depth sigma added (per inverse depth) when carried over
    # scale from the IMU: windowed visual-inertial alignment
    scale_sample_every: int = 3  # frames between alignment samples
    scale_align_every: int = 5  # samples between alignments; 3 (every 0.3 s), offline through H.264 at 3.3/3.5/3.7
    # Mbit/s, paired with one stack run's vio and ORB-SLAM3: SE3 ATE sum of the 9 (largest) 29.4 (5.6)/27.3 (6.5)/
    # 26.4 (9.6, walk) cm against 29.2 (7.6)/26.0 (6.3)/23.8 (6.5); what direct adds to the relative oracle 4.8/7.2/
    # 4.1 % against 4.6/6.6/3.9, to the absolute 4.7/5.1/5.1 against 3.4/7.3/3.4
    scale_window_s: float = 4.0
    scale_min_window_s: float = 1.5  # the first alignment needs this much motion history
    scale_max_sigma_ratio: float = 0.08  # a later estimate less sure (sigma / scale) corrects less (by the square)
    scale_gravity_tolerance: float = 0.3  # m/s^2: |g| of the unconstrained first alignment must be this close
    scale_agreeing_windows: int = 2  # ... and this many successive first alignments must agree ...
    scale_agreement: float = 0.05  # ... within this relative spread
    scale_smoothing: float = 1.0  # each sure estimate corrects the map scale this far (less: lags the drift)
    output_rescale: float = 1.0  # share of each correction the output's path since the last one takes; offline
    # through H.264 at 3.5 Mbit/s, SE3 ATE cm without -> with: room2 24.0 -> 18.0, walk 19.0 -> 18.2, arc 3.6 -> 3.3,
    # multi3 7.2 -> 6.8, the others within 0.3 (sum of 9: 88.5 -> 80.8); on the raw frames 80.3 -> 80.0 (2.0: 84.3)
    rescale_old_keyframes: bool = False  # a scale correction moves (and rescales) the keyframes made before the
    # last one too, about the map's origin (True), or only the path since it (False, see DirectEngine._correct_scale);
    # offline through H.264 at 3.3/3.5/3.7 Mbit/s, SE3 ATE sum of the 9 suite sequences (largest), cm: True
    # 39.0 (8.5)/42.8 (8.8)/48.2 (10.4), False 29.2 (7.6)/26.0 (6.3)/23.8 (6.5); table1 8.5 -> 1.8 at 3.5
    # the output is flagged metric once the scale windows after the scale was found agree with the map's scale
    # (within metric_settled_tolerance) and fit well (the alignment's whitened residual at most metric_max_fit:
    # vision's path and the IMU's agree) for metric_settled_s (0: the first such window); it is unflagged (a new
    # epoch) when a window fits worse than metric_drop_fit (0: never). Offline through H.264 at 3.5 Mbit/s, SE3 ATE
    # of the 9, cm (sum / room2), and what direct adds to the relative oracle: 6 windows in a row without the fit
    # (the earlier rule) 51.6 / 15.8, 6.2 %; fit 0.3 over 2.5 s 45.5 / 9.7, 6.1 %; over 0.5 s 49.0 / 10.1, 9.0 %;
    # with the first scale from 1.5 s and 2 windows (above) 62.6 / 22.9, 9.8 % (room2 flagged at 3.0 s, before
    # 12 s of fast turns in which its fit rose to 0.4-1.2 while the others' stayed under 0.3), with the drop at
    # 0.5 47.0 / 7.3, 9.8 % (but table1 8.6 and multi2 8.4: flagged at 3-4 s, their scale 5 % short), over 1.5 s
    # 42.8 / 7.4, 8.6 % (at most 8.8, walk). With rescale_old_keyframes False, the relative oracle paired with the
    # other engines of one run through the stack (ATE sum, largest, cm; gain relative / absolute): over 1.5 s 26.0,
    # 6.3; 6.6 / 7.3 %; over 0.5 s 29.2, 8.4 (multi2); 7.7 / 9.0 %; the first window 29.9, 8.9; 8.7 / 9.5 %
    metric_settled_tolerance: float = 0.05
    metric_max_fit: float = 0.3
    metric_max_sigma_ratio: float = 1.0  # ... and the window's scale is this sure (sigma / scale at most; 1: any)
    # Flagged at the first agreeing window (tolerance 0.03, settled 0 s, the first alignment from 1.0 s, alignments
    # every 3 samples, snap 0.3 m/s), offline as above: relative 6.3/12.9/6.5 %, absolute 5.4/8.8/4.9 %, but the largest
    # ATE 6.4/8.0/11.9 cm (walk at 3.7: flagged at 2 s on a scale that put its first 8 s 20 cm off); the same with
    # sigma at most 0.12: ATE 5.7/6.2/3.8 but relative 2.9/7.6/4.6 % (walk metric at 23 s, multi2 at 15 s: their
    # windows stay 14 % unsure); 0.6 s settled instead: 5.6/11.7/5.8 %, walk 11.7 cm at 3.7. So the gain of an
    # early flag comes from windows whose scale is unsure and right by chance: none of these is the default
    metric_settled_s: float = 1.5
    metric_drop_fit: float = 0.5
    # ... but a window that agrees and is sure (sigma / scale at most metric_sure_sigma_ratio, fit at most
    # metric_sure_fit; 0: none is) flags it at once, and so does the first scale when metric_sure_at_found and it is
    # that sure. Offline through H.264 at 3.3/3.5/3.7 Mbit/s, paired with one stack run's vio and ORB-SLAM3, what
    # direct adds to the relative / absolute oracle, %, and SE3 ATE sum of the 9 (largest), cm: without (above)
    # 4.6/6.6/3.9, 3.4/7.3/3.4, 29.2 (7.6)/26.0 (6.3)/23.8 (6.5); sigma 6 % 5.3/8.1/4.4, 3.5/9.5/3.6, 29.6 (7.6)/
    # 26.2 (6.2)/24.6 (6.5) (8 %: the same); and at the scale found (these) 5.3/9.1/4.5, 3.5/10.4/3.5, 29.6 (7.6)/
    # 26.1 (6.1)/24.7 (6.5): table1 metric at 2.1 s at 3.5, at 4.5 s at 3.3 and 3.7, where its first windows fit at
    # 0.34-0.52 (the map's first 0.5 s of path fits the IMU at 1.0-1.4 against 0.1-0.4 after; it leaves the window).
    # A robust scale and fit (Huber 0.15 on the sample pairs) for all of it (sure at 8 %, fit 0.25): 6.1/7.9/7.4,
    # 6.6/7.1/8.5, but the largest ATE 18.0/23.9/10.6 (room2, room2, room1: the disagreement of room2's fast turns
    # was hidden, the drop did not fire); for the settling only (the drop on the plain fit), at 3.5 against these
    # paired alike: 9.9 against 12.3, 10.9 against 13.8, 24.0 (5.4) against 26.1 (6.1): not kept
    metric_sure_sigma_ratio: float = 0.06
    metric_sure_fit: float = 0.2
    metric_sure_at_found: bool = True
    gyro_bias_track_gain: float = 0.02  # per frame: share of the rotation prior's innovation taken off the bias
    # (0.01: 59.1, 0.05: 61.2; the scale window's bias correction below kept: without it 47.4)
    gyro_bias_gain: float = 0.3  # each alignment's gyroscope bias correction is applied this far
    min_acceleration_m_s2: float = 0.25  # RMS acceleration (gravity removed) the window must show
    # failure and recovery
    max_lost_frames: int = 10  # consecutive failed frames before the map is dropped (new epoch)

    def with_options(self, **options) -> DirectSettings:
        """A copy with ``options`` replaced; ``ValueError`` for an unknown one."""
        return with_options(self, "direct", **options)

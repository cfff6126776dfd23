"""Tunables of the vio engine, with the defaults measured on the rendered suite (640x480, 30 FPS).

Times are seconds of the camera clock, pixel quantities are undistorted pixels of the calibrated camera.
"""

from __future__ import annotations

from dataclasses import dataclass

from arcoord.engines.base import with_options


@dataclass(frozen=True)
class VioSettings:
    """Every knob of the front end, the initialisation and the smoother (``VioEngine(**options)`` overrides them)."""

    # front end: KLT on a pyramid, new Shi-Tomasi corners on keyframes, fundamental-matrix RANSAC per frame
    max_features: int = 160
    min_feature_distance_px: int = 22
    corner_quality: float = 0.005
    klt_window_px: int = 21
    klt_levels: int = 3
    klt_max_iterations: int = 20
    forward_backward_px: float = 1.0  # a track whose backward flow misses its start by more is dropped
    ransac_threshold_px: float = 1.0
    border_px: int = 8

    # keyframes: at most this many frames apart, sooner when the tracks thin out
    keyframe_interval_frames: int = 4
    keyframe_min_frames: int = 2
    keyframe_track_ratio: float = 0.65  # tracks kept since the last keyframe below this share -> keyframe
    # the global map's keyframes: besides the tracks, this many multi-scale ORB keypoints of the image (0: none),
    # kept this far from any track
    keyframe_orb_features: int = 1000
    keyframe_orb_min_gap_px: float = 3.0
    # a keyframe is published for the global map only this far (or this long) from the last one published
    keyframe_publish_spacing_m: float = 0.1
    keyframe_publish_spacing_deg: float = 8.0
    keyframe_publish_interval_s: float = 2.0

    # initialisation
    init_window_s: float = 0.9  # keyframes spanning at least this long before a moving start is tried
    init_max_window_s: float = 2.0  # the oldest keyframes are dropped beyond this
    init_min_keyframes: int = 6
    init_gravity_tolerance: float = 0.08  # |g| of the linear solution within this share of 9.81
    init_max_residual_px: float = 2.0  # after the batch refinement, mean reprojection residual
    init_min_path_m: float = 0.01  # moving start: the window's path length at least this
    still_window_s: float = 0.6  # stillness needs this much IMU
    still_gyro_rad_s: float = 0.02  # max std of 0.1 s gyro means, each axis, when still
    still_accel_m_s2: float = 0.12  # max std of 0.1 s accelerometer means, each axis, when still
    still_flow_px: float = 1.0  # max median track displacement over the window when still

    # smoother
    smoother_lag_s: float = 2.0
    pixel_sigma_px: float = 1.0
    huber_k: float = 1.5  # in units of pixel_sigma
    landmark_min_observations: int = 3
    landmark_min_parallax_deg: float = 1.5
    landmark_max_reprojection_px: float = 3.0  # at triangulation and for an observation's prediction check
    landmark_prior_sigma_m: float = 5.0  # a weak prior keeps a landmark whose observations are rejected solvable
    landmark_min_depth_m: float = 0.1
    landmark_max_depth_m: float = 40.0
    max_landmark_observation_error_px: float = 8.0  # predicted reprojection beyond this: the track is dropped
    first_pose_prior_rad: float = 0.01  # the map's first keyframe: its attitude prior (yaw is the gauge)
    bias_prior_accel_m_s2: float = 0.1
    bias_prior_gyro_rad_s: float = 0.01
    relinearize_threshold: float = 0.01
    extra_iterations: int = 1  # extra iSAM2 updates per keyframe
    defer_extra_iterations: bool = False  # on the frame after the keyframe (measured: p95 -20 %, p50 up, ATE worse)

    # failure and recovery
    min_inliers: int = 12  # fewer RANSAC inliers: the frame has no vision (IMU only, state LOST)
    max_imu_only_s: float = 1.5  # vision missing longer than this: reinitialise with a new map epoch
    max_speed_m_s: float = 8.0
    seed_max_age_s: float = 6.0  # after vision is lost, the IMU-carried state seeds a new map for this long
    seed_velocity_sigma_m_s: float = 0.05  # the seeded map's velocity prior: this ...
    seed_velocity_sigma_growth_m_s2: float = 0.05  # ... plus this per second since vision was lost
    max_accel_bias_m_s2: float = 0.6
    max_gyro_bias_rad_s: float = 0.3

    def with_options(self, **options) -> VioSettings:
        """A copy with ``options`` replaced; ``ValueError`` for an unknown one."""
        return with_options(self, "vio", **options)

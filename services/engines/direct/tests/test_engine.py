"""The whole direct engine on a rendered 8 s walk (blur, noise, IMU noise): a start, metric poses, keyframes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import EngineError
from arcoord.common.metrics import evaluate
from arcoord.engines.base import EngineInput
from arcoord.engines.direct.engine import DirectEngine
from arcoord.engines.registry import build_engine


def test_the_walk_is_tracked_and_becomes_metric(walk_run):
    """Measured on this render: first pose 1.87 s, metric at 5.17 s (0.5 s of settled windows), SE3 ATE of the metric
    part 2.1 cm."""
    sequence, run = walk_run
    first = run.time_to_first_pose_s()
    assert first is not None and first < 2.5  # the two-view start
    i0 = int(np.argmax(run.valid))
    assert run.valid[i0:].mean() > 0.95
    metric_at = run.time_to_metric_s()
    assert metric_at is not None and metric_at < 6.0
    metric = [o for o in run.outputs if o.pose_valid and o.metric]
    assert all(o.state in ("TRACKING", "LOST") for o in metric)
    # the metric epoch holds metres: SE3-aligned (no scale), it follows the true path
    keep = np.array([o.metric for o in run.outputs if o.pose_valid])
    assert len({o.map_epoch for o in metric}) == 1
    se3 = evaluate(sequence.groundtruth.trajectory, run.trajectory.select(keep), align="se3")
    assert se3["ate"]["translation_m"]["rmse"] < 0.04
    assert se3["largest_jump"]["translation_m"] < 0.04


def test_health_and_keyframes_are_filled(walk_run):
    sequence, run = walk_run
    K = sequence.camera.K
    tracking = [o for o in run.outputs if o.state == "TRACKING"]
    assert tracking
    assert np.median([o.health.inliers / max(o.health.tracked_features, 1) for o in tracking]) > 0.7
    assert all(0 < o.health.residual_px < 10 for o in tracking)  # grey levels
    keyframes = [o.keyframe for o in run.outputs if o.keyframe is not None]
    assert len(keyframes) >= 3
    # most ORB keypoints sit on texture the direct points cover: enough landmarks to place a keyframe by PnP
    assert np.median([(kf.landmark_ids >= 0).sum() for kf in keyframes]) >= 40
    for kf in keyframes:
        assert kf.descriptors.shape == (len(kf.keypoints_px), 32) and len(kf.keypoints_px) > 100
        observed = kf.landmark_ids[kf.landmark_ids >= 0]
        assert set(observed.tolist()) <= set(kf.landmark_ids_unique.tolist())
        assert len(kf.landmarks_local_m) == len(kf.landmark_ids_unique)
        # each landmark projects back onto its keypoint through the keyframe's camera pose
        where = {i: k for k, i in enumerate(kf.landmark_ids_unique.tolist())}
        P_local = np.array([kf.landmarks_local_m[where[i]] for i in observed.tolist()])
        T_cam_local = np.linalg.inv(kf.T_local_cam)
        P_cam = P_local @ T_cam_local[:3, :3].T + T_cam_local[:3, 3]
        uv = P_cam[:, :2] / P_cam[:, 2:] * np.diag(K)[:2] + K[:2, 2]
        assert np.all(P_cam[:, 2] > 0)
        offsets_px = np.linalg.norm(uv - kf.keypoints_px[kf.landmark_ids >= 0], axis=1)
        assert np.all(offsets_px < 4.5)  # a landmark is the direct point within 2 depth-level (4 full) pixels
        assert not hasattr(kf, "image") and not hasattr(kf, "gray")


def test_a_reused_keyframes_correction_reaches_the_output_gradually_and_the_scale_window_with_it(walk):
    """A snap (a reused keyframe moving the frame back by its drift) is no motion: the scale window's path moves
    with the frame, and the output takes the shift at ``snap_rate_m_s`` instead of jumping."""
    from arcoord.common.geometry import make_transform
    from arcoord.engines.direct.scale import ScaleSample

    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk))
    engine._metric = True
    path = [ScaleSample(i * 100_000_000, np.eye(3), np.array([0.1 * i, 0.0, 0.0])) for i in range(10)]
    engine._samples = list(path)
    before = make_transform(np.eye(3), np.array([0.95, 0.0, 0.0]))
    engine._last_T_map_cam = before.copy()
    c, s = np.cos(0.02), np.sin(0.02)
    T_fix = make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([-0.05, 0.03, 0.0]))
    snapped = T_fix @ before
    engine._absorb_snap(before, snapped)
    for old, new in zip(path, engine._samples):  # the whole window, rigidly: its steps keep their lengths
        np.testing.assert_allclose(new.c_map, T_fix[:3, :3] @ old.c_map + T_fix[:3, 3], atol=1e-12)
        np.testing.assert_allclose(new.R_map_cam, T_fix[:3, :3] @ old.R_map_cam, atol=1e-12)
    np.testing.assert_allclose(engine._pending_m, snapped[:3, 3] - before[:3, 3])
    np.testing.assert_allclose(engine._last_T_map_cam[:3, 3], snapped[:3, 3])


@pytest.mark.parametrize("share", [1.0, 0.0])
def test_a_scale_correction_reaches_the_path_the_output_travelled_since_the_last_one(walk, share):
    """The output sums the frames' steps, so the steps taken in the old scale since the last correction were too
    long by the correction: that much (``output_rescale`` of it) joins what the output takes gradually."""
    from arcoord.common.geometry import make_transform

    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), output_rescale=share)
    engine._metric = True
    engine._T_cur_kf, engine._motion = np.eye(4), np.eye(4)
    engine._c_at_rescale = np.array([0.2, 0.0, 0.0])
    engine._correct_scale(0.9, make_transform(np.eye(3), np.array([1.2, 0.5, 0.0])))
    np.testing.assert_allclose(engine._pending_m, share * -0.1 * np.array([1.0, 0.5, 0.0]), atol=1e-12)
    # where the frame is in the new scale: the path since the last correction shrunk about where that one was
    np.testing.assert_allclose(engine._c_at_rescale, [1.1, 0.45, 0.0])
    engine._correct_scale(1.1, make_transform(np.eye(3), np.array([1.6, 0.45, 0.0])))  # 0.5 m on, 10 % short
    np.testing.assert_allclose(engine._pending_m, share * np.array([-0.1 + 0.05, -0.05, 0.0]), atol=1e-12)


@pytest.mark.parametrize("old_too", [False, True])
def test_a_scale_correction_leaves_the_keyframes_made_before_the_last_one_where_they_are(walk, old_too):
    """Only the path since the last correction was travelled in the wrong scale: the keyframes made since (and the
    current one) are rescaled about the camera centre of then; older ones keep their pose and depths, so reusing
    one later does not pull the output to where rescaling would have moved it (``rescale_old_keyframes`` True:
    every keyframe, about the map's origin)."""
    from arcoord.common.geometry import make_transform
    from arcoord.engines.direct.depth import first_keyframe
    from arcoord.engines.direct.photometric import pyramid

    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), rescale_old_keyframes=old_too)
    levels = pyramid(walk.image(0), engine._levels)
    keyframes = [first_keyframe(i, 0, levels, engine.K, engine.settings, 0) for i in range(3)]
    for x, kf in enumerate(keyframes):
        kf.T_map_cam = make_transform(np.eye(3), np.array([float(x), 0.0, 0.0]))
    rho_before = [kf.rho.copy() for kf in keyframes]
    engine._keyframes, engine.keyframe, engine._keyframe_ids = keyframes, keyframes[0], 3  # the first is current
    engine._T_cur_kf, engine._motion = np.eye(4), np.eye(4)
    engine._c_at_rescale, engine._rescaled_at_id = np.array([1.5, 0.0, 0.0]), 2  # the third was made since then
    engine._correct_scale(1.1, make_transform(np.eye(3), np.array([2.5, 0.0, 0.0])))
    x_after = [kf.T_map_cam[0, 3] for kf in keyframes]
    np.testing.assert_allclose(x_after, [0.0, 1.1, 2.2] if old_too else [1.5 - 1.1 * 1.5, 1.0, 1.5 + 1.1 * 0.5])
    for kf, rho, rescaled in zip(keyframes, rho_before, [True, old_too, True]):
        np.testing.assert_allclose(kf.rho, rho / 1.1 if rescaled else rho)
    np.testing.assert_allclose(engine._c_at_rescale, [2.75, 0.0, 0.0] if old_too else [2.6, 0.0, 0.0])
    assert engine._rescaled_at_id == 3


@pytest.mark.parametrize("every", [3, 5])
def test_the_scale_window_is_aligned_every_few_samples_once_it_spans_enough(walk, monkeypatch, every):
    """One alignment per ``scale_align_every`` samples, from the first with ``scale_min_window_s`` of history on."""
    import arcoord.engines.direct.engine as direct_engine
    from arcoord.common.geometry import make_transform

    engine = DirectEngine(
        "direct", DeviceCalibration.of_sequence(walk), scale_align_every=every, scale_min_window_s=1.0
    )
    stamps = walk.frame_stamps_ns[::3][:40]  # a sample every third frame (0.1 s): 4 s
    engine._imu.append(walk.imu_between(int(stamps[0]) - 1, int(stamps[-1])))
    aligned_at = []

    def counted(samples, *args, **kwargs):
        aligned_at.append(samples[-1].stamp_ns)
        raise direct_engine.EngineError("counted only")

    monkeypatch.setattr(direct_engine, "align_scale", counted)
    for k, stamp in enumerate(stamps):
        engine._add_scale_sample(int(stamp), make_transform(np.eye(3), np.array([0.01 * k, 0.0, 0.0])))
    spans_s = (np.array(aligned_at) - stamps[0]) * 1e-9
    assert spans_s[0] >= 1.0 and np.all(np.diff(aligned_at) == aligned_at[1] - aligned_at[0])
    assert np.isclose((aligned_at[1] - aligned_at[0]) * 1e-9, every * 0.1, atol=0.01)
    assert len(aligned_at) == 1 + (len(stamps) - 1 - np.searchsorted(stamps, int(aligned_at[0]))) // every


def test_bad_frames_are_refused(walk):
    engine = build_engine("direct", DeviceCalibration.of_sequence(walk))
    assert isinstance(engine, DirectEngine)
    imu = walk.imu_between(int(walk.frame_stamps_ns[0]) - 33_000_000, int(walk.frame_stamps_ns[0]))
    engine.track(EngineInput(int(walk.frame_stamps_ns[0]), walk.image(0), imu, 0))
    with pytest.raises(EngineError, match="pixels"):
        engine.track(EngineInput(int(walk.frame_stamps_ns[1]), walk.image(1)[:100], imu, 1))
    with pytest.raises(EngineError, match="not after"):
        engine.track(EngineInput(int(walk.frame_stamps_ns[0]), walk.image(0), imu, 2))
    with pytest.raises(ValueError, match="unknown direct option"):
        DirectEngine("direct", DeviceCalibration.of_sequence(walk), no_such_knob=1)


def test_a_gyroscope_bias_shows_in_the_tracked_rotation_and_is_taken_off(walk):
    """Vision turning the camera by less than the gyroscope said, frame after frame, is a bias error: the
    residual of one step is (b_est - b_true) dt (first order), taken off at ``gyro_bias_track_gain``."""
    from arcoord.common.geometry import so3_exp

    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), gyro_bias_track_gain=1.0)
    R_body_cam = np.asarray(walk.camera.T_body_cam, float)[:3, :3]
    R_imu_body = np.asarray(walk.imu_calibration.T_body_imu, float)[:3, :3].T
    omega_imu = np.array([0.3, -0.2, 0.5])  # the true rate, rad/s
    bias_imu = np.array([0.004, -0.006, 0.002])  # what the gyroscope adds to it
    dt_s = 1 / 30

    def R_cur_prev(rate_imu):  # the camera's R_cur_prev for a body turning at ``rate_imu`` for dt
        dR_body = so3_exp(R_imu_body.T @ rate_imu * dt_s)
        return (R_body_cam.T @ dR_body @ R_body_cam).T

    engine._gyro_bias = np.zeros(3)
    engine._track_gyro_bias(R_cur_prev(omega_imu + bias_imu), R_cur_prev(omega_imu), int(dt_s * 1e9))
    np.testing.assert_allclose(engine._gyro_bias, bias_imu, rtol=0.02, atol=1e-4)
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), gyro_bias_track_gain=0.1)
    engine._track_gyro_bias(R_cur_prev(omega_imu + bias_imu), R_cur_prev(omega_imu), int(dt_s * 1e9))
    np.testing.assert_allclose(engine._gyro_bias, 0.1 * bias_imu, rtol=0.02, atol=1e-5)
    engine._track_gyro_bias(R_cur_prev(omega_imu), R_cur_prev(omega_imu), int(dt_s * 1e9))  # agreeing: no change
    np.testing.assert_allclose(engine._gyro_bias, 0.1 * bias_imu, rtol=0.02, atol=1e-5)


def _window(scale: float, fit: float = 0.1, sigma: float = 0.03, gravity_norm_free: float = np.nan):
    from arcoord.engines.direct.scale import ScaleEstimate

    return ScaleEstimate(scale, sigma, np.array([0.0, 0.0, -9.81]), gravity_norm_free, np.zeros(3), np.zeros(3), 1.0,
                         None, fit)  # fmt: skip


def test_the_output_is_called_metric_only_once_the_maps_scale_has_settled(walk):
    """After the scale is found, the windows must find the map within the tolerance of its scale, fit well and be
    sure of their scale for ``metric_settled_s``; one that does not (off in scale, fitting badly, or unsure)
    starts again (no window is sure enough to flag it alone: see the next test)."""
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), metric_settled_s=1.0,
                          metric_settled_tolerance=0.05, metric_max_fit=0.3, metric_max_sigma_ratio=0.1,
                          metric_sure_sigma_ratio=0.0)  # fmt: skip
    half_s = 500_000_000
    windows = [(0.97, 0.1, 0.03), (1.02, 0.1, 0.03), (0.90, 0.1, 0.03), (1.04, 0.1, 0.03), (0.99, 0.1, 0.03),
               (1.0, 0.6, 0.03), (1.01, 0.1, 0.03), (0.99, 0.2, 0.03), (1.0, 0.1, 0.12), (1.0, 0.1, 0.09),
               (1.01, 0.1, 0.05)]  # fmt: skip
    # never 1 s of agreeing windows: 0.5 s, then a scale, then a fit, then a sigma
    for k, (scale, fit, sigma) in enumerate(windows):
        engine._settle(_window(scale, fit, sigma), k * half_s)
        assert not engine._metric, k
    engine._p_out = np.zeros(3)
    engine._settle(_window(1.01), len(windows) * half_s)  # 1 s after the window at 9 (1.0, fit 0.1, sigma 0.09)
    assert engine._metric and engine._p_out is None  # the metric path starts at this frame


def test_a_sure_window_flags_the_output_metric_at_once(walk):
    """A window that agrees and is sure of its scale (sigma and fit within ``metric_sure_*``) needs no others;
    one that agrees but is less sure, or fits less well, waits ``metric_settled_s`` as before."""
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), metric_settled_s=1.0,
                          metric_settled_tolerance=0.05, metric_max_fit=0.3, metric_sure_sigma_ratio=0.06,
                          metric_sure_fit=0.2)  # fmt: skip
    tenth_s = 100_000_000
    engine._settle(_window(1.02, fit=0.1, sigma=0.07), 0)  # agrees, 7 % unsure
    engine._settle(_window(0.99, fit=0.25, sigma=0.03), tenth_s)  # agrees, fits less well
    engine._settle(_window(1.10, fit=0.1, sigma=0.03), 2 * tenth_s)  # sure, but 10 % off the map's scale
    assert not engine._metric
    engine._settle(_window(1.01, fit=0.15, sigma=0.05), 3 * tenth_s)
    assert engine._metric


@pytest.mark.parametrize("sigma_ratio, at_found, metric", [(0.05, True, True), (0.08, True, False),
                                                           (0.05, False, False)])  # fmt: skip
def test_a_sure_first_scale_flags_the_output_metric_as_it_is_found(walk, sigma_ratio, at_found, metric):
    """With ``metric_sure_at_found``, the windows that find the scale flag the output metric when the last is
    sure (table1 at 3.5 Mbit/s: metric at 2.1 s rather than 4.5 s); otherwise, or less sure, the next ones do."""
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), scale_agreeing_windows=2,
                          metric_sure_sigma_ratio=0.06, metric_sure_fit=0.2, metric_sure_at_found=at_found)  # fmt: skip
    epoch = engine.map_epoch
    for k in range(2):
        engine._take_window(_window(2.0, fit=0.1, sigma=sigma_ratio * 2.0, gravity_norm_free=9.8), k, np.eye(4))
    assert engine._gravity_map is not None and engine.map_epoch == epoch + 1  # the scale was found
    assert engine._metric == metric


def test_a_window_that_fits_badly_unflags_the_metric_output_in_a_new_epoch(walk):
    """Vision's path no longer agreeing with the IMU's (room2's fast turns) ends the metric output: a new epoch
    of the map's poses until the windows settle again; a window that fits only a little worse does not."""
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), metric_settled_s=0.0, metric_drop_fit=0.5)
    engine._gravity_map = np.array([0.0, 0.0, -9.81])
    engine._settle(_window(1.0), 0)
    assert engine._metric
    epoch = engine.map_epoch

    def align_to(window):
        engine._take_window(window, 0, np.eye(4))

    align_to(_window(1.0, fit=0.45))
    assert engine._metric and engine.map_epoch == epoch
    align_to(_window(1.0, fit=0.8))
    assert not engine._metric and engine.map_epoch == epoch + 1 and engine._p_out is None
    align_to(_window(1.0, fit=0.1))  # settles again (metric_settled_s 0: at once), in the same new epoch
    assert engine._metric and engine.map_epoch == epoch + 1


def test_the_imu_predicts_the_cameras_translation_from_the_last_frame(walk):
    """With the true velocity, gravity and the previous frame's true pose, the preintegrated accelerometer
    predicts the next frame's camera translation (in the keyframe's frame) to a fraction of a millimetre,
    where the constant-velocity guess is off by more; in map units, a map at half scale gets half of it."""
    from arcoord.common.geometry import invert_transform

    gt = walk.groundtruth
    cameras = walk.camera_trajectory()  # interpolated at the frame stamps
    stamps, camera_poses = cameras.stamps_ns, cameras.poses()
    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), imu_translation_sigma_m=0.01)
    shift = engine.shift_ns  # the IMU clock's

    def predict(i, j, R_cur_prev, kf):  # as ``track`` calls it: the frame's preintegration first
        engine._prev_t_ns = int(stamps[i]) + shift
        pim = engine._preintegrate_frame(int(stamps[j]) + shift)
        return engine._imu_translation(pim, int(stamps[i]) + shift, int(stamps[j]) + shift, R_cur_prev, kf)

    engine._gravity_map = np.array([0.0, 0.0, -9.81])
    errors, guesses = [], []
    for i in range(30, 200, 10):
        j, k = i + 1, int(np.argmin(np.abs(gt.stamps_ns - stamps[i])))
        engine._imu.append(walk.imu_between(int(stamps[i]) - 100_000_000, int(stamps[j]) + 10_000_000))
        engine._last_T_map_cam = camera_poses[i].copy()
        engine._v_m_s = gt.velocities_m_s[k].copy()
        engine._m_per_unit = 1.0
        R_cur_prev = camera_poses[j][:3, :3].T @ camera_poses[i][:3, :3]
        kf = SimpleNamespace(T_map_cam=camera_poses[i - 5])
        t_pred = predict(i, j, R_cur_prev, kf)
        t_true = (invert_transform(camera_poses[j]) @ kf.T_map_cam)[:3, 3]
        errors.append(np.linalg.norm(t_pred - t_true))
        step_prev = camera_poses[i][:3, 3] - camera_poses[i - 1][:3, 3]
        T_cv = camera_poses[i].copy()
        T_cv[:3, :3], T_cv[:3, 3] = camera_poses[j][:3, :3], camera_poses[i][:3, 3] + step_prev
        guesses.append(np.linalg.norm((invert_transform(T_cv) @ kf.T_map_cam)[:3, 3] - t_true))
        assert np.allclose(engine._v_m_s, gt.velocities_m_s[np.argmin(np.abs(gt.stamps_ns - stamps[j]))], atol=0.02)
    assert np.max(errors) < 5e-4 and np.median(errors) < 0.5 * np.median(guesses), (errors, guesses)
    # the same step in a map of 2 units per metre
    half = {"T": camera_poses[30].copy(), "kf": camera_poses[25].copy()}
    half["T"][:3, 3] *= 2.0
    half["kf"][:3, 3] *= 2.0
    engine._last_T_map_cam, engine._m_per_unit = half["T"], 0.5
    engine._v_m_s = gt.velocities_m_s[int(np.argmin(np.abs(gt.stamps_ns - stamps[30])))].copy()
    engine._imu = type(engine._imu)(10.0)
    engine._imu.append(walk.imu_between(int(stamps[30]) - 100_000_000, int(stamps[31]) + 10_000_000))
    R_cur_prev = camera_poses[31][:3, :3].T @ camera_poses[30][:3, :3]
    kf_half = SimpleNamespace(T_map_cam=half["kf"])
    t_half = predict(30, 31, R_cur_prev, kf_half)
    t_true = (invert_transform(camera_poses[31]) @ camera_poses[25])[:3, 3]
    assert np.linalg.norm(t_half - 2.0 * t_true) < 1e-3
    # off, or before a velocity is known: no prior
    engine._v_m_s = None
    assert predict(30, 31, R_cur_prev, kf) is None

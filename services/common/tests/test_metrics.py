"""Metrics against evo's own API (association, alignment, APE, RPE) and constructed cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core.trajectory import PoseTrajectory3D
from evo.core.units import Unit

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import make_transform, so3_exp
from arcoord.common.metrics import (
    ErrorStats,
    align,
    associate,
    ate,
    ate_rotation,
    completion,
    evaluate,
    largest_jump,
    rpe,
    scale_error,
)
from arcoord.common.trajectory import Trajectory

TOL = 1e-6
STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")


def to_evo(traj: Trajectory) -> PoseTrajectory3D:
    return PoseTrajectory3D(traj.positions_m.copy(), traj.quats_wxyz.copy(), traj.stamps_s.copy())


def assert_stats_equal(mine: ErrorStats, evo_metric) -> None:
    assert mine.errors.shape == evo_metric.error.shape
    np.testing.assert_allclose(mine.errors, evo_metric.error, rtol=0, atol=TOL)
    theirs = evo_metric.get_all_statistics()
    for key in STATS:
        assert getattr(mine, key) == pytest.approx(theirs[key], abs=TOL), key


def rot_x(angle_rad: float) -> np.ndarray:
    return so3_exp(np.array([angle_rad, 0.0, 0.0]))


def rot_z(angle_rad: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, angle_rad]))


@pytest.fixture
def gt(make_smooth_trajectory) -> Trajectory:
    return make_smooth_trajectory(n=1200, seed=3)


@pytest.fixture
def est_sim3(gt, make_noisy_estimate, known_offset) -> Trajectory:
    """Noisy, drifting estimate in another frame at 0.8 x the true scale, with a tracking gap."""
    return make_noisy_estimate(gt, seed=4, T_est_gt=known_offset, scale=0.8)


# ----------------------------------------------------------------------------------------------
# Association


def _subsample(traj: Trajectory, step: int) -> Trajectory:
    return traj.select(np.arange(0, len(traj), step))


def _shift(traj: Trajectory, offset_s: float) -> Trajectory:
    return Trajectory(traj.stamps_ns + int(offset_s * 1e9), traj.positions_m, traj.quats_wxyz)


@pytest.mark.parametrize("case", ["estimate sparser", "estimate denser", "time offset"])
def test_associate_equals_evo(case, gt, make_noisy_estimate):
    offset_s = 0.0
    if case == "estimate sparser":  # the estimate drives the matching
        g, est = gt, make_noisy_estimate(gt, seed=5)
    elif case == "estimate denser":  # the ground truth drives
        g, est = _subsample(gt, 3), make_noisy_estimate(gt, seed=6, drop_share=0.02, gap=None)
    else:
        g, est = gt, _shift(make_noisy_estimate(gt, seed=7), 0.3)
        offset_s = -0.3
    gt_m, est_m = associate(g, est, max_diff_s=0.01, offset_s=offset_s)
    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(g), to_evo(est), max_diff=0.01, offset_2=offset_s)
    assert len(np.unique(evo_gt.timestamps)) == evo_gt.num_poses  # no reused pose: evo's result is ours
    assert len(gt_m) == evo_gt.num_poses > 0.5 * min(len(g), len(est))
    np.testing.assert_allclose(gt_m.stamps_s, evo_gt.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(est_m.stamps_s, evo_est.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(est_m.positions_m, evo_est.positions_xyz, rtol=0, atol=1e-12)


def test_associate_keeps_the_closer_pair_where_evo_reuses_a_pose():
    def traj(stamps_ms):
        n = len(stamps_ms)
        return Trajectory(np.array(stamps_ms) * 1_000_000, np.arange(3 * n, dtype=float).reshape(n, 3),
                          np.tile([1.0, 0, 0, 0], (n, 1)))

    gt = traj([0, 104, 300, 400])
    est = traj([99, 108, 400])  # sparser: drives; 99 and 108 both have 104 as nearest
    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    np.testing.assert_allclose(evo_gt.timestamps, [0.104, 0.104, 0.4])  # evo counts pose 104 twice
    gt_m, est_m = associate(gt, est, max_diff_s=0.01)
    np.testing.assert_array_equal(gt_m.stamps_ns, [104_000_000, 400_000_000])
    np.testing.assert_array_equal(est_m.stamps_ns, [108_000_000, 400_000_000])  # 4 ms beats 5 ms


def test_associate_breaks_ties_towards_the_earlier_pose_like_evo():
    tick_ns = 1_953_125  # 2^-9 s: exact in float seconds too, so evo's ties are real ties

    def traj(ticks):
        n = len(ticks)
        return Trajectory(np.array(ticks) * tick_ns, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)))

    gt, est = traj([0, 4, 8, 12, 16]), traj([2, 10, 20])  # 2 and 10 lie halfway; 20 is exactly max_diff away
    max_diff_s = 4 * tick_ns / 1e9
    evo_gt, _ = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=max_diff_s)
    gt_m, est_m = associate(gt, est, max_diff_s=max_diff_s)
    np.testing.assert_allclose(gt_m.stamps_s, evo_gt.timestamps)
    np.testing.assert_array_equal(gt_m.stamps_ns // tick_ns, [0, 8, 16])
    np.testing.assert_array_equal(est_m.stamps_ns // tick_ns, [2, 10, 20])


def test_associate_without_overlap_raises(gt):
    with pytest.raises(TrajectoryError, match="no matching stamps"):
        associate(gt, _shift(gt, 1000.0))


# ----------------------------------------------------------------------------------------------
# Alignment and ATE


@pytest.mark.parametrize("method", ["se3", "sim3", "origin"])
def test_alignment_and_ate_equal_evo(method, gt, est_sim3):
    gt_m, est_m = associate(gt, est_sim3)
    alignment = align(gt_m, est_m, method)
    est_a = alignment.apply(est_m)

    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(gt), to_evo(est_sim3), max_diff=0.01)
    if method == "origin":
        T_evo = evo_est.align_origin(evo_gt)
        s_evo = 1.0
    else:
        r, t, s_evo = evo_est.align(evo_gt, correct_scale=(method == "sim3"))
        T_evo = make_transform(r, t)
    np.testing.assert_allclose(alignment.T_gt_est, T_evo, rtol=0, atol=1e-9)
    assert alignment.scale == pytest.approx(s_evo, abs=1e-9)
    if method == "sim3":
        assert alignment.scale == pytest.approx(1.25, abs=0.01)

    for relation, mine in (
        (evo_metrics.PoseRelation.translation_part, ate(gt_m, est_a)),
        (evo_metrics.PoseRelation.rotation_angle_deg, ate_rotation(gt_m, est_a)),
    ):
        ape = evo_metrics.APE(relation)
        ape.process_data((evo_gt, evo_est))
        assert_stats_equal(mine, ape)


def test_n_to_align_uses_the_first_poses_like_evo(gt, est_sim3):
    gt_m, est_m = associate(gt, est_sim3)
    alignment = align(gt_m, est_m, "sim3", n_to_align=200)
    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(gt), to_evo(est_sim3), max_diff=0.01)
    r, t, s = evo_est.align(evo_gt, correct_scale=True, n=200)
    np.testing.assert_allclose(alignment.T_gt_est, make_transform(r, t), atol=1e-9)
    assert alignment.scale == pytest.approx(s, abs=1e-9)


def test_align_rejects_unknown_and_degenerate(gt):
    with pytest.raises(TrajectoryError, match="unknown alignment"):
        align(gt, gt, "affine")
    still = Trajectory(gt.stamps_ns, np.zeros((len(gt), 3)), gt.quats_wxyz)
    with pytest.raises(TrajectoryError, match="degenerate"):
        align(gt, still, "se3")
    with pytest.raises(TrajectoryError, match="associated"):
        ate(gt, gt.select(np.arange(10)))


# ----------------------------------------------------------------------------------------------
# RPE


@pytest.mark.parametrize(
    "delta, unit, all_pairs",
    [(10, "frames", False), (7, "frames", True), (0.5, "m", False), (0.5, "m", True)],
)
def test_rpe_equals_evo(delta, unit, all_pairs, gt, est_sim3):
    gt_m, est_m = associate(gt, est_sim3)
    est_a = align(gt_m, est_m, "sim3").apply(est_m)  # the scale matters for pairs by metres
    mine = rpe(gt_m, est_a, delta, unit, all_pairs=all_pairs)

    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(gt), to_evo(est_sim3), max_diff=0.01)
    evo_est.align(evo_gt, correct_scale=True)
    evo_unit = Unit.frames if unit == "frames" else Unit.meters
    for relation, stats in (
        (evo_metrics.PoseRelation.translation_part, mine.translation_m),
        (evo_metrics.PoseRelation.rotation_angle_deg, mine.rotation_deg),
    ):
        metric = evo_metrics.RPE(relation, delta, evo_unit, rel_delta_tol=0.1, all_pairs=all_pairs)
        metric.process_data((evo_gt, evo_est))
        np.testing.assert_array_equal(mine.pairs[:, 1], metric.delta_ids)
        assert_stats_equal(stats, metric)
    assert mine.pairs.shape[0] > 50


@pytest.mark.parametrize("all_pairs", [False, True])
def test_rpe_pairs_by_path_equal_evo_when_standing_still(all_pairs, make_smooth_trajectory, known_offset):
    gt = make_smooth_trajectory(n=900, seed=8, pause=(300, 420))  # positions repeat exactly
    est = gt.transformed(known_offset)
    mine = rpe(gt, est, 0.3, "m", all_pairs=all_pairs)
    metric = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, 0.3, Unit.meters, all_pairs=all_pairs)
    metric.process_data((to_evo(gt), to_evo(est)))
    np.testing.assert_array_equal(mine.pairs[:, 1], metric.delta_ids)
    np.testing.assert_allclose(mine.translation_m.errors, metric.error, atol=TOL)
    assert mine.translation_m.max < 1e-9  # a rigid change of frame leaves RPE at zero


def test_rpe_rejects_bad_delta(gt):
    with pytest.raises(TrajectoryError, match="integer"):
        rpe(gt, gt, 2.5, "frames")
    with pytest.raises(TrajectoryError, match="positive"):
        rpe(gt, gt, 0, "frames")
    with pytest.raises(TrajectoryError, match="no pose pair"):
        rpe(gt.select(np.arange(5)), gt.select(np.arange(5)), 10, "frames")


# ----------------------------------------------------------------------------------------------
# Yaw (4-DoF) alignment


def test_yaw_alignment_recovers_yaw_and_translation(gt):
    T_gt_est = make_transform(rot_z(0.7), np.array([1.5, -0.4, 0.3]))
    est = gt.transformed(np.linalg.inv(T_gt_est))
    for n_to_align in (-1, 1):  # all poses (posyaw) and the single-pose variant
        alignment = align(gt, est, "yaw", n_to_align=n_to_align)
        np.testing.assert_allclose(alignment.T_gt_est, T_gt_est, atol=1e-9)
        assert alignment.scale == 1.0
        est_a = alignment.apply(est)
        assert ate(gt, est_a).max < 1e-9
        assert ate_rotation(gt, est_a).max < 1e-6


def test_yaw_alignment_does_not_absorb_roll(gt):
    roll = math.radians(5.0)
    T_gt_est = make_transform(rot_x(roll) @ rot_z(0.7), np.array([1.5, -0.4, 0.3]))
    est = gt.transformed(np.linalg.inv(T_gt_est))
    yaw_fit = align(gt, est, "yaw")
    R = yaw_fit.T_gt_est[:3, :3]
    np.testing.assert_allclose(R[2], [0.0, 0.0, 1.0], atol=1e-12)  # a pure rotation about z
    est_yaw = yaw_fit.apply(est)
    assert ate_rotation(gt, est_yaw).min > 4.0  # the 5 deg roll stays in the error
    assert ate(gt, est_yaw).rmse > 0.02
    est_se3 = align(gt, est, "se3").apply(est)
    assert ate(gt, est_se3).max < 1e-9  # 6-DoF alignment absorbs it


# ----------------------------------------------------------------------------------------------
# Completion, jumps, scale


def _stamped(traj: Trajectory, stamps_s: np.ndarray) -> Trajectory:
    n = len(stamps_s)
    return Trajectory(traj.stamps_ns[0] + np.round(np.asarray(stamps_s) * 1e9).astype(np.int64),
                      np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)))


def test_completion_counts_covered_time_and_the_first_pose(gt):
    gt10 = gt.select(np.arange(1000))  # 100 Hz, span 9.99 s
    stamps = np.concatenate([np.arange(1.0, 4.0001, 0.05), np.arange(6.0, 9.99, 0.05)])
    est = _stamped(gt10, stamps)
    comp = completion(gt10, est)
    assert comp.max_gap_s == pytest.approx(0.15)
    assert comp.time_to_first_valid_s == pytest.approx(1.0)
    covered = (4.0 - 1.0) + (stamps[-1] - 6.0)  # the 2 s gap is lost, so are the first second and the tail
    assert comp.coverage == pytest.approx(covered / 9.99, abs=1e-9)

    assert completion(gt10, est, max_gap_s=2.5).coverage == pytest.approx((stamps[-1] - 1.0) / 9.99, abs=1e-9)

    valid = ~((stamps >= 2.0) & (stamps < 3.0))  # the engine flagged a second as invalid
    lost = completion(gt10, est, valid_mask=valid)
    assert lost.coverage == pytest.approx((covered - 1.05) / 9.99, abs=1e-9)
    assert completion(gt10, est, valid_mask=np.zeros(len(est), bool)) == (0.0, None, pytest.approx(0.15))


def test_largest_jump_finds_a_deliberate_10_cm_jump(gt):
    positions = gt.positions_m.copy()
    positions[700:, 0] += 0.10
    rotations = gt.rotations.copy()
    rotations[300:] = rotations[300:] @ so3_exp(np.array([0.0, math.radians(2.0), 0.0]))
    est = Trajectory.from_poses(gt.stamps_ns, make_transform(rotations, positions))
    jump = largest_jump(gt, est)
    assert jump.translation_m == pytest.approx(0.10, abs=1e-9)
    assert jump.translation_stamp_ns == gt.stamps_ns[700]
    assert jump.rotation_deg == pytest.approx(2.0, abs=1e-6)
    assert jump.rotation_stamp_ns == gt.stamps_ns[300]


def test_scale_error_of_an_estimate_at_0_8_scale(gt, known_offset):
    est = gt.transformed(known_offset, scale=0.8)
    s = scale_error(gt, est)
    assert s.scale == pytest.approx(1.25, abs=1e-9)
    assert s.error == pytest.approx(0.25, abs=1e-9)


# ----------------------------------------------------------------------------------------------
# One report


def test_evaluate_report_is_json_ready_and_consistent(gt, est_sim3):
    report = evaluate(gt, est_sim3, align="sim3", delta=10, delta_unit="frames")
    assert set(report) == {"association", "alignment", "ate", "rpe", "completion", "scale_error", "largest_jump"}
    json.loads(json.dumps(report))  # plain types only

    gt_m, est_m = associate(gt, est_sim3)
    alignment = align(gt_m, est_m, "sim3")
    est_a = alignment.apply(est_m)
    assert report["association"]["matched"] == len(gt_m)
    assert report["association"]["est_poses"] == len(est_sim3)
    np.testing.assert_allclose(report["alignment"]["T_gt_est"], alignment.T_gt_est)
    assert report["ate"]["translation_m"]["rmse"] == pytest.approx(ate(gt_m, est_a).rmse)
    assert report["ate"]["rotation_deg"]["max"] == pytest.approx(ate_rotation(gt_m, est_a).max)
    assert report["rpe"]["translation_m"]["mean"] == pytest.approx(rpe(gt_m, est_a).translation_m.mean)
    assert report["scale_error"]["scale"] == pytest.approx(1.25, abs=0.01)
    assert 0.8 < report["completion"]["coverage"] < 0.99  # the gap of 0.8 s in 12 s is missing
    assert report["largest_jump"]["translation_m"] > 0.0
    assert report["ate"]["translation_m"]["rmse"] < 0.1


def test_evaluate_short_trajectory_has_no_rpe(gt):
    short = gt.select(np.arange(8))
    report = evaluate(short, short, delta=10)
    assert report["rpe"] is None
    assert report["ate"]["translation_m"]["max"] < 1e-9


def test_error_stats_need_errors():
    with pytest.raises(TrajectoryError):
        ErrorStats.from_errors(np.array([]))
    stats = ErrorStats.from_errors(np.array([3.0, 4.0]))
    assert (stats.rmse, stats.sse, stats.median, stats.std) == (pytest.approx(math.sqrt(12.5)), 25.0, 3.5, 0.5)


def test_real_ground_truth_against_evo(shared_trajectory_files, make_noisy_estimate, known_offset):
    """A real handheld AR trajectory (RPNG table_01, 100 Hz) against a 33 Hz noisy estimate of it."""
    path = next((p for p in shared_trajectory_files if p.name == "table_01.txt"), None)
    if path is None:
        pytest.skip("table_01.txt not among the shared trajectories")
    from arcoord.common.trajectory import read_tum

    gt = read_tum(path)
    est = make_noisy_estimate(_subsample(gt, 3), seed=9, T_est_gt=known_offset, gap=(1000, 1100))
    report = evaluate(gt, est, align="se3", delta=1.0, delta_unit="m")

    evo_gt, evo_est = evo_sync.associate_trajectories(to_evo(gt), to_evo(est), max_diff=0.01)
    evo_est.align(evo_gt)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((evo_gt, evo_est))
    rpe_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, 1.0, Unit.meters)
    rpe_t.process_data((evo_gt, evo_est))
    assert report["association"]["matched"] == evo_gt.num_poses
    for key in STATS:
        assert report["ate"]["translation_m"][key] == pytest.approx(ape.get_all_statistics()[key], abs=TOL)
        assert report["rpe"]["translation_m"][key] == pytest.approx(rpe_t.get_all_statistics()[key], abs=TOL)
    assert report["rpe"]["pairs"] == len(rpe_t.delta_ids)

"""Engine accuracy reports and the oracle on trajectories with known errors."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.accuracy import (
    EngineRun,
    engine_report,
    oracle_contributions,
    oracle_errors,
    oracle_report,
    relative_oracle_errors,
    suite_oracle_report,
    suite_oracles,
)
from arcoord.common.geometry import make_transform, so3_exp
from arcoord.common.trajectory import Trajectory

N = 300  # 10 s at 30 FPS


@pytest.fixture
def gt() -> Trajectory:
    t = np.arange(N) / 30.0
    positions = np.column_stack([np.cos(t), np.sin(t), 0.1 * t])
    poses = np.stack([make_transform(so3_exp(np.array([0.0, 0.0, ti])), p) for ti, p in zip(t, positions)])
    return Trajectory.from_poses(np.int64(1e9) + np.round(t * 1e9).astype(np.int64), poses)


def run_of(gt: Trajectory, name: str, T_local_world=np.eye(4), scale=1.0, noise_m=None, valid=None, metric=None,
           epochs=None) -> EngineRun:  # fmt: skip
    """An engine that sees ``gt`` through ``T_local_world`` (per epoch a different one if a list), scaled."""
    poses = gt.poses().copy()
    poses[:, :3, 3] *= scale
    epochs = np.zeros(N, np.int64) if epochs is None else epochs
    frames = T_local_world if isinstance(T_local_world, list) else [T_local_world]
    for i in range(N):
        poses[i] = frames[min(int(epochs[i]), len(frames) - 1)] @ poses[i]
    if noise_m is not None:
        poses[:, :3, 3] += noise_m
    valid = np.ones(N, bool) if valid is None else valid
    poses[~valid] = np.nan
    return EngineRun(name, gt.stamps_ns, valid, poses, np.ones(N, bool) if metric is None else metric, epochs,
                     tuple("TRACKING" if v else "INITIALIZING" for v in valid), np.full(N, 12.0))  # fmt: skip


def test_a_perfect_engine_in_another_frame_scores_zero(gt):
    T = make_transform(so3_exp(np.array([0.1, -0.2, 0.5])), np.array([3.0, -1.0, 0.2]))
    report = engine_report(gt, run_of(gt, "perfect", T))
    assert report["ate_se3_metric_m"] < 1e-9 and report["ate_sim3_m"] < 1e-9 and report["scale_error"] < 1e-9
    assert report["largest_jump_m"] < 1e-9 and report["epochs"] == 1 and report["completion_after_init"] == 1.0
    assert report["time_to_first_pose_s"] == 0.0 and report["ms_per_frame_p50"] == 12.0
    assert report["rpe_10_frames"]["translation_m_rmse"] < 1e-9


def test_a_wrong_scale_is_not_aligned_away_by_se3(gt):
    report = engine_report(gt, run_of(gt, "small", scale=0.8))
    assert report["ate_sim3_m"] < 1e-9
    assert report["ate_se3_metric_m"] > 0.1
    assert report["scale_error"] == pytest.approx(0.25, abs=1e-6)  # 0.8x too small: scale 1.25


def test_the_rpe_of_the_same_poses_does_not_depend_on_the_frame_the_run_starts_at(gt):
    """All overlapping pairs count: the same noisy poses, scored from the first or the second frame, agree."""
    noise = np.cumsum(np.random.default_rng(7).normal(0.0, 0.003, (N, 3)), axis=0)
    late = np.ones(N, bool)
    late[0] = False
    a = engine_report(gt, run_of(gt, "a", noise_m=noise))["rpe_10_frames"]["translation_m_rmse"]
    b = engine_report(gt, run_of(gt, "b", noise_m=noise, valid=late))["rpe_10_frames"]["translation_m_rmse"]
    assert a > 0.005  # a random walk of 3 mm a frame: about 1 cm over 10 frames
    assert b == pytest.approx(a, rel=0.01)


def test_epochs_are_aligned_on_their_own_and_their_change_is_no_jump(gt):
    epochs = np.where(np.arange(N) < 150, 0, 1)
    frames = [np.eye(4), make_transform(so3_exp(np.array([0.0, 0.0, 1.0])), np.array([5.0, 0.0, 0.0]))]
    report = engine_report(gt, run_of(gt, "two-maps", frames, epochs=epochs))
    assert report["epochs"] == 2 and report["ate_se3_metric_m"] < 1e-9 and report["largest_jump_m"] < 1e-9
    # the same jump inside one epoch is a jump, and an error
    two = run_of(gt, "jumpy", frames, epochs=epochs)
    one_epoch = EngineRun("jumpy", two.stamps_ns, two.valid, two.T_local_body, two.metric, np.zeros(N, np.int64),
                          two.states, two.processing_ms)  # fmt: skip
    inside = engine_report(gt, one_epoch)
    assert inside["largest_jump_m"] > 1.0 and inside["ate_se3_metric_m"] > 0.5


def test_only_metric_frames_count_for_se3_and_completion_starts_at_the_first_pose(gt):
    valid = np.arange(N) >= 60
    valid[200:215] = False
    metric = np.arange(N) >= 90
    report = engine_report(gt, run_of(gt, "late", scale=0.5, valid=valid, metric=metric))
    assert report["time_to_first_pose_s"] == pytest.approx(2.0) and report["time_to_metric_s"] == pytest.approx(3.0)
    assert report["completion_after_init"] == pytest.approx(1 - 15 / 240)
    assert report["metric"] == np.count_nonzero(valid & metric)


def test_the_oracle_takes_the_better_engine_of_each_window(gt):
    rng = np.random.default_rng(0)
    bad = np.zeros((N, 3))
    bad[:, 0] = 0.2 * np.sin(np.arange(N) / 7.0)  # a wobble no rigid alignment removes
    first_half = (np.arange(N) < 150)[:, None]
    a = run_of(gt, "a", noise_m=np.where(first_half, 0.002 * rng.standard_normal((N, 3)), bad))
    b = run_of(gt, "b", noise_m=np.where(first_half, bad, 0.002 * rng.standard_normal((N, 3))))
    report = oracle_report(gt, [a, b])
    assert report["windows_won"] == {"a": 15, "b": 15}
    assert report["gain"] > 0.5 and report["ate_m"] < 0.5 * report["best_single_ate_m"]
    assert report["scored_share"] == 1.0 and report["best_single_scored_share"] == 1.0

    with pytest.raises(Exception, match="same frames"):
        oracle_report(gt, [a, EngineRun("c", a.stamps_ns[:-1], a.valid[:-1], a.T_local_body[:-1], a.metric[:-1],
                                         a.epochs[:-1], a.states[:-1], a.processing_ms[:-1])])  # fmt: skip


def test_the_oracle_gains_nothing_from_frames_the_best_engine_does_not_score(gt):
    """An engine metric only late (but exact) against one metric throughout (a constant 1 cm error): the
    oracle scores every frame, yet is compared with the exact engine on its own frames only."""
    late = np.arange(N) >= 150
    exact = run_of(gt, "exact", metric=late)
    offset = np.zeros((N, 3))
    offset[:, 2] = 0.01 * np.sign(np.sin(np.arange(N) / 3.0))  # +-1 cm: no rigid alignment removes it
    rough = run_of(gt, "rough", noise_m=offset)
    report = oracle_report(gt, [exact, rough])
    assert report["best_single"] == "exact" and report["best_single_ate_m"] < 1e-9
    assert report["scored_share"] == 1.0 and report["best_single_scored_share"] == 0.5
    assert report["ate_on_best_frames_m"] < 1e-9 and report["ate_m"] > 0.005  # the rough half counts only there
    assert report["gain"] is None or report["gain"] <= 0.0


def test_a_frozen_epoch_is_left_unscored_not_fatal(gt):
    run = run_of(gt, "frozen", epochs=np.where(np.arange(N) < 100, 0, 1))
    run.T_local_body[:100] = np.eye(4)  # the same pose for 100 frames: no alignment exists
    report = engine_report(gt, run)
    assert report["epochs"] == 2 and report["ate_se3_scored_share"] == pytest.approx(200 / 300)
    assert report["ate_se3_metric_m"] < 1e-9


def test_the_suite_oracle_pools_sequences_against_the_best_engine_of_the_suite(gt):
    """a is better on one sequence, b on the other, b overall: the suite compares the oracle with b."""
    wobble = np.zeros((N, 3))
    wobble[:, 0] = 0.05 * np.sin(np.arange(N) / 7.0)
    small = wobble * 0.1
    seq1 = oracle_errors(gt, [run_of(gt, "a", noise_m=small), run_of(gt, "b", noise_m=wobble * 0.3)])
    seq2 = oracle_errors(gt, [run_of(gt, "a", noise_m=wobble * 2), run_of(gt, "b", noise_m=small)])
    report = suite_oracle_report([seq1, seq2])
    assert report["best_single"] == "b" and report["frames"] == 2 * N
    assert report["gain"] > 0.5  # on sequence 1 the oracle takes a, ten times better than b there
    with pytest.raises(Exception, match="same engines"):
        suite_oracle_report([seq1, oracle_errors(gt, [run_of(gt, "a")])])


def drifting(gt: Trajectory, name: str, rate_m_per_frame: float, windows: tuple[int, int], **kw) -> EngineRun:
    """An engine whose position drifts along x at ``rate_m_per_frame`` in the 10-frame windows
    ``windows[0]`` to ``windows[1]`` (exclusive; window w runs from frame 10 w to 10 w + 10), exact elsewhere."""
    step = np.zeros((N, 3))
    step[10 * windows[0] + 1 : 10 * windows[1] + 1, 0] = rate_m_per_frame
    return run_of(gt, name, noise_m=np.cumsum(step, axis=0), **kw)


def test_the_relative_oracle_scores_each_windows_motion_not_the_drift_before_it(gt):
    """a drifts in the first half and is exact after; b the other way round. The absolute oracle still charges
    a, in the second half, the offset it gathered in the first; the relative one sees only each window's
    motion: exact for whichever engine is exact in that window."""
    a = drifting(gt, "a", 0.002, (0, 15))
    b = drifting(gt, "b", 0.002, (15, 29))
    o = relative_oracle_errors(gt, [a, b])
    assert o.errors_m.shape == (2, 29)  # non-overlapping windows of 10 frames with a last frame after them
    assert np.allclose(o.errors_m[0, :15], 0.02) and np.allclose(o.errors_m[0, 15:], 0.0, atol=1e-9)
    assert list(o.chosen[:15]) == [1] * 15 and list(o.chosen[15:]) == [0] * 14
    assert np.nanmax(o.picked_m) < 1e-9
    absolute = oracle_errors(gt, [a, b])
    assert np.nanmin(absolute.picked_m[150:]) > 0.02  # the absolute oracle charges a its offset, b its drift, there
    # an epoch change or a frame that is not metric inside a window leaves it unscored for that engine
    late = run_of(gt, "late", metric=np.arange(N) >= 100, epochs=np.where(np.arange(N) < 205, 0, 1))
    e = relative_oracle_errors(gt, [late]).errors_m[0]
    assert np.isnan(e[:10]).all() and np.isnan(e[20]) and np.isfinite(e[10:20]).all() and np.isfinite(e[21:]).all()


def test_an_engines_contribution_is_the_oracle_with_it_against_the_others_alone(gt):
    """c is exact only where a and b both drift: it adds everything there, and nothing the others do not have
    elsewhere; an engine that is never better adds nothing."""
    a = drifting(gt, "a", 0.002, (0, 20))
    b = drifting(gt, "b", 0.003, (10, 29))
    c = drifting(gt, "c", 0.004, (0, 10))  # exact in windows 10-19, where a and b both drift
    worse = drifting(gt, "worse", 0.005, (0, 29))
    runs = [a, b, c, worse]
    report = suite_oracles([(gt, runs)])
    rel = report["relative"]["added_by"]
    assert rel["worse"]["gain"] == pytest.approx(0.0, abs=1e-9) and rel["worse"]["won_share"] == 0.0
    assert rel["c"]["gain"] == pytest.approx(1.0) and rel["c"]["won_share"] == pytest.approx(10 / 29)
    assert rel["a"]["gain"] == pytest.approx(0.0, abs=1e-9)  # where a is exact, so is c (100-200) or b (0-100)
    assert set(report["absolute"]["added_by"]) == {"a", "b", "c", "worse"}
    assert report["relative"]["window_frames"] == 10 and report["relative"]["frames"] == 29
    # an engine scoring only late: its gain on the windows it scored is larger than over all of them
    c_late = drifting(gt, "c", 0.004, (0, 10), metric=np.arange(N) >= 150)
    full = [relative_oracle_errors(gt, [a, b, c_late])]
    without = {"c": [relative_oracle_errors(gt, [a, b])]}
    share = oracle_contributions(full, without)["c"]
    assert share["entries"] == 29 and share["entries_it_scored"] == 14
    assert share["gain_where_it_scored"] > share["gain"] > 0.0
    # the others' error c could not win: a drifts until window 20, b from window 10; c scored from window 15 on
    others = without["c"][0].picked_m
    assert share["others_unscored_share"] == pytest.approx(np.sum(others[:15] ** 2) / np.sum(others**2))
    assert 0.0 < share["others_unscored_share"] < 1.0
    assert rel["c"]["others_unscored_share"] == 0.0  # c scored every window
    never = drifting(gt, "c", 0.004, (0, 10), metric=np.zeros(N, bool))
    unscored = oracle_contributions([relative_oracle_errors(gt, [a, b, never])], without)["c"]
    assert unscored["others_unscored_share"] == 1.0 and unscored["gain"] == 0.0
    with pytest.raises(Exception, match="same entries"):
        oracle_contributions(full, {"c": [relative_oracle_errors(gt, [a, b], window=5)]})

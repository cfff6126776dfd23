"""The learned policy: one decision per frame, the engine predicted best followed without jumps, its predicted
error published, a silent engine left."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import make_transform
from arcoord.selector.learned import LearnedPolicy
from arcoord.selector.select import EngineEstimate, FrameFeatures
from arcoord.selector.switching import SwitchSettings

FRAME_NS = 33_333_333


def truth(k: int) -> np.ndarray:
    c, s = np.cos(0.01 * k), np.sin(0.01 * k)
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([0.02 * k, 0.0, 0.0]))


ORIGINS = {"a": make_transform(np.eye(3), np.array([5.0, 0.0, 0.0])), "b": np.eye(4)}


def estimate(engine: str, k: int) -> EngineEstimate:
    return EngineEstimate(engine, k, k * FRAME_NS, 0, "TRACKING", True, ORIGINS[engine] @ truth(k), metric=True,
                          tracked_features=200, inliers=150, residual_px=0.8, processing_ms=5.0)  # fmt: skip


def features(k: int, blur: float) -> FrameFeatures:
    """Frame k's metadata: its blur and the IMU since the last frame, at rest (as the model was trained)."""
    imu_ns = k * FRAME_NS - np.arange(5, dtype=np.int64)[::-1] * 5_000_000
    return FrameFeatures(k, blur, 5, False, capture_stamp_ns=k * FRAME_NS, imu_stamps_ns=imu_ns,
                         gyro_rad_s=np.zeros((5, 3)), accel_m_s2=np.tile([0.0, 0.0, 9.81], (5, 1)))  # fmt: skip


def test_the_engine_predicted_best_is_followed_and_the_output_never_jumps(blur_model):
    _, model = blur_model
    policy = LearnedPolicy(model, SwitchSettings(hysteresis=0.8, min_dwell_frames=5))
    latest, selections = {}, []
    for k in range(60):
        blur = 1000.0 if k < 30 else 100.0  # sharp, then blurred: a is predicted better, then b
        for engine in ("a", "b"):
            latest[engine] = estimate(engine, k)
            selection = policy.select(dict(latest), latest[engine], features(k, blur))
            if selection is not None:
                selections.append(selection)
    assert [s.frame_seq for s in selections] == list(range(60))  # one decision per frame, none twice
    sources = [s.source for s in selections]
    assert sources[:30] == ["a"] * 30 and set(sources[31:]) == {"b"}
    assert policy.switcher.switches == 1
    T0 = selections[0].T_local_body
    for k, s in enumerate(selections):
        np.testing.assert_allclose(np.linalg.inv(T0) @ s.T_local_body, truth(k), atol=1e-9)  # no jump at the switch
    assert 0.0005 < selections[10].predicted_error_m < 0.008  # a on sharp frames: 2 mm, as trained
    assert 0.004 < selections[50].predicted_error_m < 0.03  # b: 1 cm


def test_a_silent_followed_engine_is_left_after_the_lag(blur_model):
    _, model = blur_model
    policy = LearnedPolicy(model, SwitchSettings(min_dwell_frames=1000), max_lag_frames=3)
    latest, selections = {}, []
    for k in range(20):
        engines = ("a", "b") if k < 8 else ("b",)  # a goes silent at frame 8 (crashed)
        for engine in engines:
            latest[engine] = estimate(engine, k)
            selection = policy.select(dict(latest), latest[engine], features(k, 1000.0))
            if selection is not None:
                selections.append(selection)
    by_frame = {s.frame_seq: s for s in selections}
    assert all(by_frame[k].source == "a" for k in range(8))
    assert not any(k in by_frame for k in (8, 9, 10))  # within the lag: a's pose is waited for, b's not published
    assert all(by_frame[k].source == "b" and by_frame[k].pose_valid for k in range(11, 20))
    T0 = by_frame[0].T_local_body
    np.testing.assert_allclose(np.linalg.inv(T0) @ by_frame[19].T_local_body, truth(19), atol=1e-9)


def test_every_frame_is_answered_before_any_engine_has_a_metric_pose(blur_model):
    """While the engines initialise (no metric pose yet) each frame still gets one selection, invalid, so the
    device (and a lockstep benchmark) hears about every frame; the first metric pose then starts the output."""
    _, model = blur_model
    policy = LearnedPolicy(model)
    selections = []
    for k in range(20):
        latest = {}
        for engine in ("a", "b"):
            e = estimate(engine, k)
            if k < 8:  # initialising: poses, but not metric yet
                e = EngineEstimate(engine, k, k * FRAME_NS, 0, "INITIALIZING", False, None, metric=False)
            latest[engine] = e
            selection = policy.select(dict(latest), e, features(k, 1000.0))
            if selection is not None:
                selections.append(selection)
    assert [s.frame_seq for s in selections] == list(range(20))
    assert not any(s.pose_valid for s in selections[:8]) and all(s.pose_valid for s in selections[8:])


def test_metadata_observed_ahead_of_the_poses_gives_the_same_decisions(blur_model):
    """The service hands each frame's metadata to ``observe_frame`` when it arrives, often frames ahead of the
    poses: the decisions and predicted errors are those of features passed with the poses, and a pose whose
    frame had no metadata still gets one (no blur)."""
    _, model = blur_model

    def run(ahead: int | None) -> list:
        policy = LearnedPolicy(model, SwitchSettings(hysteresis=0.8, min_dwell_frames=5))
        blur = [1000.0 if k < 30 else 100.0 for k in range(60)]
        latest, out = {}, []
        for k in range(60):
            seen = [] if ahead is None else range(ahead + 1) if k == 0 else [k + ahead]
            for j in seen:
                if j < 60 and j != 45:  # frame 45's metadata never comes
                    policy.observe_frame(features(j, blur[j]))
            for engine in ("a", "b"):
                latest[engine] = estimate(engine, k)
                frame = features(k, blur[k]) if ahead is None or k != 45 else None
                selection = policy.select(dict(latest), latest[engine], frame)
                if selection is not None:
                    out.append((selection.frame_seq, selection.source, round(selection.predicted_error_m, 12)))
        return out

    with_poses = run(None)
    assert len(with_poses) == 60 and {s for _, s, _ in with_poses} == {"a", "b"}
    for ahead in (0, 1, 4):
        got = run(ahead)
        assert [g for g in got if g[0] != 45] == [w for w in with_poses if w[0] != 45], ahead
        assert [g[0] for g in got] == list(range(60))

"""The forwarding policy: the preferred engine that tracks, its pose as the device's."""

from __future__ import annotations

import numpy as np

from arcoord.selector.select import EngineEstimate, ForwardingPolicy


def estimate(engine: str, seq: int, valid: bool = True, x: float = 0.0) -> EngineEstimate:
    T = np.eye(4)
    T[0, 3] = x
    return EngineEstimate(engine, seq, 1_000 * seq, 0, "TRACKING" if valid else "LOST", valid, T if valid else None)


def test_a_single_engine_is_forwarded_valid_or_not():
    policy = ForwardingPolicy(("orbslam3-mono",))
    for seq, valid in enumerate([False, True, True, False]):
        arrived = estimate("orbslam3-mono", seq, valid, x=seq)
        selection = policy.select({"orbslam3-mono": arrived}, arrived)
        assert selection.source == "orbslam3-mono" and selection.frame_seq == seq
        assert selection.pose_valid is valid and selection.out_frame == "orbslam3-mono/0"  # its map is the output's
        if valid:
            assert selection.T_local_body[0, 3] == seq


def test_the_preferred_engine_wins_while_it_tracks_and_recent():
    policy = ForwardingPolicy(("a", "b"), max_lag_frames=3)
    latest = {"a": estimate("a", 10), "b": estimate("b", 10)}
    assert policy.select(latest, latest["b"]) is None  # a tracks: b's pose is not sent
    assert policy.select(latest, latest["a"]).source == "a"
    latest["a"] = estimate("a", 11, valid=False)
    assert policy.select(latest, latest["a"]) is None  # a lost: wait for b
    latest["b"] = estimate("b", 11)
    assert policy.select(latest, latest["b"]).source == "b"
    latest = {"a": estimate("a", 11), "b": estimate("b", 20)}  # a went silent 9 frames ago
    assert policy.select(latest, latest["b"]).source == "b"


def test_engines_not_named_come_after_in_the_order_heard():
    policy = ForwardingPolicy(())
    latest = {"y": estimate("y", 1)}
    assert policy.select(latest, latest["y"]).source == "y"
    latest["x"] = estimate("x", 1)
    assert policy.select(latest, latest["x"]) is None

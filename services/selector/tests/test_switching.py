"""The switcher: the output never jumps at a switch, hysteresis and dwell hold it, a lost engine is left at once."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import make_transform
from arcoord.selector.switching import EnginePoseIn, Switcher, SwitchSettings


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def truth(k: int) -> np.ndarray:
    return make_transform(rot_z(0.01 * k), np.array([0.02 * k, 0.005 * k**1.2, 0.0]))


# each engine tracks the truth in a local frame of its own
FRAMES = {"a": make_transform(rot_z(0.4), np.array([1.0, 2.0, 0.0])), "b": make_transform(rot_z(-1.0), np.zeros(3))}


def pose(engine: str, k: int, epoch: int = 0, valid: bool = True) -> EnginePoseIn:
    return EnginePoseIn(FRAMES[engine] @ truth(k) if valid else None, epoch, k)


def run(switcher, frames, predicted, poses=pose):
    return [switcher.step(predicted(k), {e: poses(e, k) for e in ("a", "b")}) for k in range(frames)]


def test_a_switch_changes_the_source_not_the_output():
    sw = Switcher(SwitchSettings(hysteresis=0.8, min_dwell_frames=5))
    outs = run(sw, 40, lambda k: {"a": 0.01, "b": 0.02} if k < 20 else {"a": 0.02, "b": 0.005})
    assert [o.source for o in outs[:20]] == ["a"] * 20 and outs[20].source == "b" and outs[20].switched
    assert sw.switches == 1
    # the output's motion is the true motion every frame, across the switch included (both engines are exact)
    T0 = outs[0].T_out_body
    for k, o in enumerate(outs):
        np.testing.assert_allclose(np.linalg.inv(T0) @ o.T_out_body, np.linalg.inv(truth(0)) @ truth(k), atol=1e-9)
    assert outs[30].predicted_error_m == 0.005


def test_hysteresis_and_dwell_hold_the_current_engine():
    sw = Switcher(SwitchSettings(hysteresis=0.8, min_dwell_frames=10))
    outs = run(sw, 30, lambda k: {"a": 0.010, "b": 0.009})  # b better, but not by the hysteresis
    assert {o.source for o in outs} == {"b"}  # the first pose takes the best
    sw = Switcher(SwitchSettings(hysteresis=0.8, min_dwell_frames=10))
    outs = run(sw, 30, lambda k: {"a": 0.01, "b": 0.02} if k == 0 else {"a": 0.01, "b": 0.001})
    first_b = next(k for k, o in enumerate(outs) if o.source == "b")
    assert first_b == 10  # b much better from frame 1, taken once a was followed for 10 frames


def test_a_lost_engine_or_a_new_epoch_is_left_at_once_and_nothing_moves_without_an_engine():
    def poses(engine, k):
        if engine == "a":
            return pose("a", k, epoch=0 if k < 12 else 1, valid=not 8 <= k < 10 and k < 18)
        return pose("b", k, valid=k < 20)

    sw = Switcher(SwitchSettings(min_dwell_frames=50))
    outs = run(sw, 26, lambda k: {"a": 0.001, "b": 0.05}, poses)
    sources = [o.source for o in outs]
    assert sources[:8] == ["a"] * 8
    assert sources[8:11] == ["b"] * 3  # a lost at 8-9, and no motion at 10 (no pose at 9): b at once
    assert sources[12] == "b"  # a's new epoch: its first pose there gives no motion
    assert sources[13] == "b"  # the dwell holds b even though a is back and predicted better
    assert not any(o.valid for o in outs[20:]) and all(o.source is None for o in outs[20:])  # both gone
    for o in outs[20:]:
        np.testing.assert_array_equal(o.T_out_body, outs[19].T_out_body)  # held, not moved

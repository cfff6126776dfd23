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


def noisy(sigma_m: float, seed: int, jump_at: int | None = None):
    """Poses of an engine that tracks the truth with a random walk of ``sigma_m`` per frame (and a 20 cm jump)."""
    rng = np.random.default_rng(seed)
    offsets = np.cumsum(rng.normal(0.0, sigma_m, (200, 3)), axis=0)
    if jump_at is not None:
        offsets[jump_at:] += [0.2, 0.0, 0.0]

    def at(engine: str, k: int) -> EnginePoseIn:
        T = truth(k)
        T[:3, 3] += offsets[k]
        return EnginePoseIn(FRAMES[engine] @ T, 0, k)

    return at


def test_fusing_averages_independent_errors_and_leaves_a_jump_out():
    """Two engines of equal predicted error and independent drift: the fused output drifts about 1/sqrt(2) as much
    as either; a 20 cm jump of one engine is left out of the average (the output does not jump)."""
    a, b = noisy(0.002, 1), noisy(0.002, 2, jump_at=60)

    def poses(engine, k):
        return (a if engine == "a" else b)(engine, k)

    def drift(outs):
        T0 = outs[0].T_out_body
        moved = np.array([(np.linalg.inv(T0) @ o.T_out_body)[:3, 3] for o in outs])
        true = np.array([(np.linalg.inv(truth(0)) @ truth(k))[:3, 3] for k in range(len(outs))])
        return float(np.sqrt(np.mean(np.sum((moved - true) ** 2, axis=1))))

    equal = lambda k: {"a": 0.01, "b": 0.01}  # noqa: E731
    fused = run(Switcher(SwitchSettings(fuse=True)), 200, equal, poses)
    alone = run(Switcher(SwitchSettings(anchor=False)), 200, equal, poses)  # follows a
    assert [k for k, o in enumerate(fused[1:], 1) if o.source != "fused"] == [60]  # b's jump: a's step alone
    assert {o.source for o in alone} == {"a"}
    steps = np.diff([o.T_out_body[:3, 3] for o in fused], axis=0)
    assert np.abs(steps).max() < 0.05  # the jump of b (20 cm) is not in the output
    assert drift(fused) < 0.85 * drift(alone)
    # unequal predictions weigh the better engine more: with b predicted 10x worse the output is nearly a's
    skewed = run(Switcher(SwitchSettings(fuse=True)), 200, lambda k: {"a": 0.001, "b": 0.1}, poses)
    assert abs(drift(skewed) - drift(alone)) < 0.1 * drift(alone)


def aligned_rmse_m(outs) -> float:
    """The output's position error after the best rigid fit onto the truth (the SE3 ATE)."""
    from arcoord.common.metrics import align, ate
    from arcoord.common.trajectory import Trajectory

    stamps = np.arange(len(outs), dtype=np.int64) * 33_000_000
    gt = Trajectory.from_poses(stamps, np.array([truth(k) for k in range(len(outs))]))
    est = Trajectory.from_poses(stamps, np.array([o.T_out_body for o in outs]))
    return ate(gt, align(gt, est, "se3").apply(est)).rmse


ANCHOR = SwitchSettings(anchor=True, anchor_min_frames=20, anchor_rate_m=0.001, anchor_gain=0.1, anchor_gate_m=0.1)


def test_the_anchor_pulls_the_output_toward_the_engines_consensus_without_a_jump():
    """Two engines drifting independently (random walks of 1 mm a frame): following a alone the output carries
    a's drift; anchored (equal weights: two engines cannot tell which errs) it carries about the mean of both
    drifts, and no frame moves it by more than the rate beyond a's own step."""
    a, b = noisy(0.001, 3), noisy(0.001, 4)

    def poses(engine, k):
        return (a if engine == "a" else b)(engine, k)

    equal = lambda k: {"a": 0.01, "b": 0.01}  # noqa: E731
    alone = run(Switcher(SwitchSettings(anchor=False)), 200, equal, poses)
    anchored = run(Switcher(ANCHOR), 200, equal, poses)
    assert {o.source for o in anchored} == {"a"}  # it follows a's motion all along
    assert aligned_rmse_m(anchored) < 0.8 * aligned_rmse_m(alone)
    # every frame: the anchored output's step is a's step plus at most the rate (the output never jumps)
    for k in range(1, 200):
        own = np.linalg.inv(a("a", k - 1).T_local_body) @ a("a", k).T_local_body
        step = np.linalg.inv(anchored[k - 1].T_out_body) @ anchored[k].T_out_body
        np.testing.assert_allclose(step[:3, :3], own[:3, :3], atol=1e-9)  # the anchor moves positions only
        assert (
            np.linalg.norm(anchored[k].T_out_body[:3, 3] - (anchored[k - 1].T_out_body @ own)[:3, 3]) <= 0.001 + 1e-12
        )
    # until an engine has anchor_min_frames (20) paired frames nothing pulls: the output is a's exactly
    for k in range(19):
        np.testing.assert_allclose(anchored[k].T_out_body, alone[k].T_out_body, atol=1e-12)


def test_an_engine_whose_map_broke_or_that_restarted_does_not_pull():
    """b jumps by 20 cm at frame 60 (past the gate: it pulls no more) and, in a second run, starts a new epoch in
    another frame at frame 60 (aligned afresh: no pull for anchor_min_frames, then only a consistent one)."""
    a = noisy(0.0, 5)  # a is exact
    b_jump = noisy(0.0, 6, jump_at=60)
    jumped = run(Switcher(ANCHOR), 200, lambda k: {"a": 0.01, "b": 0.01},
                 lambda e, k: (a if e == "a" else b_jump)(e, k))  # fmt: skip
    assert aligned_rmse_m(jumped) < 1e-6  # both exact before the jump, b left out (past the gate) after it

    def restarted(engine, k):
        if engine == "a" or k < 60:
            return a(engine, k)
        return EnginePoseIn(make_transform(rot_z(2.0), np.array([5.0, -3.0, 1.0])) @ truth(k), 1, k)

    outs = run(Switcher(ANCHOR), 200, lambda k: {"a": 0.01, "b": 0.01}, restarted)
    assert aligned_rmse_m(outs) < 1e-6  # b's new frame is learnt, not taken for a 6 m error


C_FRAME = make_transform(rot_z(2.5), np.array([0.0, -1.0, 0.5]))  # engine c's map frame, and after its restart
C_RESTARTED = make_transform(rot_z(-0.7), np.array([3.0, 0.0, 0.0]))


def three_engines(seed: int, wobbly_until: int = 200):
    """Poses of a and b, drifting a little (0.5 mm a frame), and of c, wobbling by 3 cm in its first map until
    ``wobbly_until``, then restarted (epoch 1, another frame) and exact."""
    a, b = noisy(0.0005, seed), noisy(0.0005, seed + 1)
    wobble = np.random.default_rng(seed + 2).normal(0.0, 0.03 / np.sqrt(3), (200, 3))

    def poses(engine, k):
        if engine != "c":
            return (a if engine == "a" else b)(engine, k)
        T = truth(k)
        if k >= wobbly_until:
            return EnginePoseIn(C_RESTARTED @ T, 1, k)
        T[:3, 3] += wobble[k]
        return EnginePoseIn(C_FRAME @ T, 0, k)

    return poses


def run3(settings: SwitchSettings, poses, frames: int = 200):
    sw = Switcher(settings)
    return sw, [sw.step({"a": 0.01, "b": 0.02, "c": 0.02}, {e: poses(e, k) for e in "abc"}) for k in range(frames)]


def test_the_anchor_weighs_three_engines_by_the_error_variances_their_disagreements_give():
    """From the three engines' disagreements the anchor finds c's variance (9 cm^2) far above a's and b's, and the
    output stays about as true as a alone (equal weights would carry a third of c's wobble)."""
    poses = three_engines(9)
    sw, anchored = run3(
        SwitchSettings(anchor=True, anchor_min_frames=20, anchor_rate_m=0.001, anchor_gate_m=0.2), poses
    )
    _, alone = run3(SwitchSettings(anchor=False), poses)
    variances = {engine: v for (engine, _), v in sw._anchor._variance_m2.items()}  # by (engine, map epoch)
    assert variances["c"] > 10 * max(variances["a"], variances["b"])
    assert 0.5 * 0.03**2 < variances["c"] < 2 * 0.03**2
    assert aligned_rmse_m(anchored) < 1.2 * aligned_rmse_m(alone)


def test_a_restarted_engine_is_estimated_afresh():
    """c restarts at frame 80 and tracks exactly after: its old map's variance goes with the old map, and the new
    one's is estimated small once it has run long enough."""
    poses = three_engines(12, wobbly_until=80)
    settings = SwitchSettings(anchor=True, anchor_min_frames=20, anchor_gate_m=0.2)
    before, _ = run3(settings, poses, frames=80)
    assert before._anchor._variance_m2[("c", 0)] > 0.5 * 0.03**2
    after, _ = run3(settings, poses)
    variances = after._anchor._variance_m2
    assert ("c", 0) not in variances and not any(("c", 0) in pair for pair in after._anchor._disagreement_m2)
    assert variances[("c", 1)] < 0.1 * 0.03**2

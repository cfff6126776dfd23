"""The global pose: the output placed in the space from the engines' alignments, fused by their sigmas, inherited
through epoch links at once, slewed at most 1 cm and 0.2 degrees a frame, lost and found again."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.geometry import invert_transform, make_transform, rotation_angle_rad
from arcoord.selector.globalpose import GlobalPose, GlobalPoseSettings
from arcoord.selector.select import EngineEstimate

FRAME_NS = 33_333_333
T0_NS = 1_000_000_000_000


def rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def T_global_body(k: int) -> np.ndarray:
    """The device's true motion in the space: walking, turning, a little up and down."""
    return make_transform(rot_z(0.02 * k) @ rot_x(0.01 * np.sin(0.1 * k)), [0.03 * k, 0.01 * k, 0.05 * np.sin(0.2 * k)])


# where each engine's map (epoch 0) truly sits in the space, and the output's own frame: none of the engines'
T_GLOBAL_LOCAL = {"a": make_transform(rot_z(0.7), [2.0, -1.0, 0.3]), "b": make_transform(rot_z(-2.0), [-4.0, 0.5, 0.0])}
T_OUT_GLOBAL = make_transform(rot_z(1.3) @ rot_x(0.2), [0.5, 7.0, -1.0])
T_GLOBAL_OUT = invert_transform(T_OUT_GLOBAL)


def T_out_body(k: int) -> np.ndarray:
    return T_OUT_GLOBAL @ T_global_body(k)


def now(k: int) -> int:
    return T0_NS + k * FRAME_NS


def estimate(engine: str, k: int, epoch: int = 0, T_local0_local: np.ndarray | None = None, valid: bool = True,
             metric: bool = True) -> EngineEstimate:  # fmt: skip
    """Engine ``engine``'s exact pose of frame k in the local frame of ``epoch`` (T_local0_local: that frame in
    the epoch-0 frame)."""
    T_local0_body = invert_transform(T_GLOBAL_LOCAL[engine]) @ T_global_body(k)
    T_local_body = T_local0_body if T_local0_local is None else invert_transform(T_local0_local) @ T_local0_body
    state = "TRACKING" if valid else "LOST"
    return EngineEstimate(engine, k, now(k), epoch, state, valid, T_local_body if valid else None, metric=metric)


def align(gp: GlobalPose, engine: str, epoch: int = 0, T_global_local: np.ndarray | None = None, valid: bool = True,
          version: int = 1, sigma_m: float = 0.02, sigma_deg: float = 0.5, at_ns: int = T0_NS) -> bool:  # fmt: skip
    T = T_GLOBAL_LOCAL[engine] if T_global_local is None else T_global_local
    return gp.observe_alignment(engine, epoch, T, valid, version, sigma_m, sigma_deg, at_ns)


def step(gp: GlobalPose, k: int, *estimates: EngineEstimate, out_frame: str = "out", T: np.ndarray | None = None):
    for e in estimates:
        gp.observe_estimate(e)
    return gp.update(k, T_out_body(k) if T is None else T, now(k), out_frame)


def displayed(out, k: int) -> np.ndarray:
    """The body's pose the device shows in the space (T_global_out T_out_body)."""
    return out.T_global_out @ T_out_body(k)


def test_the_first_target_is_taken_as_it_is_whatever_the_outputs_frame():
    gp = GlobalPose()
    assert step(gp, 0, estimate("a", 0)).valid is False and gp.version == 0  # nothing placed yet: never placed
    align(gp, "a", sigma_m=0.02)
    outs = [step(gp, k, estimate("a", k)) for k in range(1, 20)]
    assert all(o.valid and o.engines == ("a",) for o in outs)
    np.testing.assert_allclose(outs[0].T_global_out, T_GLOBAL_OUT, atol=1e-9)  # at once, no slewing
    for k, o in enumerate(outs, start=1):
        np.testing.assert_allclose(displayed(o, k), T_global_body(k), atol=1e-9)
        assert o.version == 1 and o.error_m == pytest.approx(0.02)


def test_engines_whose_current_epoch_is_not_placed_or_that_are_lost_or_not_metric_do_not_count():
    gp = GlobalPose()
    align(gp, "a")
    align(gp, "b", epoch=0, T_global_local=make_transform(np.eye(3), [9.0, 9.0, 9.0]))  # b's old map, far off
    for k in range(5):
        # b moved to epoch 1 (no alignment, no link): its old epoch's placement is of no use
        b_new_map = estimate("b", k, epoch=1, T_local0_local=make_transform(rot_z(0.3), [1.0, 0.0, 0.0]))
        out = step(gp, k, estimate("a", k), b_new_map)
        assert out.engines == ("a",)
        np.testing.assert_allclose(displayed(out, k), T_global_body(k), atol=1e-9)
    gp = GlobalPose()
    align(gp, "a")
    assert not step(gp, 0, estimate("a", 0, metric=False)).valid  # a scale of its own: not placed by a metric map
    assert not step(gp, 1, estimate("a", 1, valid=False)).valid  # lost at its newest frame, though valid before
    assert step(gp, 2, estimate("a", 2)).valid
    assert not step(gp, 30, estimate("b", 30)).valid  # a silent for more than max_lag_frames: gone; b never placed


def test_the_engines_are_fused_by_their_sigmas():
    settings = GlobalPoseSettings()
    gp = GlobalPose(settings)
    # a's placement is 3 cm off along x and 0.5 deg about z, b's the opposite way; a is surer
    off_a = make_transform(rot_z(np.deg2rad(0.5)), [0.03, 0.0, 0.0])
    off_b = make_transform(rot_z(np.deg2rad(-0.5)), [-0.03, 0.0, 0.0])
    align(gp, "a", T_global_local=off_a @ T_GLOBAL_LOCAL["a"], sigma_m=0.01, sigma_deg=0.1)
    align(gp, "b", T_global_local=off_b @ T_GLOBAL_LOCAL["b"], sigma_m=0.02, sigma_deg=0.3)
    k = 7
    out = step(gp, k, estimate("a", k), estimate("b", k))
    assert out.valid and out.engines == ("a", "b")
    w_a, w_b = 1 / (0.01**2 + settings.sigma_floor_m**2), 1 / (0.02**2 + settings.sigma_floor_m**2)
    r_a, r_b = 1 / (0.1**2 + settings.sigma_floor_deg**2), 1 / (0.3**2 + settings.sigma_floor_deg**2)
    shown, true = displayed(out, k), T_global_body(k)
    # each placement error moves the body by its rotation about the space's origin too: the offsets' effect on it
    p_a, p_b = (off_a @ true)[:3, 3], (off_b @ true)[:3, 3]
    np.testing.assert_allclose(shown[:3, 3], (w_a * p_a + w_b * p_b) / (w_a + w_b), atol=1e-9)
    yaw = np.deg2rad(0.5 * (r_a - r_b) / (r_a + r_b))
    np.testing.assert_allclose(shown[:3, :3], rot_z(yaw) @ true[:3, :3], atol=1e-9)
    # the fused sigma: the sigmas' weighted mean (their errors are not independent), grown by the engines' spread
    mean = (w_a * p_a + w_b * p_b) / (w_a + w_b)
    spread2 = (w_a * np.sum((p_a - mean) ** 2) + w_b * np.sum((p_b - mean) ** 2)) / (w_a + w_b)
    assert out.error_m == pytest.approx(np.sqrt(((w_a * 0.01 + w_b * 0.02) / (w_a + w_b)) ** 2 + spread2))
    assert 0.01 < out.error_m < 0.03


def test_a_new_epoch_inherits_its_placement_through_the_link_at_its_first_frame():
    gp = GlobalPose()
    align(gp, "a", sigma_m=0.02, sigma_deg=0.5)
    T_0_1 = make_transform(rot_z(0.9) @ rot_x(0.1), [0.4, -2.0, 0.1])  # ORB-SLAM3 re-anchored: a new local frame
    outs = [step(gp, k, estimate("a", k)) for k in range(10)]
    for k in range(10, 20):
        assert gp.observe_link("a", 1, 0, T_0_1, sigma_m=0.01, sigma_deg=0.2)  # on every pose of the new epoch
        outs.append(step(gp, k, estimate("a", k, epoch=1, T_local0_local=T_0_1)))
    for k, o in enumerate(outs):
        assert o.valid
        np.testing.assert_allclose(displayed(o, k), T_global_body(k), atol=1e-9)  # no jump at frame 10
    assert [o.version for o in outs] == [1] * 10 + [2] * 10  # what the placement rests on changed once
    assert outs[15].error_m == pytest.approx(np.hypot(0.02, 0.01))
    p = gp.placement("a", 1, now(15))
    assert p.sigma_deg == pytest.approx(np.hypot(0.5, 0.2))
    np.testing.assert_allclose(p.T_global_local, T_GLOBAL_LOCAL["a"] @ T_0_1, atol=1e-12)


def test_links_chain_and_an_epochs_own_alignment_overrides_them():
    gp = GlobalPose()
    T_0_1 = make_transform(rot_z(0.5), [1.0, 0.0, 0.0])
    T_1_2 = make_transform(rot_x(0.3), [0.0, 2.0, 0.0])
    gp.observe_link("a", 1, 0, T_0_1, 0.01, 0.1)
    gp.observe_link("a", 2, 1, T_1_2, 0.02, 0.2)
    assert gp.placement("a", 2, T0_NS) is None  # nothing placed at the root yet
    align(gp, "a", epoch=0, sigma_m=0.03, sigma_deg=0.3)
    p = gp.placement("a", 2, T0_NS)
    np.testing.assert_allclose(p.T_global_local, T_GLOBAL_LOCAL["a"] @ T_0_1 @ T_1_2, atol=1e-12)
    assert p.sigma_m == pytest.approx(np.sqrt(0.03**2 + 0.01**2 + 0.02**2))
    assert p.sigma_deg == pytest.approx(np.sqrt(0.3**2 + 0.1**2 + 0.2**2))
    assert p.basis == ((0, 1), (2, 0), (1, 0))
    T_other = make_transform(np.eye(3), [5.0, 5.0, 5.0])
    align(gp, "a", epoch=2, T_global_local=T_other, version=7, sigma_m=0.05)  # the global map placed epoch 2 itself
    np.testing.assert_allclose(gp.placement("a", 2, T0_NS).T_global_local, T_other)
    align(gp, "a", epoch=2, valid=False, version=8)  # and later said it is not placed: its word wins over the link
    assert gp.placement("a", 2, T0_NS) is None and gp.placement("a", 1, T0_NS) is not None
    assert not gp.observe_link("a", 3, 3, np.eye(4), 0.0, 0.0)  # a link to itself
    gp.observe_link("b", 1, 2, np.eye(4), 0.0, 0.0)
    gp.observe_link("b", 2, 1, np.eye(4), 0.0, 0.0)
    assert gp.placement("b", 1, T0_NS) is None  # a cycle ends, placed nowhere


def _about_body(k: int, R: np.ndarray) -> np.ndarray:
    """A correction of the space's frame that turns by R about where the body is at frame k."""
    return T_global_body(k) @ make_transform(R, np.zeros(3)) @ invert_transform(T_global_body(k))


@pytest.mark.parametrize(
    ("correction", "frames"),
    [
        (make_transform(np.eye(3), [0.3, -0.4, 0.0]), (50, 51)),  # 50 cm at 1 cm a frame
        (_about_body(5, rot_z(np.deg2rad(5.0))), (25, 26)),  # 5 degrees at 0.2 a frame
        (make_transform(rot_z(np.deg2rad(5.0)), [0.3, -0.4, 0.0]), (44, 50)),  # both: the turn takes the body part way
    ],
    ids=["50cm", "5deg", "both"],
)
def test_a_big_alignment_change_moves_the_displayed_pose_at_most_1_cm_and_02_deg_a_frame(correction, frames):
    settings = GlobalPoseSettings()
    gp = GlobalPose(settings)
    align(gp, "a", version=1, sigma_m=0.02)
    outs = [step(gp, k, estimate("a", k)) for k in range(5)]
    # the global map closed a loop: a's map sits elsewhere than it thought
    align(gp, "a", T_global_local=correction @ T_GLOBAL_LOCAL["a"], version=2, sigma_m=0.02)
    k = 5
    while True:
        outs.append(step(gp, k, estimate("a", k)))
        if np.allclose(displayed(outs[-1], k), correction @ T_global_body(k), atol=1e-9):
            break
        assert k < 200
        k += 1
    assert frames[0] <= k - 5 + 1 <= frames[1]  # frames from the change to the first one at the target
    for k in range(5, len(outs)):
        before, o = outs[k - 1], outs[k]
        assert o.valid and o.version == 2
        held = before.T_global_out @ T_out_body(k)  # where the body would show had the placement not moved
        moved = displayed(o, k)
        assert np.linalg.norm(moved[:3, 3] - held[:3, 3]) <= settings.max_step_m + 1e-9
        assert np.rad2deg(rotation_angle_rad(moved[:3, :3] @ held[:3, :3].T)) <= settings.max_step_deg + 1e-9
        left_m = np.linalg.norm((correction @ T_global_body(k) - moved)[:3, 3])  # the distance still to go
        assert o.error_m == pytest.approx(0.02 + left_m, abs=1e-9)
    for k in range(len(outs), len(outs) + 5):  # and it stays at the target
        np.testing.assert_allclose(displayed(step(gp, k, estimate("a", k)), k), correction @ T_global_body(k),
                                   atol=1e-9)  # fmt: skip


def test_the_step_bound_holds_for_the_camera_where_it_sits_off_the_body():
    """What the device shows is its camera: turning about the body would move a camera 37 cm off it up to 0.6 mm
    beyond the bound a frame while the alignment turns."""
    settings = GlobalPoseSettings()
    T_body_cam = make_transform(rot_z(np.pi / 2), [-0.3, 0.2, -0.1])
    gp = GlobalPose(settings, T_body_display=T_body_cam)
    align(gp, "a", version=1, sigma_m=0.02)
    outs = [step(gp, k, estimate("a", k)) for k in range(5)]
    correction = make_transform(rot_z(np.deg2rad(5.0)), [0.3, -0.4, 0.0])
    align(gp, "a", T_global_local=correction @ T_GLOBAL_LOCAL["a"], version=2, sigma_m=0.02)
    for k in range(5, 80):
        outs.append(step(gp, k, estimate("a", k)))
        held = outs[k - 1].T_global_out @ T_out_body(k) @ T_body_cam
        moved = outs[k].T_global_out @ T_out_body(k) @ T_body_cam
        assert np.linalg.norm(moved[:3, 3] - held[:3, 3]) <= settings.max_step_m + 1e-9
        assert np.rad2deg(rotation_angle_rad(moved[:3, :3] @ held[:3, :3].T)) <= settings.max_step_deg + 1e-9
    np.testing.assert_allclose(displayed(outs[-1], 79), correction @ T_global_body(79), atol=1e-9)


def test_a_loss_of_placement_invalidates_the_output_and_a_new_one_is_taken_at_once():
    gp = GlobalPose()
    align(gp, "a", version=1)
    align(gp, "b", version=1)
    outs = [step(gp, k, estimate("a", k), estimate("b", k)) for k in range(3)]
    align(gp, "a", valid=False, version=2)  # a deletion disconnected a's map: b still holds the placement
    outs += [step(gp, k, estimate("a", k), estimate("b", k)) for k in range(3, 6)]
    align(gp, "b", valid=False, version=2)  # and b's: the device is no longer placed
    outs += [step(gp, k, estimate("a", k), estimate("b", k)) for k in range(6, 10)]
    moved = make_transform(rot_z(0.5), [3.0, 0.0, 0.0])
    align(gp, "b", T_global_local=moved @ T_GLOBAL_LOCAL["b"], version=3)  # placed again, elsewhere
    outs += [step(gp, k, estimate("a", k), estimate("b", k)) for k in range(10, 13)]
    assert [o.valid for o in outs] == [True] * 6 + [False] * 4 + [True] * 3
    assert [o.version for o in outs] == [1] * 3 + [2] * 3 + [3] * 4 + [4] * 3
    assert [o.engines for o in outs[3:6]] == [("b",)] * 3
    assert all(o.T_global_out is None and o.error_m == 0.0 for o in outs[6:10])
    np.testing.assert_allclose(displayed(outs[10], 10), moved @ T_global_body(10), atol=1e-9)  # no slewing


def test_a_stale_alignment_still_counts_with_a_growing_sigma():
    settings = GlobalPoseSettings(stale_after_s=10.0, stale_growth_m_per_s=0.01)
    gp = GlobalPose(settings)
    align(gp, "a", sigma_m=0.02, at_ns=T0_NS)
    second = 1_000_000_000
    assert gp.placement("a", 0, T0_NS + 9 * second).sigma_m == pytest.approx(0.02)
    assert gp.placement("a", 0, T0_NS + 25 * second).sigma_m == pytest.approx(0.02 + 0.15)  # 15 s past the timeout
    out = gp.update(0, T_out_body(0), T0_NS + 0, "out")
    assert not out.valid  # (no engine pose yet)
    gp.observe_estimate(estimate("a", 1))
    out = gp.update(1, T_out_body(1), T0_NS + 25 * second, "out")
    assert out.valid and out.error_m == pytest.approx(0.17)  # a quiet global map does not blank the device
    # a fresh alignment of another engine outweighs it
    align(gp, "b", T_global_local=make_transform(np.eye(3), [0.01, 0, 0]) @ T_GLOBAL_LOCAL["b"], sigma_m=0.02,
          at_ns=T0_NS + 25 * second)  # fmt: skip
    gp.observe_estimate(estimate("a", 2))
    gp.observe_estimate(estimate("b", 2))
    out = gp.update(2, T_out_body(2), T0_NS + 25 * second, "out")
    offset_x = (displayed(out, 2) - T_global_body(2))[0, 3]
    assert 0.0098 < offset_x < 0.01  # b's 1 cm offset almost wholly


def test_a_late_reply_does_not_undo_a_newer_alignment_but_a_restarted_map_is_heard():
    gp = GlobalPose(GlobalPoseSettings(reorder_s=2.0))
    second = 1_000_000_000
    assert align(gp, "a", version=5, at_ns=T0_NS)
    assert not align(gp, "a", version=3, valid=False, at_ns=T0_NS + second // 2)  # the start-up query's answer
    assert gp.placement("a", 0, T0_NS) is not None
    assert align(gp, "a", version=5, at_ns=T0_NS + second)  # a refresh
    assert align(gp, "a", version=1, valid=False, at_ns=T0_NS + 4 * second)  # the global map restarted: heard
    assert gp.placement("a", 0, T0_NS) is None


def test_a_change_of_the_outputs_frame_keeps_the_displayed_pose_and_its_offset():
    """Forwarding: the output's frame is the forwarded engine's map; a switch changes it, not the global pose."""
    gp = GlobalPose()
    align(gp, "a")
    align(gp, "b")

    def forwarded(engine: str, k: int) -> np.ndarray:
        return estimate(engine, k).T_local_body

    outs = [step(gp, k, estimate("a", k), estimate("b", k), out_frame="a/0", T=forwarded("a", k)) for k in range(5)]
    shift = make_transform(np.eye(3), [0.05, 0.0, 0.0])  # both maps moved by 5 cm: the output slews toward it
    align(gp, "a", T_global_local=shift @ T_GLOBAL_LOCAL["a"], version=2)
    align(gp, "b", T_global_local=shift @ T_GLOBAL_LOCAL["b"], version=2)
    outs.append(step(gp, 5, estimate("a", 5), estimate("b", 5), out_frame="a/0", T=forwarded("a", 5)))
    outs.append(step(gp, 6, estimate("a", 6), estimate("b", 6), out_frame="b/0", T=forwarded("b", 6)))  # the switch
    for k in range(7):
        shown = outs[k].T_global_out @ forwarded("a" if k < 6 else "b", k)
        expected = T_global_body(k) if k < 5 else make_transform(np.eye(3), [0.01 * (k - 4), 0, 0]) @ T_global_body(k)
        np.testing.assert_allclose(shown, expected, atol=1e-9)  # 1 cm a frame toward the shift, across the switch
    assert [o.version for o in outs] == [1] * 5 + [2, 3]  # the device's local frame is placed anew at a switch


def test_a_lagging_engine_is_paired_at_its_own_frame():
    gp = GlobalPose()
    align(gp, "a")
    align(gp, "b")
    for k in range(12):  # b answers 3 frames late: paired with the output's pose of its frame, it agrees
        out = step(gp, k, estimate("a", k), *([estimate("b", k - 3)] if k >= 3 else []))
        if k < 3:
            continue
        assert out.engines == ("a", "b") and out.error_m == pytest.approx(0.02)  # no spread: no lag error
        np.testing.assert_allclose(displayed(out, k), T_global_body(k), atol=1e-9)
    out = step(gp, 30, estimate("a", 30))  # b's newest is 19 frames old: beyond max_lag_frames
    assert out.engines == ("a",)


def test_versions_wrap_without_zero():
    gp = GlobalPose()
    gp.version = 2**32 - 1
    align(gp, "a")
    assert step(gp, 0, estimate("a", 0)).version == 1


def test_frames_numbered_afresh_start_the_pairing_afresh():
    """A device that reconnects may restart its frame numbers: the engines count again from its first frame."""
    gp = GlobalPose()
    align(gp, "a")
    assert all(step(gp, k, estimate("a", k)).valid for k in range(1000, 1010))
    outs = [step(gp, k, estimate("a", k)) for k in range(0, 5)]
    assert all(o.valid and o.engines == ("a",) for o in outs)
    np.testing.assert_allclose(displayed(outs[-1], 4), T_global_body(4), atol=1e-9)

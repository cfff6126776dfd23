"""Which views a space's maps hold in the space frame (``coverage``): ended maps give up what others hold."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import make_transform, so3_exp
from arcoord.globalmap.coverage import HeldViews, redundant

SPACING_M, SPACING_DEG = 0.15, 10.0


def cam(x: float, tilt_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """A camera at (x, 0, 1) looking along the world's z axis, tilted about x and turned about its own axis."""
    tilt, roll = np.radians([tilt_deg, roll_deg])
    R = so3_exp(tilt * np.array([1.0, 0.0, 0.0])) @ so3_exp(roll * np.array([0.0, 0.0, 1.0]))
    return make_transform(R, [x, 0.0, 1.0])


def views(*maps: tuple[int, bool, list[tuple[int, np.ndarray]]]) -> HeldViews:
    """HeldViews of (map id, live, [(node id, T_global_cam), ...]) each."""
    rows = [(n, m, live, T) for m, live, nodes in maps for n, T in nodes]
    return HeldViews.of([r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows])


def test_an_ended_maps_view_held_by_a_live_map_is_given_up_and_only_that():
    held = views((0, False, [(1, cam(0.0)), (2, cam(1.0)), (3, cam(2.0, tilt_deg=15.0)), (4, cam(3.0))]),
                 (1, True, [(10, cam(0.05)), (11, cam(0.6)), (12, cam(2.0)), (13, cam(3.0, roll_deg=40.0))]))
    # 1: near 10, looking the same way; 2: nobody near; 3: 12 is near but looks 15 degrees away; 4: 13 sees the
    # same points turned about its axis
    assert sorted(redundant(held, SPACING_M, SPACING_DEG)) == [1, 4]


def test_live_maps_keep_every_view_however_many_hold_it():
    held = views((0, True, [(1, cam(0.0))]), (1, True, [(2, cam(0.0))]), (2, True, [(3, cam(0.01))]))
    assert redundant(held, SPACING_M, SPACING_DEG) == []


def test_of_ended_maps_holding_one_view_the_newest_keeps_it_and_never_none():
    # three ended laps of the same walk: the newest (largest ids) keeps every view; lap 1 also saw x = 2
    laps = [(lap, False, [(100 * lap + i, cam(0.15 * i + 0.01 * lap)) for i in range(8)]) for lap in range(3)]
    laps[1][2].append((150, cam(2.0)))
    covered = set(redundant(views(*laps), SPACING_M, SPACING_DEG))
    assert covered == {i for i in range(8)} | {100 + i for i in range(8)}
    # what is left holds no view twice
    left = [(m, live, [(n, T) for n, T in nodes if n not in covered]) for m, live, nodes in laps]
    assert redundant(views(*left), SPACING_M, SPACING_DEG) == []


def test_nodes_of_one_map_never_give_each_other_up():
    held = views((5, False, [(1, cam(0.0)), (2, cam(0.01)), (3, cam(0.02))]))
    assert redundant(held, SPACING_M, SPACING_DEG) == []
    assert redundant(views(), SPACING_M, SPACING_DEG) == []


def test_a_thin_ended_map_gives_up_views_held_within_twice_the_spacing_and_keeps_unique_ones():
    newer = (1, True, [(10, cam(0.0)), (11, cam(1.0))])
    # ended map 0: a view 0.2 m from one the live map holds, one 15 degrees off another, one 0.5 m from any
    old = (0, False, [(1, cam(0.2)), (2, cam(1.0, tilt_deg=15.0)), (3, cam(2.5))])
    assert redundant(views(old, newer), SPACING_M, SPACING_DEG) == []
    assert sorted(redundant(views(old, newer), SPACING_M, SPACING_DEG, thin_maps=[0])) == [1, 2]
    # only the thin maps look wider: the live map's views are kept whatever the list says
    assert sorted(redundant(views(old, newer), SPACING_M, SPACING_DEG, thin_maps=[0, 1])) == [1, 2]

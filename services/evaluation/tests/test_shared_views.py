"""The shared-view share: a device that another camera has stood beside, looking the same way, and one that
others only saw from across the room."""

from __future__ import annotations

import numpy as np

from arcoord.common.geometry import make_transform, so3_exp
from arcoord.evaluation.coordination import DeviceRecord, shared_view_share


def device(name: str, positions_m, yaw_rad: float, first_overlap_s: float | None = None) -> DeviceRecord:
    # cameras looking along world x rotated by yaw (their z axis), as a device at the given positions
    R_look = so3_exp(np.array([0.0, np.pi / 2, 0.0]))  # camera z onto world x
    R = so3_exp(np.array([0.0, 0.0, yaw_rad])) @ R_look
    T = np.array([make_transform(R, p) for p in positions_m])
    times = np.arange(len(T)) * 0.1
    return DeviceRecord(name, times, T, [None] * len(T), [None] * len(T), first_overlap_s)


def test_views_shared_only_from_near_and_alike_and_from_first_overlap():
    line = [(x, 0.0, 1.5) for x in np.linspace(0.0, 4.0, 41)]
    a = device("a", line, 0.0, first_overlap_s=1.0)
    beside = device("b", [(x, 0.5, 1.5) for x in np.linspace(0.0, 2.0, 21)], np.radians(20.0))  # the first half
    facing = device("c", line, np.pi)  # the same places, looking back: nothing alike
    far = device("d", [(x, 3.0, 1.5) for x in np.linspace(0.0, 4.0, 41)], 0.0)  # 3 m to the side
    assert shared_view_share(a, [facing]) == 0.0 and shared_view_share(a, [far]) == 0.0
    share = shared_view_share(a, [beside, facing, far])
    # a's frames from 1.0 s (x from 1.0 m): b stood within 1 m of x up to about 2.0 + 0.87 m
    expected = np.mean([np.hypot(max(0.0, x - 2.0), 0.5) <= 1.0 for x, _, _ in line[10:]])
    assert abs(share - expected) < 1e-9 and 0.2 < share < 0.8
    assert shared_view_share(a, []) is None

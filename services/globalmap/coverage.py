"""Which views of a space its maps hold, in the space frame: what keeps the global map's size that of the space
rather than of the time its devices spend in it.

A device whose engine starts a new map (after losing track, or a new session) walks where earlier maps have been.
A live map keeps every keyframe it makes (matching between live maps both ways is what keeps each one's placement
fresh), but an ended map's keyframe of a view that a live or newer map holds is history the space no longer needs:
it gives its descriptors up (``redundant``), so each view is held by its newest map. Pure numpy; poses are
T_global_cam.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HeldViews:
    """Views (cameras in the space frame) with the node and map that hold each, and whether that map is live."""

    node_ids: np.ndarray  # (K,) int64
    map_ids: np.ndarray  # (K,) int64: any labels telling maps apart
    live: np.ndarray  # (K,) bool
    positions_m: np.ndarray  # (K, 3) camera centres
    axes: np.ndarray  # (K, 3) optical axes (unit)

    @classmethod
    def of(cls, node_ids: Sequence[int], map_ids: Sequence[int], live: Sequence[bool],
           T_global_cam: Iterable[np.ndarray]) -> HeldViews:  # fmt: skip
        T = np.asarray(list(T_global_cam), float).reshape(-1, 4, 4)
        return cls(np.asarray(node_ids, np.int64).reshape(-1), np.asarray(map_ids, np.int64).reshape(-1),
                   np.asarray(live, bool).reshape(-1), T[:, :3, 3].copy(), T[:, :3, 2].copy())  # fmt: skip

    def __len__(self) -> int:
        return int(self.node_ids.shape[0])


def redundant(views: HeldViews, spacing_m: float, spacing_deg: float, thin_maps: Iterable[int] = (),
              thin_factor: float = 2.0) -> list[int]:
    """The nodes of ended maps whose view (camera within ``spacing_m``, optical axis within ``spacing_deg``: the
    axis alone, as a view turned about it sees the same points) a kept node of another map holds. Live maps' nodes
    are all kept; ended maps' are taken newest first (larger id), so each view stays with its newest map and no two
    nodes give up each other's. The views of ``thin_maps`` (ended maps down to a few keyframes, each costing a
    map's nodes and edges) count as held within ``thin_factor`` times both spacings: laps of one walk leave each
    old map the views in the gaps between the newer maps' keyframes, and those gaps are narrower than that."""
    order = np.lexsort((-views.node_ids, ~views.live))  # live first, then the newest
    kept = np.zeros(len(views), bool)
    out: list[int] = []
    thin = np.isin(views.map_ids, np.fromiter(thin_maps, np.int64))
    for i in order.tolist():
        if views.live[i]:
            kept[i] = True
            continue
        factor = thin_factor if thin[i] else 1.0
        cos_max = np.cos(np.radians(min(factor * spacing_deg, 90.0)))
        near = kept & (np.sum((views.positions_m - views.positions_m[i]) ** 2, axis=1) < (factor * spacing_m) ** 2)
        near &= (views.axes @ views.axes[i] > cos_max) & (views.map_ids != views.map_ids[i])
        if near.any():
            out.append(int(views.node_ids[i]))
        else:
            kept[i] = True
    return out

"""A device's recent engine poses: what ties its engines together and places an anchor at one of its frames.

Pure (numpy): no bus, no threads. Every engine of a device poses the same body at the same frames, each in its
own local frame; two engines' poses of one frame give the transform between their frames,
T_local(a)_local(b) = T_local(a)_body(k) T_local(b)_body(k)^-1. ``DevicePoses`` keeps the last few seconds of
poses per frame and map, and ``tie`` averages that transform over the frames both maps posed lately (the
rotations' mean on the tangent space, the translations' mean), with the spread as its uncertainty.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import invert_transform, make_transform, so3_exp, so3_log
from arcoord.globalmap.store import MapKey


@dataclass(frozen=True, eq=False)
class PoseRecord:
    T_local_body: np.ndarray
    metric: bool
    gravity_aligned: bool


@dataclass(frozen=True, eq=False)
class Tie:
    """T_local(a)_local(b) from ``frames`` shared frames, newest ``frame_seq``, with its 1-sigma spread."""

    T_a_b: np.ndarray
    frames: int
    frame_seq: int
    sigma_m: float
    sigma_deg: float


class DevicePoses:
    """The last ``frames_kept`` frames' poses of one device, by frame and map."""

    def __init__(self, frames_kept: int = 300):
        self.frames_kept = int(frames_kept)
        self._frames: OrderedDict[int, dict[MapKey, PoseRecord]] = OrderedDict()

    def add(self, frame_seq: int, key: MapKey, T_local_body: np.ndarray, metric: bool, gravity_aligned: bool) -> None:
        frame = self._frames.get(frame_seq)
        if frame is None:
            frame = self._frames[frame_seq] = {}
            if len(self._frames) > 1 and frame_seq < next(reversed(self._frames)):
                self._frames = OrderedDict(sorted(self._frames.items()))  # late arrivals keep frame order
        frame[key] = PoseRecord(np.array(T_local_body, float), bool(metric), bool(gravity_aligned))
        while len(self._frames) > self.frames_kept:
            self._frames.popitem(last=False)

    def at(self, frame_seq: int) -> dict[MapKey, PoseRecord]:
        """Every map's pose of one frame ({} when it is not held)."""
        return dict(self._frames.get(int(frame_seq), {}))

    def newest_frame(self) -> int | None:
        return next(reversed(self._frames)) if self._frames else None

    def tie(self, a: MapKey, b: MapKey, max_frames: int = 15, min_frames: int = 3) -> Tie | None:
        """T_local(a)_local(b) over the newest ``max_frames`` frames both posed (metric in both); None with fewer
        than ``min_frames``."""
        samples: list[tuple[int, np.ndarray]] = []
        for frame_seq in reversed(self._frames):
            poses = self._frames[frame_seq]
            pa, pb = poses.get(a), poses.get(b)
            if pa is None or pb is None or not (pa.metric and pb.metric):
                continue
            samples.append((frame_seq, pa.T_local_body @ invert_transform(pb.T_local_body)))
            if len(samples) >= max_frames:
                break
        if len(samples) < min_frames:
            return None
        transforms = np.array([T for _, T in samples])
        R0 = transforms[0, :3, :3]
        omegas = np.array([so3_log(R0.T @ T[:3, :3]) for T in transforms])
        R = R0 @ so3_exp(omegas.mean(axis=0))
        t = transforms[:, :3, 3].mean(axis=0)
        spread_m = float(np.sqrt(np.mean(np.sum((transforms[:, :3, 3] - t) ** 2, axis=1))))
        spread_deg = float(np.degrees(np.sqrt(np.mean(np.sum((omegas - omegas.mean(axis=0)) ** 2, axis=1)))))
        return Tie(make_transform(R, t), len(samples), samples[0][0], spread_m, spread_deg)

    def maps(self) -> set[MapKey]:
        """Every map with a pose held."""
        return {key for poses in self._frames.values() for key in poses}

"""Following the engine predicted best without jumps: hysteresis, a minimum dwell, chained relative motion.

Pure numpy. Per frame the ``Switcher`` gets each engine's predicted error and pose and says which
engine the output follows and what the output pose is. The output lives in its own local frame (the
first followed engine's): each frame it moves by the followed engine's own motion since the last
frame (``T_out_k = T_out_{k-1} T_e,{k-1}^-1 T_e,k``), so a switch changes where the motion comes from,
never where the output is (the paper's SIA jumped at every switch, and lost on RPE for it). A switch
needs the other engine predicted better by the ``hysteresis`` factor and the current one followed for
``min_dwell_frames``, unless the current one cannot give its motion (lost, gone, a new epoch): then
the best engine that can is taken at once. With none, the output holds its last pose (invalid).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import invert_transform


@dataclass(frozen=True)
class SwitchSettings:
    hysteresis: float = 0.8  # another engine must be predicted under this share of the current one's error
    min_dwell_frames: int = 10  # frames followed before a switch for accuracy alone


@dataclass(frozen=True, eq=False)
class EnginePoseIn:
    """One engine's answer for this frame, as the switcher reads it."""

    T_local_body: np.ndarray | None  # None: no valid pose
    epoch: int
    metric: bool = True


@dataclass(frozen=True, eq=False)
class SwitchOutput:
    source: str | None  # the engine followed (None: none could move the output)
    T_out_body: np.ndarray | None  # the output pose in the output's frame (None until a first pose)
    valid: bool
    predicted_error_m: float  # the followed engine's predicted error (nan when none)
    switched: bool


class Switcher:
    """Frame by frame: the engine to follow and the output pose, continuous across switches."""

    def __init__(self, settings: SwitchSettings = SwitchSettings()):
        self.settings = settings
        self.source: str | None = None
        self.dwell = 0
        self.T_out: np.ndarray | None = None
        self._last: dict[str, EnginePoseIn] = {}
        self.switches = 0

    def _motion(self, engine: str, now: EnginePoseIn) -> np.ndarray | None:
        """The engine's own motion since the last frame (None: it has no two poses in one epoch)."""
        before = self._last.get(engine)
        if before is None or before.T_local_body is None or now.T_local_body is None or before.epoch != now.epoch:
            return None
        return invert_transform(before.T_local_body) @ now.T_local_body

    def step(self, predicted_m: Mapping[str, float], poses: Mapping[str, EnginePoseIn]) -> SwitchOutput:
        s = self.settings
        motions = {e: self._motion(e, p) for e, p in poses.items()}
        movable = [e for e, m in motions.items() if m is not None]

        def error(e: str) -> float:
            value = predicted_m.get(e, np.inf)
            return float(value) if np.isfinite(value) else np.inf

        switched = False
        if self.T_out is None:  # the first pose: the output's frame is the best valid engine's
            valid = [e for e, p in poses.items() if p.T_local_body is not None]
            if valid:
                self.source = min(valid, key=error)
                self.T_out = np.array(poses[self.source].T_local_body, float)
                self.dwell = 1
            self._last = dict(poses)
            return SwitchOutput(self.source, self.T_out, self.T_out is not None,
                                error(self.source) if self.source else np.nan, False)  # fmt: skip
        if self.source not in movable:  # fall back at once
            candidate = min(movable, key=error) if movable else None
            switched = candidate is not None and candidate != self.source
            self.source = candidate
            self.dwell = 0
        elif movable:
            best = min(movable, key=error)
            if (best != self.source and self.dwell >= s.min_dwell_frames
                    and error(best) < s.hysteresis * error(self.source)):  # fmt: skip
                self.source, self.dwell, switched = best, 0, True
        valid = self.source is not None
        if valid:
            self.T_out = self.T_out @ motions[self.source]
            self.dwell += 1
        self.switches += int(switched)
        self._last = dict(poses)
        return SwitchOutput(self.source, self.T_out, valid, error(self.source) if valid else np.nan, switched)

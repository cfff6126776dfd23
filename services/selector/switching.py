"""Following the engine predicted best without jumps: hysteresis, a minimum dwell, chained relative motion.

Pure numpy. Per frame the ``Switcher`` gets each engine's predicted error and pose and says which
engine the output follows and what the output pose is. The output lives in its own local frame (the
first followed engine's): each frame it moves by the followed engine's own motion since the last
frame (``T_out_k = T_out_{k-1} T_e,{k-1}^-1 T_e,k``), so a switch changes where the motion comes from,
never where the output is (the paper's SIA jumped at every switch, and lost on RPE for it). A switch
needs the other engine predicted better by the ``hysteresis`` factor and the current one followed for
``min_dwell_frames``, unless the current one cannot give its motion (lost, gone, a new epoch): then
the best engine that can is taken at once. With none, the output holds its last pose (invalid).

With ``fuse``, the output's step is the weighted mean of the steps of every engine that answered the
same frame (weights 1 / (predicted error + 1 mm)^2; rotation averaged in the followed engine's tangent
space), leaving out a step more than ``fuse_gate_m`` from the followed engine's (a relocalisation or
loop-closure jump is never averaged in). Offline on the held-out suite, vio with ORB-SLAM3 mono-inertial:
with ideal weights (the actual errors) the mean ATE was 0.88 x the best single engine's, the most fusion
gives these engines; with the learned model's weights 1.4 x (room2 better, the others worse): off by default.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import invert_transform, so3_exp, so3_log


@dataclass(frozen=True)
class SwitchSettings:
    hysteresis: float = 0.8  # another engine must be predicted under this share of the current one's error
    min_dwell_frames: int = 10  # frames followed before a switch for accuracy alone
    fuse: bool = False  # average the steps of the engines that answered the frame (see the module docstring)
    fuse_gate_m: float = 0.01  # a step further than this from the followed engine's is left out


@dataclass(frozen=True, eq=False)
class EnginePoseIn:
    """One engine's answer for frame ``frame_seq``, as the switcher reads it."""

    T_local_body: np.ndarray | None  # None: no valid (metric) pose
    epoch: int
    frame_seq: int


@dataclass(frozen=True, eq=False)
class SwitchOutput:
    source: str | None  # the engine followed (None: none could move the output)
    T_out_body: np.ndarray | None  # the output pose in the output's frame (None until a first pose)
    valid: bool
    predicted_error_m: float  # the followed engine's predicted error (nan when none)
    switched: bool
    ready: bool = True  # the output stands at a new frame (False: waiting for the followed engine's next answer)


class Switcher:
    """Frame by frame: the engine to follow and the output pose, continuous across switches.

    Engines answer asynchronously (a slow one lags), so every answer is recorded (``observe``) and the
    output moves by an engine's motion from the frame the output stands at to the engine's newest frame:
    exact whichever engine answered when.
    """

    def __init__(self, settings: SwitchSettings = SwitchSettings(), history_frames: int = 64):
        self.settings = settings
        self.source: str | None = None
        self.dwell = 0
        self.T_out: np.ndarray | None = None
        self.out_frame = -1  # the frame whose pose the output holds
        self.history_frames = int(history_frames)
        self._history: dict[str, dict[int, EnginePoseIn]] = {}
        self.switches = 0

    def observe(self, engine: str, pose: EnginePoseIn) -> None:
        frames = self._history.setdefault(engine, {})
        frames[pose.frame_seq] = pose
        for old in [f for f in frames if f < pose.frame_seq - self.history_frames]:
            del frames[old]

    def _reachable(self, engine: str, now: EnginePoseIn) -> bool:
        """Whether the engine can carry the output: a pose at the output's frame in the epoch of its newest."""
        if now.T_local_body is None or now.frame_seq < self.out_frame:
            return False
        before = self._history.get(engine, {}).get(self.out_frame)
        return before is not None and before.T_local_body is not None and before.epoch == now.epoch

    def step(self, predicted_m: Mapping[str, float], poses: Mapping[str, EnginePoseIn]) -> SwitchOutput:
        """Decide with each engine's newest answer ``poses`` (also recorded) and its predicted error.

        ``ready`` is False when the engine followed (after a switch to a slower one, say) has no answer
        newer than the output's frame yet: nothing moved, the next answer of that engine decides.
        """
        s = self.settings
        for engine, pose in poses.items():
            self.observe(engine, pose)

        def error(e: str) -> float:
            value = predicted_m.get(e, np.inf)
            return float(value) if np.isfinite(value) else np.inf

        if self.T_out is None:  # the first pose: the output's frame is the best valid engine's
            valid = [e for e, p in poses.items() if p.T_local_body is not None]
            if valid:
                self.source = min(valid, key=error)
                self.T_out = np.array(poses[self.source].T_local_body, float)
                self.out_frame = poses[self.source].frame_seq
                self.dwell = 1
            ok = self.T_out is not None  # no engine has a pose yet: the output is invalid at this frame, not waiting
            return SwitchOutput(self.source, self.T_out, ok, error(self.source) if ok else np.nan, False, True)
        reach = [e for e, p in poses.items() if self._reachable(e, p)]
        switched = False
        if self.source not in reach:  # lost, gone, a new epoch: leave it at once
            candidate = min(reach, key=error) if reach else None
            switched = candidate is not None and self.source is not None and candidate != self.source
            if candidate is not None or self.source is not None:
                self.dwell = 0
            self.source = candidate
        elif reach:
            best = min(reach, key=error)
            if (best != self.source and self.dwell >= s.min_dwell_frames
                    and error(best) < s.hysteresis * error(self.source)):  # fmt: skip
                self.source, self.dwell, switched = best, 0, True
        self.switches += int(switched)
        if self.source is None:
            return SwitchOutput(None, self.T_out, False, np.nan, switched, True)
        now = poses[self.source]
        if now.frame_seq <= self.out_frame:  # the engine followed has nothing newer yet
            return SwitchOutput(self.source, self.T_out, True, error(self.source), switched, False)
        step = self._step(self.source, now)
        source = self.source
        if s.fuse:
            step, fused = self._fused(step, now.frame_seq, error)
            source = "fused" if fused > 1 else self.source
        self.T_out = self.T_out @ step
        self.out_frame = now.frame_seq
        self.dwell += 1
        return SwitchOutput(source, self.T_out, True, error(self.source), switched, True)

    def _step(self, engine: str, now: EnginePoseIn) -> np.ndarray:
        """The engine's motion from the output's frame to ``now`` (reachable: checked by the caller)."""
        before = self._history[engine][self.out_frame]
        return invert_transform(before.T_local_body) @ now.T_local_body

    def _fused(self, own: np.ndarray, frame: int, error) -> tuple[np.ndarray, int]:
        """The weighted mean of ``own`` (the followed engine's step) and the others' agreeing steps to ``frame``."""
        steps, weights = [own], [1.0 / (min(error(self.source), 1.0) + 1e-3) ** 2]
        for engine, frames in self._history.items():
            answer = frames.get(frame)
            if engine == self.source or answer is None or not self._reachable(engine, answer):
                continue
            step = self._step(engine, answer)
            if np.linalg.norm(step[:3, 3] - own[:3, 3]) <= self.settings.fuse_gate_m and np.isfinite(error(engine)):
                steps.append(step)
                weights.append(1.0 / (min(error(engine), 1.0) + 1e-3) ** 2)
        if len(steps) == 1:
            return own, 1
        w = np.array(weights) / np.sum(weights)
        R0 = own[:3, :3]
        out = np.eye(4)
        out[:3, :3] = R0 @ so3_exp(sum(wi * so3_log(R0.T @ st[:3, :3]) for wi, st in zip(w, steps)))
        out[:3, 3] = sum(wi * st[:3, 3] for wi, st in zip(w, steps))
        return out, len(steps)

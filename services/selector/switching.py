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

Following one engine's motion keeps that engine's drift. With ``anchor`` (on by default; ``Anchor``) the
output's position is also pulled, slowly, toward the engines' consensus: each engine aligned onto the
output, weighed by its error variance as the engines' disagreements estimate it. The shipped models
follow vio throughout the suite; against vio's mean SE3 ATE, RPE over 10 frames 0.99-1.00 x and the
largest jump the same throughout: offline (raw images), three engines (vio, ORB-SLAM3 mono-inertial,
direct) 0.84 x on the five held-out sequences and 0.81 x on all nine, two (vio, ORB-SLAM3) 0.97 x and
0.93 x (equal weights are all the disagreement of two can give); through the stack (H.264 at 3.5
Mbit/s, where ORB-SLAM3 restarts often and differs from run to run) three engines 0.90-0.98 x held out
and 0.95-0.96 x on all nine.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import invert_transform, rotation_fitting, so3_exp, so3_log


@dataclass(frozen=True)
class SwitchSettings:
    hysteresis: float = 0.8  # another engine must be predicted under this share of the current one's error
    min_dwell_frames: int = 10  # frames followed before a switch for accuracy alone
    fuse: bool = False  # average the steps of the engines that answered the frame (see the module docstring)
    fuse_gate_m: float = 0.01  # a step further than this from the followed engine's is left out
    anchor: bool = True  # pull the output's position toward the engines' consensus (see the module docstring)
    anchor_gain: float = 0.01  # the share of the way to the consensus the output is pulled a frame
    anchor_rate_m: float = 0.0005  # and at most this far a frame
    anchor_min_frames: int = 90  # frames of an engine's epoch paired with the output before it pulls
    anchor_min_spread_m: float = 0.05  # and the spread of its positions (RMS about their mean) that needs
    anchor_gate_m: float = 0.05  # an engine further than this from the output (its map broke, say) does not pull
    anchor_memory_frames: float = 100.0  # the time constant of the engines' disagreement averages
    anchor_floor_m: float = 0.001  # weights 1 / (error variance + this^2)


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


def _forget_before(by_frame: dict[int, object], frame: int) -> None:
    """Drop the entries of frames before ``frame`` from a dict filled in increasing frame order (oldest first)."""
    while by_frame:
        oldest = next(iter(by_frame))
        if oldest >= frame:
            return
        del by_frame[oldest]


class _Alignment:
    """A least-squares rotation and translation of one engine epoch's positions onto the output's, from running sums.

    Umeyama's solution (no scale: both are metric) from the pairs' sums, so adding a pair and solving cost the
    same however long the epoch has run. One pair among many moves the fit little: it is solved again only
    every ``RESOLVE_PAIRS`` pairs (the SVD was most of the anchor's cost).
    """

    RESOLVE_PAIRS = 3

    def __init__(self):
        self.n = 0
        self._solved: tuple[int, tuple[np.ndarray, np.ndarray, float]] | None = None
        self.sum_x = np.zeros(3)
        self.sum_y = np.zeros(3)
        self.sum_yx = np.zeros((3, 3))
        self.sum_xx = 0.0

    def add(self, x_m: np.ndarray, y_m: np.ndarray) -> None:
        self.n += 1
        self.sum_x += x_m
        self.sum_y += y_m
        self.sum_yx += np.outer(y_m, x_m)
        self.sum_xx += float(x_m @ x_m)

    def solve(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(R_out_engine, t_out_engine_m, spread_m): the fit, and the RMS of the engine's positions about their mean."""
        if self._solved is None or self.n - self._solved[0] >= self.RESOLVE_PAIRS:
            self._solved = (self.n, self._solve())
        return self._solved[1]

    def _solve(self) -> tuple[np.ndarray, np.ndarray, float]:
        mean_x, mean_y = self.sum_x / self.n, self.sum_y / self.n
        R, _ = rotation_fitting(self.sum_yx / self.n - np.outer(mean_y, mean_x))
        var_x = max(self.sum_xx / self.n - float(mean_x @ mean_x), 0.0)
        return R, mean_y - R @ mean_x, float(np.sqrt(var_x))


class Anchor:
    """The pull of the output's position toward where the engines, aligned onto it, put the body.

    Each engine epoch's positions are aligned onto the output's at the same frames (``_Alignment``, over the
    whole epoch); each engine's offset is its aligned position minus the output's at its newest paired
    frame. The output is pulled by ``anchor_gain`` of the weighted mean offset a frame, at most
    ``anchor_rate_m``: its local motion comes from the followed engine, where it stands, slowly, from all.

    The weights are the inverse error variances of the engines, estimated from how far they disagree (the
    three-cornered hat of clock metrology): with independent errors the mean squared distance of engines i
    and j is v_i + v_j, so three engines give each one's variance, v_i = (D_ij + D_ik - D_jk) / 2 (averaged
    over the pairs of others with more). With fewer than three engines pulling, each keeps its last
    estimate (an engine never estimated weighs as one of a metre's error). Estimates are per map epoch: an
    engine that restarted has a new map, as good or bad as it will turn out, and is estimated afresh (on
    the suite through the stack, where ORB-SLAM3 restarts 6-30 times a sequence, this took the held-out
    ATE of one run from 0.91 to 0.90 x vio's and its training sequences' from 1.00 to 0.94 x). Weighing by
    how well an engine fits the output instead favours whichever engine the output follows, which then
    never moves.
    """

    def __init__(self, settings: SwitchSettings):
        self.settings = settings
        self._alignments: dict[str, tuple[int, _Alignment]] = {}  # per engine: its newest epoch's
        self._paired: dict[str, int] = {}  # per engine: the newest frame paired (or seen without a pose)
        self._newest: dict[str, tuple[int, np.ndarray]] = {}  # per engine: the frame and position last paired
        # per pair of (engine, epoch): their mean squared distance (moving); per (engine, epoch): its error variance
        self._disagreement_m2: dict[tuple[tuple[str, int], tuple[str, int]], float] = {}
        self._variance_m2: dict[tuple[str, int], float] = {}

    def pull(self, history: Mapping[str, Mapping[int, EnginePoseIn]], out_m: Mapping[int, np.ndarray]) -> np.ndarray:
        """The correction (3,) to add to the output's newest position, after pairing the engines' answers in
        ``history`` with the output's positions ``out_m`` (by frame; both hold only recent frames)."""
        s = self.settings
        offsets: dict[tuple[str, int], np.ndarray] = {}  # by (engine, epoch)
        for engine, frames in history.items():
            self._pair(engine, frames, out_m)
            frame, x_m = self._newest.get(engine, (None, None))
            if frame not in out_m:  # nothing paired lately: the engine is lost, lagging or gone
                continue
            alignment = self._alignments[engine][1]
            if alignment.n < s.anchor_min_frames:
                continue
            R, t, spread_m = alignment.solve()
            offset = R @ x_m + t - out_m[frame]
            if np.linalg.norm(offset) > s.anchor_gate_m:  # its map broke, or the output's: aligned afresh
                self._alignments[engine] = (self._alignments[engine][0], _Alignment())
            elif spread_m >= s.anchor_min_spread_m:
                offsets[(engine, self._alignments[engine][0])] = offset
        if not offsets:
            return np.zeros(3)
        variances = self._variances(offsets)
        weights = np.array([1.0 / (variances[e] + s.anchor_floor_m**2) for e in offsets])
        pull = (s.anchor_gain / weights.sum()) * (weights @ np.array(list(offsets.values())))
        size = float(np.sqrt(pull @ pull))
        return pull if size <= s.anchor_rate_m else pull * (s.anchor_rate_m / size)

    def _pair(self, engine: str, frames: Mapping[int, EnginePoseIn], out_m: Mapping[int, np.ndarray]) -> None:
        """Add the engine's answers newer than its last paired frame, at frames the output stood at, to its epoch's
        alignment (a new epoch: a new map in a new frame, aligned afresh)."""
        first, last = next(iter(out_m)), next(reversed(out_m))  # out_m holds frames in increasing order
        for frame in range(max(self._paired.get(engine, -1) + 1, first), last + 1):
            answer = frames.get(frame)
            if answer is None or frame not in out_m:
                continue
            self._paired[engine] = frame
            if answer.T_local_body is None:
                continue
            epoch, alignment = self._alignments.get(engine, (None, None))
            if alignment is None or epoch != answer.epoch:
                alignment = _Alignment()
                self._alignments[engine] = (answer.epoch, alignment)
                self._variance_m2.pop((engine, epoch), None)  # the old map's estimates go with it
                for pair in [p for p in self._disagreement_m2 if (engine, epoch) in p]:
                    del self._disagreement_m2[pair]
            alignment.add(answer.T_local_body[:3, 3], out_m[frame])
            self._newest[engine] = (frame, answer.T_local_body[:3, 3])

    def _variances(self, offsets: Mapping[tuple[str, int], np.ndarray]) -> dict[tuple[str, int], float]:
        """Each pulling (engine, epoch)'s error variance (m^2), from the moving mean squared disagreements."""
        a = 1.0 / self.settings.anchor_memory_frames
        engines = sorted(offsets)
        D = self._disagreement_m2
        for i, e in enumerate(engines):
            for f in engines[i + 1 :]:
                d = offsets[e] - offsets[f]
                d2 = float(d @ d)
                old = D.get((e, f))
                D[(e, f)] = d2 if old is None else (1.0 - a) * old + a * d2
        if len(engines) >= 3:

            def between(x, y):
                return D[(x, y) if x < y else (y, x)]

            for e in engines:
                others = [f for f in engines if f != e]
                hats = [between(e, j) + between(e, k) - between(j, k)
                        for n, j in enumerate(others) for k in others[n + 1:]]  # fmt: skip
                self._variance_m2[e] = max(sum(hats) / (2.0 * len(hats)), 0.0)
        return {e: self._variance_m2.get(e, 1.0) for e in engines}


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
        self._anchor = Anchor(settings) if settings.anchor else None
        self._out_m: dict[int, np.ndarray] = {}  # the output's recent positions by frame (for the anchor)

    def observe(self, engine: str, pose: EnginePoseIn) -> None:
        frames = self._history.setdefault(engine, {})
        frames[pose.frame_seq] = pose
        _forget_before(frames, pose.frame_seq - self.history_frames)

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
                self._anchored()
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
        self._anchored()
        self.dwell += 1
        return SwitchOutput(source, self.T_out, True, error(self.source), switched, True)

    def _anchored(self) -> None:
        """With ``anchor``: record the output's position at its new frame and pull it toward the engines' consensus."""
        if self._anchor is None:
            return
        self._out_m[self.out_frame] = self.T_out[:3, 3].copy()
        _forget_before(self._out_m, self.out_frame - self.history_frames)
        self.T_out[:3, 3] += self._anchor.pull(self._history, self._out_m)
        self._out_m[self.out_frame] = self.T_out[:3, 3].copy()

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

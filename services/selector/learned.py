"""The learned selection policy: the error model's predictions per frame, the switcher's continuous pose.

No bus, no threads (``SelectorModule`` calls it under its lock). One decision per frame, taken when the
followed engine's pose of that frame arrives, so the selector never waits for a slower engine; if the
followed engine falls ``max_lag_frames`` behind (slow, crashed, gone), the next pose of any engine
decides instead and the switcher leaves it. The frame's feature row is built from its metadata (blur,
IMU since the last frame) and every engine's latest estimate; the predicted error of the followed
engine goes out as the SelectedPose's ``predicted_error_m``, the confidence an app can read. The
output's local frame is the switcher's (the first followed engine's), continuous across switches.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from collections.abc import Mapping

import numpy as np

from arcoord.selector.features import EngineSample, FeatureBuilder
from arcoord.selector.model import ErrorModel
from arcoord.selector.select import EngineEstimate, FrameFeatures, Selection, SelectionPolicy
from arcoord.selector.switching import EnginePoseIn, Switcher, SwitchSettings

_FRAMES_KEPT = 64  # frame parts computed ahead of their poses
OUT_FRAME = "switcher"  # the switcher's output frame: one for the policy's life, continuous across switches


def engine_sample(e: EngineEstimate) -> EngineSample:
    return EngineSample(e.state, e.metric, e.map_epoch, e.tracked_features, e.inliers, e.residual_px, e.processing_ms)


def pose_in(e: EngineEstimate) -> EnginePoseIn:
    """The switcher's view of an estimate: only metric poses move the output (a metric output stays metric)."""
    return EnginePoseIn(e.T_local_body if e.pose_valid and e.metric else None, e.map_epoch, e.frame_seq)


class LearnedPolicy(SelectionPolicy):
    """Follow the engine the model predicts best (``switching.Switcher``), one decision per frame."""

    def __init__(self, model: ErrorModel, switch: SwitchSettings = SwitchSettings(), max_lag_frames: int = 15):
        self.model = model
        self.engines = model.engines
        self.builder = FeatureBuilder(model.schema)
        self.switcher = Switcher(switch)
        self.max_lag_frames = int(max_lag_frames)
        self._decided = -1
        self._imu_until_ns = -1
        self._rows: deque[np.ndarray] = deque(maxlen=max(model.settings.sequence_frames, 1))
        self._frame_parts: OrderedDict[int, tuple[int, np.ndarray]] = OrderedDict()  # seq -> (stamp_ns, part)
        self.last_predicted_m: dict[str, float] = {}

    def observe_frame(self, features: FrameFeatures) -> None:
        """Add the frame's IMU and compute its row's frame part (blur, IMU window) before its poses come."""
        if features.frame_seq in self._frame_parts:
            return
        fresh = features.imu_stamps_ns > self._imu_until_ns
        if np.any(fresh):
            self.builder.add_imu(features.imu_stamps_ns[fresh], features.gyro_rad_s[fresh], features.accel_m_s2[fresh])
            self._imu_until_ns = int(features.imu_stamps_ns[fresh].max())
        if features.capture_stamp_ns <= 0:  # no stamp of its own: the part waits for a pose's
            return
        stamp_ns = int(features.capture_stamp_ns)
        part = self.builder.frame_part(stamp_ns, features.blur_laplacian_var)
        self._frame_parts[features.frame_seq] = (stamp_ns, part)
        while len(self._frame_parts) > _FRAMES_KEPT:
            self._frame_parts.popitem(last=False)

    def _deciding(self, latest: Mapping[str, EngineEstimate], arrived: EngineEstimate) -> bool:
        if arrived.frame_seq <= self._decided:
            return False
        followed = self.switcher.source
        if followed is None or arrived.engine == followed:
            return True
        mine = latest.get(followed)
        return mine is None or mine.frame_seq + self.max_lag_frames < arrived.frame_seq

    def select(self, latest, arrived, features: FrameFeatures | None = None):
        if arrived.engine not in self.engines:
            return None
        self.switcher.observe(arrived.engine, pose_in(arrived))  # every answer: the chaining needs them all
        if not self._deciding(latest, arrived):
            return None
        recent = {e: est for e, est in latest.items()
                  if e in self.engines and est.frame_seq + self.max_lag_frames >= arrived.frame_seq}  # fmt: skip
        if features is not None:
            self.observe_frame(features)  # nothing to do if the metadata came first, as it usually does
        frame = self._frame_parts.get(arrived.frame_seq)
        if frame is None:  # no metadata of the frame (yet: no blur) or none with a stamp: the pose's stamp
            blur = 0.0 if features is None else features.blur_laplacian_var
            frame = (int(arrived.capture_stamp_ns), self.builder.frame_part(int(arrived.capture_stamp_ns), blur))
        stamp_ns, frame_part = frame
        row = self.builder.complete(frame_part, stamp_ns, {e: engine_sample(est) for e, est in recent.items()})
        self._rows.append(row)
        if self.model.settings.kind == "lstm":
            window = list(self._rows)
            window = [window[0]] * (self._rows.maxlen - len(window)) + window
            predicted = self.model.predict_m(np.array(window)[None])[0]
        else:
            predicted = self.model.predict_m(row[None])[0]
        self.last_predicted_m = dict(zip(self.engines, (float(p) for p in predicted)))
        poses = {e: pose_in(est) for e, est in recent.items()}
        out = self.switcher.step(self.last_predicted_m, poses)
        if not out.ready:  # switched to an engine whose answer for this frame is still to come: it decides
            return None
        self._decided = out_frame = self.switcher.out_frame if out.valid else arrived.frame_seq
        error = out.predicted_error_m if np.isfinite(out.predicted_error_m) else 0.0
        return Selection(
            source=out.source or arrived.engine,
            frame_seq=out_frame,
            pose_valid=out.valid,
            T_local_body=out.T_out_body,
            predicted_error_m=float(error),
            metric=out.valid,
            out_frame=OUT_FRAME,
        )

"""Training data of the learned selector: each engine's per-frame output over a sequence, as rows and targets.

Pure numpy. An ``EngineTrack`` is what one engine answered for every frame of one recording (pose,
state, epoch, health, time): what the training command caches after running the engine offline and
what the benchmark saves. ``sequence_rows`` replays a recording's frames through a ``FeatureBuilder``
as the runtime would (the IMU up to each frame, each engine's answer for it); ``sequence_targets``
scores each engine's next ``horizon`` frames against ground truth. Sequences are kept whole: a
split is by recording, never by frame (neighbouring frames would leak between the sets).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from arcoord.common.trajectory import Trajectory
from arcoord.selector.features import EngineSample, FeatureBuilder, FeatureSchema, future_rpe_m
from arcoord.selector.model import ModelError


@dataclass(frozen=True, eq=False)
class EngineTrack:
    """One engine's answer to every frame of one recording (arrays of length N, NaN/-1/"" where none came)."""

    engine: str
    stamps_ns: np.ndarray  # (N,) int64, the frames' capture stamps
    valid: np.ndarray  # (N,) bool
    T_local_body: np.ndarray  # (N, 4, 4)
    metric: np.ndarray  # (N,) bool
    epochs: np.ndarray  # (N,) int64
    states: np.ndarray  # (N,) str
    tracked_features: np.ndarray  # (N,) int64
    inliers: np.ndarray  # (N,) int64
    residual: np.ndarray  # (N,) float
    processing_ms: np.ndarray  # (N,) float

    def __post_init__(self):
        n = len(self.stamps_ns)
        for f in fields(self):
            if f.name != "engine" and len(getattr(self, f.name)) != n:
                raise ModelError(f"engine track {self.engine}: {f.name} has {len(getattr(self, f.name))} rows, not {n}")

    @classmethod
    def from_outputs(cls, engine: str, stamps_ns, outputs, processing_ms) -> EngineTrack:
        """From ``EngineOutput``s (one per frame, as ``run_offline`` returns them)."""
        T = np.full((len(outputs), 4, 4), np.nan)
        for i, o in enumerate(outputs):
            if o.pose_valid:
                T[i] = o.T_local_body
        return cls(
            engine, np.asarray(stamps_ns, np.int64), np.array([o.pose_valid for o in outputs], bool), T,
            np.array([o.pose_valid and o.metric for o in outputs], bool),
            np.array([o.map_epoch for o in outputs], np.int64), np.array([o.state for o in outputs], str),
            np.array([o.health.tracked_features for o in outputs], np.int64),
            np.array([o.health.inliers for o in outputs], np.int64),
            np.array([o.health.residual_px for o in outputs], float), np.asarray(processing_ms, float),
        )  # fmt: skip

    def save(self, path: str | Path) -> None:
        np.savez_compressed(Path(path), engine=np.array(self.engine),
                            **{f.name: getattr(self, f.name) for f in fields(self) if f.name != "engine"})  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> EngineTrack:
        try:
            with np.load(Path(path), allow_pickle=False) as data:
                return cls(str(data["engine"]), *(data[f.name] for f in fields(cls) if f.name != "engine"))
        except (OSError, KeyError, ValueError) as exc:
            raise ModelError(f"cannot read the engine track {path}: {exc}") from exc

    def sample(self, i: int) -> EngineSample | None:
        """Frame i's answer as the features read it (None if the engine answered nothing)."""
        if not self.states[i]:
            return None
        return EngineSample(str(self.states[i]), bool(self.metric[i]), int(self.epochs[i]),
                            int(self.tracked_features[i]), int(self.inliers[i]), float(self.residual[i]),
                            float(self.processing_ms[i]))  # fmt: skip


def sequence_rows(schema: FeatureSchema, stamps_ns: np.ndarray, blur: np.ndarray, imu_stamps_ns: np.ndarray,
                  gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                  tracks: dict[str, EngineTrack]) -> np.ndarray:  # fmt: skip
    """(N, F) feature rows of one recording's frames, built frame by frame as the runtime builds them."""
    stamps = np.asarray(stamps_ns, np.int64)
    for name in schema.engines:
        track = tracks.get(name)
        if track is None:
            raise ModelError(f"no track of engine {name} for this recording")
        if not np.array_equal(track.stamps_ns, stamps):
            raise ModelError(f"engine {name}'s track has other frames than the recording")
    builder = FeatureBuilder(schema)
    imu_t = np.asarray(imu_stamps_ns, np.int64)
    cuts = np.searchsorted(imu_t, stamps, side="right")  # IMU samples up to and including each frame
    rows = np.empty((len(stamps), schema.size))
    last = 0
    for i, t in enumerate(stamps):
        builder.add_imu(imu_t[last : cuts[i]], gyro_rad_s[last : cuts[i]], accel_m_s2[last : cuts[i]])
        last = cuts[i]
        rows[i] = builder.row(int(t), float(blur[i]), {name: tracks[name].sample(i) for name in schema.engines})
    return rows


def sequence_targets(gt: Trajectory, tracks: dict[str, EngineTrack], engines: tuple[str, ...],
                     horizon: int = 10) -> np.ndarray:  # fmt: skip
    """(N, E) each engine's translational RPE over the next ``horizon`` frames (m; NaN: not scored)."""
    return np.column_stack([
        future_rpe_m(gt, t.stamps_ns, t.T_local_body, t.valid, t.metric, t.epochs, horizon)
        for t in (tracks[e] for e in engines)
    ])  # fmt: skip

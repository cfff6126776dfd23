"""The learned selector's inputs and targets: per-frame features from pixel-free metadata, future RPE per engine.

Pure numpy. A feature row of one frame is the frame's part (blur, IMU statistics over the last
``imu_window_s``) followed by one block per engine of the schema (state, health, time since it started
tracking in its epoch, processing time). The schema is versioned and stored with a model: a model is
only ever fed rows of the schema it was trained on (``FeatureSchema.check``). The target of an engine
at frame i is its translational RPE from i to i + ``horizon`` frames (metric poses of one epoch only,
else NaN): what the selector predicts, and what it is scored on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from arcoord.common.errors import ArcoordError
from arcoord.common.geometry import invert_transform
from arcoord.common.trajectory import Trajectory

FEATURE_VERSION = 1
FRAME_FEATURES = (
    "log_blur",  # log(1 + variance of the Laplacian)
    "gyro_norm_mean_rad_s",
    "gyro_norm_std_rad_s",
    "accel_norm_mean_m_s2",
    "accel_norm_std_m_s2",
    "jerk_mean_m_s3",  # mean |d accel / dt|
)
ENGINE_FEATURES = (
    "present",  # a pose of this engine for this frame (or a recent one) is known
    "tracking",
    "lost",
    "initializing",
    "relocalized",
    "metric",
    "log_tracked_features",
    "inlier_ratio",
    "residual",  # the engine's own residual (px, or grey levels for the direct engine)
    "log_since_tracking_s",  # log(1 + seconds since it began tracking in this epoch)
    "processing_ms",
)
STATES = ("TRACKING", "LOST", "INITIALIZING", "RELOCALIZED")


class FeatureSchemaError(ArcoordError):
    """A model and the rows offered to it disagree on the feature schema."""


@dataclass(frozen=True)
class FeatureSchema:
    """Which features, in which order: the frame's, then one block per engine (in ``engines`` order)."""

    engines: tuple[str, ...]
    version: int = FEATURE_VERSION
    imu_window_s: float = 0.5

    @property
    def names(self) -> tuple[str, ...]:
        return FRAME_FEATURES + tuple(f"{e}.{n}" for e in self.engines for n in ENGINE_FEATURES)

    @property
    def size(self) -> int:
        return len(FRAME_FEATURES) + len(self.engines) * len(ENGINE_FEATURES)

    def to_json(self) -> dict:
        return {"version": self.version, "engines": list(self.engines), "imu_window_s": self.imu_window_s,
                "names": list(self.names)}  # fmt: skip

    @classmethod
    def from_json(cls, data: Mapping) -> FeatureSchema:
        schema = cls(tuple(data["engines"]), int(data["version"]), float(data["imu_window_s"]))
        schema.check(data)
        return schema

    def check(self, data: Mapping) -> None:
        """``FeatureSchemaError`` unless ``data`` (a model's stored schema) is this schema."""
        if int(data.get("version", -1)) != FEATURE_VERSION:
            raise FeatureSchemaError(f"feature schema version {data.get('version')}, this code reads {FEATURE_VERSION}")
        if tuple(data.get("names", ())) != self.names:
            raise FeatureSchemaError("feature names differ from the model's (other engines or another order)")


def imu_statistics(stamps_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> np.ndarray:
    """(gyro |w| mean, std, accel |a| mean, std, mean |da/dt|) of the samples; zeros without samples."""
    out = np.zeros(5)
    n = len(stamps_ns)
    if n == 0:
        return out
    w = np.linalg.norm(np.asarray(gyro_rad_s, float).reshape(n, 3), axis=1)
    a_vec = np.asarray(accel_m_s2, float).reshape(n, 3)
    a = np.linalg.norm(a_vec, axis=1)
    out[:4] = w.mean(), w.std(), a.mean(), a.std()
    if n > 1:
        dt_s = np.diff(np.asarray(stamps_ns, np.int64)) * 1e-9
        ok = dt_s > 0
        if ok.any():
            out[4] = float(np.mean(np.linalg.norm(np.diff(a_vec, axis=0)[ok], axis=1) / dt_s[ok]))
    return out


@dataclass(frozen=True)
class EngineSample:
    """What the features read of one engine's estimate of a frame (``select.EngineEstimate`` has it all)."""

    state: str
    metric: bool
    map_epoch: int
    tracked_features: int
    inliers: int
    residual: float
    processing_ms: float


class FeatureBuilder:
    """Feature rows frame by frame: keeps the IMU window and when each engine began tracking in its epoch."""

    def __init__(self, schema: FeatureSchema):
        self.schema = schema
        self._imu_ns = np.zeros(0, np.int64)  # the IMU kept for the window, in arrival order
        self._gyro = np.zeros((0, 3))
        self._accel = np.zeros((0, 3))
        # per sample, computed once when it arrives: |w|, |a| and |da/dt| from the sample before (NaN: none)
        self._w = self._a = self._jerk = np.zeros(0)
        self._tracking_since: dict[str, tuple[int, int]] = {}  # engine -> (epoch, stamp_ns it began tracking)

    def add_imu(self, stamps_ns, gyro_rad_s, accel_m_s2) -> None:
        stamps_ns = np.asarray(stamps_ns, np.int64).reshape(-1)
        gyro, accel = np.asarray(gyro_rad_s, float).reshape(-1, 3), np.asarray(accel_m_s2, float).reshape(-1, 3)
        self._imu_ns = np.concatenate([self._imu_ns, stamps_ns])
        self._gyro = np.concatenate([self._gyro, gyro])
        self._accel = np.concatenate([self._accel, accel])
        self._w = np.concatenate([self._w, np.linalg.norm(gyro, axis=1)])
        self._a = np.concatenate([self._a, np.linalg.norm(accel, axis=1)])
        self._jerk = np.concatenate([self._jerk, self._jerks(len(stamps_ns))])

    def _jerks(self, n: int) -> np.ndarray:
        """|da/dt| of the last ``n`` samples kept, each from the sample before it (NaN: none, or no time between)."""
        start = max(len(self._imu_ns) - n - 1, 0)
        stamps_ns, accel = self._imu_ns[start:], self._accel[start:]
        dt_s = np.diff(stamps_ns) * 1e-9
        jerk = np.full(len(dt_s), np.nan)
        ok = dt_s > 0
        jerk[ok] = np.linalg.norm(np.diff(accel, axis=0)[ok], axis=1) / dt_s[ok]
        return np.concatenate([np.full(n - len(jerk), np.nan), jerk])

    def _window_statistics(self, stamp_ns: int) -> np.ndarray:
        """``imu_statistics`` of the samples up to ``stamp_ns``, from the per-sample values where they are the
        window's in arrival order (a run of samples: always, unless the IMU came out of order)."""
        at = np.flatnonzero(self._imu_ns <= stamp_ns)
        if len(at) == 0:
            return np.zeros(5)
        lo, hi = int(at[0]), int(at[-1]) + 1
        if hi - lo != len(at):
            return imu_statistics(self._imu_ns[at], self._gyro[at], self._accel[at])
        w, a, jerk = self._w[lo:hi], self._a[lo:hi], self._jerk[lo + 1 : hi]
        jerk = jerk[np.isfinite(jerk)]
        return np.array([w.mean(), w.std(), a.mean(), a.std(), jerk.mean() if len(jerk) else 0.0])

    def row(self, stamp_ns: int, blur_laplacian_var: float, engines: Mapping[str, EngineSample | None]) -> np.ndarray:
        """The feature row of the frame at ``stamp_ns``; an engine missing from ``engines`` is absent."""
        return self.complete(self.frame_part(stamp_ns, blur_laplacian_var), stamp_ns, engines)

    def complete(self, frame_part: np.ndarray, stamp_ns: int, engines: Mapping[str, EngineSample | None]) -> np.ndarray:
        """The row of the frame at ``stamp_ns`` from its ``frame_part`` and the engines' estimates of it."""
        parts = [frame_part]
        for name in self.schema.engines:
            parts.append(self._engine_block(name, stamp_ns, engines.get(name)))
        return np.concatenate(parts)

    def frame_part(self, stamp_ns: int, blur_laplacian_var: float) -> np.ndarray:
        """The row's columns that no engine gives (blur, IMU window): known once the frame's IMU is added, so a
        live selector computes them when the frame's metadata arrives, before any engine's pose of it."""
        horizon_ns = int(self.schema.imu_window_s * 1e9)
        old = self._imu_ns < stamp_ns - horizon_ns
        if old.any():  # older than any later frame's window: dropped
            keep = ~old
            self._imu_ns, self._gyro, self._accel = self._imu_ns[keep], self._gyro[keep], self._accel[keep]
            self._w, self._a, self._jerk = self._w[keep], self._a[keep], self._jerk[keep]
            dropped = int(old.sum())
            if old[dropped:].any():  # not only the oldest: the samples before the kept ones changed
                self._jerk = self._jerks(len(self._imu_ns))
        imu = self._window_statistics(stamp_ns)
        return np.concatenate([[np.log1p(max(float(blur_laplacian_var), 0.0))], imu])

    def _engine_block(self, name: str, stamp_ns: int, e: EngineSample | None) -> np.ndarray:
        block = np.zeros(len(ENGINE_FEATURES))
        if e is None:
            return block
        tracking = e.state in ("TRACKING", "RELOCALIZED")
        since = self._tracking_since.get(name)
        if not tracking:
            self._tracking_since.pop(name, None)
        elif since is None or since[0] != e.map_epoch:
            self._tracking_since[name] = since = (e.map_epoch, stamp_ns)
        block[0] = 1.0
        block[1 : 1 + len(STATES)] = [e.state == s for s in STATES]
        block[5] = float(e.metric)
        block[6] = np.log1p(max(e.tracked_features, 0))
        block[7] = e.inliers / e.tracked_features if e.tracked_features > 0 else 0.0
        block[8] = float(e.residual)
        block[9] = np.log1p((stamp_ns - since[1]) * 1e-9) if tracking and since is not None else 0.0
        block[10] = float(e.processing_ms)
        return block


def future_rpe_m(gt: Trajectory, stamps_ns: np.ndarray, T_local_body: np.ndarray, valid: np.ndarray,
                 metric: np.ndarray, epochs: np.ndarray, horizon: int = 10,
                 max_gt_gap_s: float = 0.01) -> np.ndarray:  # fmt: skip
    """Per frame i: |translation error| of the engine's motion from frame i to i + ``horizon`` (m).

    ``|t(G_i^-1 G_j) - t(E_i^-1 E_j)|`` with ``G`` the ground-truth body pose and ``E`` the engine's,
    both in frame i's body frame (the RPE of evo's ``translation_part``, delta in frames). NaN where
    either frame has no valid metric pose, the two lie in different epochs, or ground truth has no pose
    within ``max_gt_gap_s``.
    """
    n = len(stamps_ns)
    out = np.full(n, np.nan)
    if n <= horizon or len(gt) == 0:
        return out
    stamps = np.asarray(stamps_ns, np.int64)
    j = np.clip(np.searchsorted(gt.stamps_ns, stamps), 1, len(gt) - 1)
    nearest = np.where(np.abs(gt.stamps_ns[j - 1] - stamps) <= np.abs(gt.stamps_ns[j] - stamps), j - 1, j)
    gt_ok = np.abs(gt.stamps_ns[nearest] - stamps) <= int(max_gt_gap_s * 1e9)
    G = gt.poses()[nearest]
    usable = np.asarray(valid, bool) & np.asarray(metric, bool) & gt_ok
    for i in range(n - horizon):
        k = i + horizon
        if not (usable[i] and usable[k]) or epochs[i] != epochs[k]:
            continue
        d_gt = invert_transform(G[i]) @ G[k]
        d_est = invert_transform(T_local_body[i]) @ T_local_body[k]
        out[i] = float(np.linalg.norm(d_gt[:3, 3] - d_est[:3, 3]))
    return out

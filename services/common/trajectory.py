"""Timestamped 6-DoF trajectories and their TUM text format.

A ``Trajectory`` holds the poses T_ref_body of one body in one reference frame: stamps in int64
nanoseconds, positions in metres, unit quaternions (w, x, y, z). Instances are immutable: their
arrays are read-only copies, and every operation returns a new trajectory.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from functools import cached_property
from pathlib import Path

import numpy as np

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import (
    make_transform,
    quat_wxyz_from_rotation,
    rotation_from_quat_wxyz,
)

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
TUM_HEADER = "# timestamp(s) tx ty tz qx qy qz qw"

# Quaternions shorter than this are not rotations (a zeroed or missing field), not just unnormalised.
_MIN_QUAT_NORM = 1e-6


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Poses T_ref_body at strictly increasing stamps; quaternions are normalised on construction.

    Equality compares the arrays exactly; instances are not hashable.
    """

    stamps_ns: np.ndarray
    positions_m: np.ndarray
    quats_wxyz: np.ndarray

    def __post_init__(self) -> None:
        stamps = np.asarray(self.stamps_ns)
        if stamps.ndim != 1:
            raise TrajectoryError(f"stamps_ns must have shape (N,), got {stamps.shape}")
        if stamps.size and not np.issubdtype(stamps.dtype, np.integer):
            raise TrajectoryError(f"stamps_ns must be integer nanoseconds, got dtype {stamps.dtype}")
        stamps = stamps.astype(np.int64, copy=True)
        n = stamps.shape[0]
        positions = np.array(self.positions_m, dtype=np.float64, copy=True)
        quats = np.array(self.quats_wxyz, dtype=np.float64, copy=True)
        if positions.shape != (n, 3):
            raise TrajectoryError(f"positions_m must have shape ({n}, 3), got {positions.shape}")
        if quats.shape != (n, 4):
            raise TrajectoryError(f"quats_wxyz must have shape ({n}, 4), got {quats.shape}")
        if n > 1:
            steps = np.diff(stamps)
            if np.any(steps <= 0):
                k = int(np.argmax(steps <= 0))
                raise TrajectoryError(
                    f"stamps must increase strictly: pose {k + 1} ({stamps[k + 1]} ns) "
                    f"follows pose {k} ({stamps[k]} ns)"
                )
        if not (np.isfinite(positions).all() and np.isfinite(quats).all()):
            bad = int(np.argmax(~(np.isfinite(positions).all(1) & np.isfinite(quats).all(1))))
            raise TrajectoryError(f"pose {bad} has a non-finite position or quaternion")
        norms = np.linalg.norm(quats, axis=1)
        if np.any(norms < _MIN_QUAT_NORM):
            bad = int(np.argmax(norms < _MIN_QUAT_NORM))
            raise TrajectoryError(f"pose {bad} has a zero quaternion")
        quats /= norms[:, None]
        for array in (stamps, positions, quats):
            array.setflags(write=False)
        object.__setattr__(self, "stamps_ns", stamps)
        object.__setattr__(self, "positions_m", positions)
        object.__setattr__(self, "quats_wxyz", quats)

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        return (
            np.array_equal(self.stamps_ns, other.stamps_ns)
            and np.array_equal(self.positions_m, other.positions_m)
            and np.array_equal(self.quats_wxyz, other.quats_wxyz)
        )

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        if not len(self):
            return "Trajectory(empty)"
        return f"Trajectory({len(self)} poses, {self.duration_s:.3f} s from {self.stamps_ns[0]} ns)"

    @classmethod
    def from_poses(cls, stamps_ns: np.ndarray, T_ref_body: np.ndarray) -> Trajectory:
        """Build from 4x4 rigid transforms (N, 4, 4); the rotation blocks must be orthonormal."""
        T = np.asarray(T_ref_body, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise TrajectoryError(f"poses must have shape (N, 4, 4), got {T.shape}")
        quats = quat_wxyz_from_rotation(T[:, :3, :3]) if len(T) else np.zeros((0, 4))
        return cls(np.asarray(stamps_ns), T[:, :3, 3], quats)

    @cached_property
    def rotations(self) -> np.ndarray:
        """Rotation matrices R_ref_body (N, 3, 3), computed once."""
        if not len(self):
            return np.zeros((0, 3, 3))
        R = rotation_from_quat_wxyz(self.quats_wxyz)
        R.setflags(write=False)
        return R

    def poses(self) -> np.ndarray:
        """Homogeneous transforms T_ref_body (N, 4, 4), a fresh writable array."""
        return make_transform(self.rotations, self.positions_m)

    @property
    def stamps_s(self) -> np.ndarray:
        """Stamps in float seconds (rounded to float64: about 0.2 us at Unix epoch magnitudes)."""
        return self.stamps_ns / NS_PER_S

    @property
    def duration_s(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(self.stamps_ns[-1] - self.stamps_ns[0]) / NS_PER_S

    def select(self, mask_or_indices: np.ndarray) -> Trajectory:
        """The poses picked by a boolean mask (N,) or by increasing integer indices."""
        sel = np.asarray(mask_or_indices)
        if sel.dtype == bool and sel.shape != (len(self),):
            raise TrajectoryError(f"mask must have shape ({len(self)},), got {sel.shape}")
        if sel.dtype != bool and sel.size and not np.issubdtype(sel.dtype, np.integer):
            raise TrajectoryError(f"select takes a boolean mask or integer indices, got dtype {sel.dtype}")
        if sel.dtype != bool:
            sel = sel.astype(np.intp)
        return Trajectory(self.stamps_ns[sel], self.positions_m[sel], self.quats_wxyz[sel])

    def transformed(self, T_new_ref: np.ndarray, scale: float = 1.0) -> Trajectory:
        """Express in another frame: T_new_body = T_new_ref @ T_ref_body, positions scaled first.

        A Sim(3) alignment (R, t, s) is ``transformed(make_transform(R, t), s)``: p' = R (s p) + t.
        """
        T = np.asarray(T_new_ref, dtype=np.float64)
        if T.shape != (4, 4):
            raise TrajectoryError(f"transform must have shape (4, 4), got {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        positions = (scale * self.positions_m) @ R.T + t
        quats = quat_wxyz_from_rotation(R @ self.rotations) if len(self) else self.quats_wxyz
        return Trajectory(self.stamps_ns, positions, quats)

    def of_sensor(self, T_body_sensor: np.ndarray) -> Trajectory:
        """The poses of a sensor rigidly mounted on the body: T_ref_sensor = T_ref_body @ T_body_sensor."""
        T = np.asarray(T_body_sensor, dtype=np.float64)
        if T.shape != (4, 4):
            raise TrajectoryError(f"transform must have shape (4, 4), got {T.shape}")
        return Trajectory.from_poses(self.stamps_ns, self.poses() @ T)

    def interpolate(self, stamps_ns: np.ndarray) -> Trajectory:
        """Poses at other stamps inside the span: positions linearly, rotations by slerp."""
        from scipy.spatial.transform import Rotation, Slerp

        query = np.asarray(stamps_ns, dtype=np.int64)
        if len(self) < 2:
            raise TrajectoryError("interpolation needs at least two poses")
        if query.size and (query.min() < self.stamps_ns[0] or query.max() > self.stamps_ns[-1]):
            raise TrajectoryError(
                f"stamps [{query.min()}, {query.max()}] ns fall outside the trajectory "
                f"[{self.stamps_ns[0]}, {self.stamps_ns[-1]}] ns"
            )
        t = (self.stamps_ns - self.stamps_ns[0]).astype(np.float64)
        tq = (query - self.stamps_ns[0]).astype(np.float64)
        positions = np.stack([np.interp(tq, t, self.positions_m[:, k]) for k in range(3)], axis=1)
        slerp = Slerp(t, Rotation.from_quat(self.quats_wxyz, scalar_first=True))
        return Trajectory(query, positions, slerp(tq).as_quat(scalar_first=True))


# ----------------------------------------------------------------------------------------------
# TUM text format: one pose a line, "t tx ty tz qx qy qz qw", t in seconds, '#' starts a comment.

_PLAIN_DECIMAL = re.compile(r"([+-]?)(\d*)(?:\.(\d*))?")


def parse_stamp_ns(text: str) -> int:
    """Seconds as a decimal string (plain or with an exponent) to integer ns, without floats.

    Digits beyond the nanosecond are rounded half to even.
    """
    match = _PLAIN_DECIMAL.fullmatch(text)
    if match and (match.group(2) or match.group(3)):
        sign, whole, frac = match.group(1), match.group(2) or "0", match.group(3) or ""
        if len(frac) <= 9:
            ns = int(whole) * NS_PER_S + int(frac.ljust(9, "0"))
            return -ns if sign == "-" else ns
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"not a timestamp: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a finite timestamp: {text!r}")
    ns = int((value * NS_PER_S).to_integral_value())
    if abs(ns) >= 2**63:
        raise ValueError(f"timestamp out of range: {text!r}")
    return ns


def format_stamp_s(stamp_ns: int) -> str:
    """Integer ns as seconds with exactly 9 decimals."""
    sign = "-" if stamp_ns < 0 else ""
    whole, frac = divmod(abs(int(stamp_ns)), NS_PER_S)
    return f"{sign}{whole}.{frac:09d}"


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file; a malformed line raises TrajectoryError naming file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TrajectoryError(f"trajectory file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryError(f"cannot read trajectory file {path}: {exc}") from None
    stamps: list[int] = []
    values: list[list[float]] = []
    for line_no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) != 8:
            raise TrajectoryError(
                f"{path}:{line_no}: expected 8 fields 't tx ty tz qx qy qz qw', got {len(fields)}"
            )
        try:
            stamps.append(parse_stamp_ns(fields[0]))
            values.append([float(f) for f in fields[1:]])
        except ValueError as exc:
            raise TrajectoryError(f"{path}:{line_no}: not a number: {exc}") from None
    if not stamps:
        raise TrajectoryError(f"{path}: no poses")
    data = np.array(values, dtype=np.float64)
    try:
        return Trajectory(np.array(stamps, dtype=np.int64), data[:, 0:3], data[:, [6, 3, 4, 5]])
    except TrajectoryError as exc:
        raise TrajectoryError(f"{path}: {exc}") from None


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write a TUM file: stamps exact to the ns, positions and quaternions with 9 decimals."""
    path = Path(path)
    body = np.column_stack([traj.positions_m, traj.quats_wxyz[:, [1, 2, 3, 0]]])
    lines = [TUM_HEADER]
    lines.extend(
        format_stamp_s(stamp) + " " + " ".join(f"{v:.9f}" for v in row)
        for stamp, row in zip(traj.stamps_ns.tolist(), body.tolist())
    )
    try:
        path.write_text("\n".join(lines) + "\n")
    except OSError as exc:
        raise TrajectoryError(f"cannot write trajectory file {path}: {exc}") from None
    log.debug("wrote %d poses to %s", len(traj), path)

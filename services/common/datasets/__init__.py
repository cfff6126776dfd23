"""Dataset formats arcoord reads and writes: EuRoC ASL folders and TUM trajectory files."""

from __future__ import annotations

from pathlib import Path

from arcoord.common.errors import TrajectoryError
from arcoord.common.trajectory import Trajectory, read_tum

SENSORS = ("body", "cam0")


def load_trajectory(path: str | Path, sensor: str = "body") -> Trajectory:
    """A trajectory from a TUM file, or the ground truth of a EuRoC folder or ground-truth csv.

    For a EuRoC sequence folder ``sensor`` picks the body (IMU) poses at the ground truth's own
    stamps, or ``cam0``: the camera's poses at the frame stamps. A TUM file or csv is taken as it is.
    """
    from arcoord.common.datasets.euroc import read_euroc, read_groundtruth

    path = Path(path)
    if sensor not in SENSORS:
        raise TrajectoryError(f"sensor must be one of {SENSORS}, got {sensor!r}")
    if not path.exists():
        raise TrajectoryError(f"trajectory not found: {path}")
    if path.is_dir():
        return read_euroc(path).camera_trajectory() if sensor == "cam0" else read_groundtruth(path).trajectory
    if sensor == "cam0":
        raise TrajectoryError(f"{path}: camera poses need a EuRoC sequence folder (its T_BS and frame stamps)")
    if path.suffix.lower() == ".csv":
        return read_groundtruth(path).trajectory
    return read_tum(path)

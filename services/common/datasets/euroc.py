"""Read and write sequences in the EuRoC MAV "ASL" folder layout.

Layout (``<root>/mav0/``)::

    cam0/sensor.yaml  cam0/data.csv  cam0/data/<stamp_ns>.png
    imu0/sensor.yaml  imu0/data.csv
    state_groundtruth_estimate0/data.csv        (or ``<root>/groundtruth*.csv``)
    body.yaml

``sensor.yaml`` files start with ``%YAML:1.0`` (OpenCV's header, not YAML PyYAML accepts) and
hold ``T_BS`` = T_body_sensor. Ground truth rows are T_world_body (EuRoC's ``p_RS_R``, ``q_RS``)
with velocity in the world frame and IMU biases. Stamps are int64 nanoseconds, never floats.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np
import yaml

from arcoord.common.errors import DatasetError

log = logging.getLogger(__name__)

CAM_HEADER = "#timestamp [ns],filename"
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GROUNDTRUTH_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], "
    "b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], "
    "b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
GROUNDTRUTH_DIR = "state_groundtruth_estimate0"
# camera-IMU time shifts of real devices are milliseconds (Kalibr); one of seconds is a broken calibration
MAX_TIMESHIFT_S = 1.0
TIMESHIFT_KEY = "timeshift_cam_imu"  # extra cam0/sensor.yaml key, seconds, t_imu = t_cam + shift
PNG_COMPRESSION = 1  # 0-9; 1 writes ~5x faster than OpenCV's default 3 for ~10 % larger files


def _as_transform(T: np.ndarray, name: str) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(f"{name} must be a finite 4x4 rigid transform, got {T.tolist()}")
    return T


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """Pinhole camera intrinsics in pixels, distortion and pose in the body (IMU) frame."""

    width: int
    height: int
    fu: float
    fv: float
    cu: float
    cv: float
    distortion_model: str = "radial-tangential"  # EuRoC name; k1, k2, p1, p2 (OpenCV order)
    distortion_coefficients: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 20.0

    def __post_init__(self):
        object.__setattr__(self, "T_body_cam", _as_transform(self.T_body_cam, "T_body_cam"))
        object.__setattr__(self, "distortion_coefficients", tuple(float(c) for c in self.distortion_coefficients))
        numbers = (self.width, self.height, self.fu, self.fv, self.cu, self.cv, self.rate_hz,
                   *self.distortion_coefficients)  # fmt: skip
        if not all(math.isfinite(v) for v in numbers):  # NaN passes every "<= 0" check below
            raise DatasetError(f"invalid camera calibration: every number must be finite, got {numbers}")
        if self.width <= 0 or self.height <= 0 or self.fu <= 0 or self.fv <= 0 or self.rate_hz <= 0:
            raise DatasetError(
                f"invalid camera calibration: {self.width}x{self.height} px, "
                f"f=({self.fu}, {self.fv}), rate {self.rate_hz} Hz"
            )

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fu, fv, cu, cv), EuRoC's order."""
        return (self.fu, self.fv, self.cu, self.cv)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fu, 0.0, self.cu], [0.0, self.fv, self.cv], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        return any(c != 0.0 for c in self.distortion_coefficients)


@dataclass(frozen=True, eq=False)
class ImuCalibration:
    """IMU pose in the body frame, rate and continuous-time noise densities (Kalibr/EuRoC units)."""

    T_body_imu: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 200.0
    gyroscope_noise_density: float = 1.6968e-04  # rad / s / sqrt(Hz)
    gyroscope_random_walk: float = 1.9393e-05  # rad / s^2 / sqrt(Hz)
    accelerometer_noise_density: float = 2.0e-3  # m / s^2 / sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3  # m / s^3 / sqrt(Hz)
    timeshift_cam_imu_s: float = 0.0  # Kalibr convention: t_imu = t_cam + timeshift_cam_imu_s

    def __post_init__(self):
        object.__setattr__(self, "T_body_imu", _as_transform(self.T_body_imu, "T_body_imu"))
        values = (
            self.rate_hz,
            self.gyroscope_noise_density,
            self.gyroscope_random_walk,
            self.accelerometer_noise_density,
            self.accelerometer_random_walk,
        )
        if not all(math.isfinite(v) and v >= 0 for v in values) or self.rate_hz <= 0:
            raise DatasetError(f"invalid IMU calibration: rate and noise values must be positive, got {values}")
        if not abs(self.timeshift_cam_imu_s) <= MAX_TIMESHIFT_S:  # (false for NaN too)
            raise DatasetError(
                f"invalid IMU calibration: timeshift_cam_imu_s {self.timeshift_cam_imu_s} must be finite, within "
                f"+-{MAX_TIMESHIFT_S} s"
            )


@dataclass(frozen=True, eq=False)
class ImuSamples:
    """IMU samples in the IMU frame: stamps (N,) int64 ns, gyro (N, 3) rad/s, accel (N, 3) m/s^2."""

    stamps_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __post_init__(self):
        stamps = np.asarray(self.stamps_ns)
        if stamps.ndim != 1 or (stamps.size and not np.issubdtype(stamps.dtype, np.integer)):
            raise DatasetError(f"IMU stamps_ns must be a 1-D integer array, got {stamps.dtype} {stamps.shape}")
        n = stamps.shape[0]
        object.__setattr__(self, "stamps_ns", stamps.astype(np.int64))
        for name in ("gyro_rad_s", "accel_m_s2"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.size == 0:
                arr = arr.reshape(0, 3)
            if arr.shape != (n, 3):
                raise DatasetError(f"IMU {name} must have shape ({n}, 3), got {arr.shape}")
            object.__setattr__(self, name, arr)
        if n > 1 and np.any(np.diff(self.stamps_ns) <= 0):
            raise DatasetError("IMU stamps_ns must be strictly increasing")

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def between(self, t0_ns: int, t1_ns: int) -> "ImuSamples":
        """The samples with t0_ns < stamp <= t1_ns (what a tracker integrates from frame t0 to t1)."""
        i0 = int(np.searchsorted(self.stamps_ns, t0_ns, side="right"))
        i1 = int(np.searchsorted(self.stamps_ns, t1_ns, side="right"))
        return ImuSamples(self.stamps_ns[i0:i1], self.gyro_rad_s[i0:i1], self.accel_m_s2[i0:i1])


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Body (IMU) states T_world_body with world-frame velocity and IMU biases, one row per stamp."""

    stamps_ns: np.ndarray
    positions_m: np.ndarray
    quats_wxyz: np.ndarray
    velocities_m_s: np.ndarray
    gyro_bias_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray

    def __post_init__(self):
        stamps = np.asarray(self.stamps_ns)
        if stamps.ndim != 1 or (stamps.size and not np.issubdtype(stamps.dtype, np.integer)):
            raise DatasetError(f"ground truth stamps_ns must be a 1-D integer array, got {stamps.dtype}")
        n = stamps.shape[0]
        object.__setattr__(self, "stamps_ns", stamps.astype(np.int64))
        for name, width in (
            ("positions_m", 3),
            ("quats_wxyz", 4),
            ("velocities_m_s", 3),
            ("gyro_bias_rad_s", 3),
            ("accel_bias_m_s2", 3),
        ):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (n, width):
                raise DatasetError(f"ground truth {name} must have shape ({n}, {width}), got {arr.shape}")
            object.__setattr__(self, name, arr)
        if n > 1 and np.any(np.diff(self.stamps_ns) <= 0):
            raise DatasetError("ground truth stamps_ns must be strictly increasing")

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def trajectory(self):
        """The poses T_world_body as an ``arcoord.common.trajectory.Trajectory``."""
        from arcoord.common.trajectory import Trajectory

        return Trajectory(self.stamps_ns, self.positions_m, self.quats_wxyz)


# ---------------------------------------------------------------------------------------- reading


def _read_sensor_yaml(path: Path) -> dict:
    """A sensor.yaml as a dict, with OpenCV's ``%YAML:1.0`` directive stripped."""
    if not path.is_file():
        raise DatasetError(f"missing EuRoC sensor file {path}")
    text = path.read_text()
    lines = text.splitlines()
    if lines and lines[0].startswith("%YAML"):
        lines = lines[1:]
    try:
        data = yaml.safe_load("\n".join(lines))
    except yaml.YAMLError as exc:
        raise DatasetError(f"{path}: not valid YAML after the %YAML:1.0 line: {exc}") from exc
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping of sensor keys")
    return data


def _number(data: dict, key: str, path: Path, default: float | None = None) -> float:
    """A numeric key; accepts strings because YAML 1.1 reads ``1e-05`` (no dot) as a string."""
    if key not in data:
        if default is not None:
            return default
        raise DatasetError(f"{path}: missing key '{key}'")
    try:
        value = float(data[key])
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: key '{key}' must be a number, got {data[key]!r}") from None
    if not math.isfinite(value):
        raise DatasetError(f"{path}: key '{key}' must be finite, got {value}")
    return value


def _numbers(data: dict, key: str, path: Path, count: int | None = None) -> list[float]:
    values = data.get(key)
    if not isinstance(values, list):
        raise DatasetError(f"{path}: key '{key}' must be a list, got {values!r}")
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: key '{key}' must hold numbers, got {values!r}") from None
    if count is not None and len(out) != count:
        raise DatasetError(f"{path}: key '{key}' must hold {count} numbers, got {len(out)}")
    return out


def _T_BS(data: dict, path: Path) -> np.ndarray:
    node = data.get("T_BS")
    if not isinstance(node, dict) or "data" not in node:
        raise DatasetError(f"{path}: missing T_BS {{cols, rows, data}}")
    rows, cols = int(node.get("rows", 4)), int(node.get("cols", 4))
    values = _numbers(node, "data", path, rows * cols)
    try:
        return _as_transform(np.reshape(values, (rows, cols)), f"{path}: T_BS")
    except DatasetError as exc:
        raise DatasetError(str(exc)) from None


def read_camera_calibration(path: Path) -> tuple[CameraCalibration, float]:
    """cam0/sensor.yaml as a CameraCalibration and the camera-IMU time shift in seconds (default 0)."""
    data = _read_sensor_yaml(path)
    model = data.get("camera_model", "pinhole")
    if model != "pinhole":
        raise DatasetError(f"{path}: camera_model '{model}' is not supported (only pinhole)")
    width, height = (int(v) for v in _numbers(data, "resolution", path, 2))
    fu, fv, cu, cv = _numbers(data, "intrinsics", path, 4)
    distortion_model = str(data.get("distortion_model", "radial-tangential"))
    coefficients = _numbers(data, "distortion_coefficients", path) if "distortion_coefficients" in data else []
    camera = CameraCalibration(
        width=width,
        height=height,
        fu=fu,
        fv=fv,
        cu=cu,
        cv=cv,
        distortion_model=distortion_model,
        distortion_coefficients=tuple(coefficients),
        T_body_cam=_T_BS(data, path),
        rate_hz=_number(data, "rate_hz", path),
    )
    return camera, _number(data, TIMESHIFT_KEY, path, default=0.0)


def read_imu_calibration(path: Path, timeshift_cam_imu_s: float = 0.0) -> ImuCalibration:
    """imu0/sensor.yaml as an ImuCalibration."""
    data = _read_sensor_yaml(path)
    return ImuCalibration(
        T_body_imu=_T_BS(data, path),
        rate_hz=_number(data, "rate_hz", path),
        gyroscope_noise_density=_number(data, "gyroscope_noise_density", path),
        gyroscope_random_walk=_number(data, "gyroscope_random_walk", path),
        accelerometer_noise_density=_number(data, "accelerometer_noise_density", path),
        accelerometer_random_walk=_number(data, "accelerometer_random_walk", path),
        timeshift_cam_imu_s=timeshift_cam_imu_s,
    )


def _csv_rows(path: Path, n_columns: int) -> tuple[list[list[str]], list[int]]:
    """Data rows of a EuRoC csv (comments and blank lines skipped) and their 1-based line numbers."""
    if not path.is_file():
        raise DatasetError(f"missing EuRoC file {path}")
    rows, line_numbers = [], []
    with path.open("r", newline="") as f:
        for number, line in enumerate(f, start=1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = [x.strip() for x in line.split(",")]
            if len(fields) != n_columns:
                raise DatasetError(f"{path}:{number}: expected {n_columns} comma-separated values, got {len(fields)}")
            rows.append(fields)
            line_numbers.append(number)
    return rows, line_numbers


def _numeric_table(path: Path, n_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """(stamps_ns int64 (N,), values float64 (N, n_columns - 1)) of a numeric csv, stamps exact."""
    rows, line_numbers = _csv_rows(path, n_columns)
    if not rows:
        return np.empty(0, np.int64), np.empty((0, n_columns - 1))
    table = np.array(rows, dtype=str)
    try:
        stamps = table[:, 0].astype(np.int64)
        values = table[:, 1:].astype(np.float64)
    except ValueError:
        for row, number in zip(rows, line_numbers):
            try:
                int(row[0])
                [float(x) for x in row[1:]]
            except ValueError:
                raise DatasetError(
                    f"{path}:{number}: malformed row (integer ns stamp, then numbers expected): {','.join(row)}"
                ) from None
        raise
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        raise DatasetError(f"{path}:{line_numbers[int(np.argmax(bad))]}: non-finite value")
    steps = np.diff(stamps)
    if steps.size and np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise DatasetError(f"{path}:{line_numbers[i]}: stamp {stamps[i]} is not after the previous {stamps[i - 1]}")
    return stamps, values


def read_imu_samples(path: Path) -> ImuSamples:
    """imu0/data.csv as ImuSamples."""
    stamps, values = _numeric_table(path, 7)
    return ImuSamples(stamps, values[:, 0:3], values[:, 3:6])


def _groundtruth_csv(path: Path) -> Path:
    """The ground-truth csv inside a sequence folder, its mav0 folder, or the csv itself."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise DatasetError(f"no ground truth at {path}: no such file or folder")
    mav0 = path / "mav0" if (path / "mav0").is_dir() else path
    candidates = [mav0 / GROUNDTRUTH_DIR / "data.csv"]
    candidates += sorted(mav0.parent.glob("groundtruth*.csv")) + sorted(mav0.glob("groundtruth*.csv"))
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise DatasetError(f"no ground truth in {path}: expected mav0/{GROUNDTRUTH_DIR}/data.csv or groundtruth*.csv")


def read_groundtruth(path: str | Path) -> GroundTruth:
    """Ground truth of a sequence folder, its mav0 folder or the csv itself (EuRoC or OpenVINS header)."""
    csv = _groundtruth_csv(Path(path))
    stamps, v = _numeric_table(csv, 17)
    if not np.all(np.abs(np.linalg.norm(v[:, 3:7], axis=1) - 1.0) < 1e-3):
        raise DatasetError(f"{csv}: quaternions (columns 5-8, w x y z) are not unit length")
    return GroundTruth(stamps, v[:, 0:3], v[:, 3:7], v[:, 7:10], v[:, 10:13], v[:, 13:16])


def _find_mav0(root: Path) -> Path:
    if (root / "mav0").is_dir():
        return root / "mav0"
    if (root / "cam0").is_dir():
        return root
    if not root.exists():
        raise DatasetError(f"EuRoC folder {root} does not exist")
    raise DatasetError(f"{root} is not a EuRoC sequence: no mav0/ or cam0/ folder in it")


class EurocSequence:
    """One EuRoC sequence: calibration and frame list read at once, IMU and ground truth on first use."""

    def __init__(self, mav0: Path):
        self.mav0 = mav0
        self.root = mav0.parent
        self.camera, timeshift = read_camera_calibration(mav0 / "cam0" / "sensor.yaml")
        self.imu_calibration = read_imu_calibration(mav0 / "imu0" / "sensor.yaml", timeshift)
        rows, line_numbers = _csv_rows(mav0 / "cam0" / "data.csv", 2)
        csv = mav0 / "cam0" / "data.csv"
        try:
            stamps = np.array([int(r[0]) for r in rows], dtype=np.int64)
        except ValueError:
            bad = next(n for r, n in zip(rows, line_numbers) if not r[0].lstrip("-").isdigit())
            raise DatasetError(f"{csv}:{bad}: the stamp must be an integer count of ns") from None
        steps = np.diff(stamps)
        if steps.size and np.any(steps <= 0):
            i = int(np.argmax(steps <= 0)) + 1
            raise DatasetError(f"{csv}:{line_numbers[i]}: stamp {stamps[i]} is not after the previous {stamps[i - 1]}")
        data_dir = mav0 / "cam0" / "data"
        paths = [data_dir / r[1] for r in rows]
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise DatasetError(f"{len(missing)} image(s) listed in {csv} are missing, first {missing[0]}")
        self.frame_stamps_ns: np.ndarray = stamps
        self.frame_paths: list[Path] = paths

    def __len__(self) -> int:
        return len(self.frame_paths)

    def __repr__(self) -> str:
        return f"EurocSequence({str(self.root)!r}, {len(self)} frames {self.camera.width}x{self.camera.height})"

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as an 8-bit grayscale array (height, width)."""
        path = self.frame_paths[i]
        import cv2  # OpenCV only where images are read or written (API images carry none)

        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DatasetError(f"cannot decode image {path}")
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
        if image.dtype != np.uint8:
            raise DatasetError(f"{path}: expected an 8-bit image, got {image.dtype}")
        if image.shape != (self.camera.height, self.camera.width):
            raise DatasetError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]} but cam0/sensor.yaml says "
                f"{self.camera.width}x{self.camera.height}"
            )
        return image

    def iter_frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """(stamp_ns, grayscale image) for every frame in order."""
        for i, stamp in enumerate(self.frame_stamps_ns):
            yield int(stamp), self.image(i)

    @cached_property
    def imu(self) -> ImuSamples:
        return read_imu_samples(self.mav0 / "imu0" / "data.csv")

    @cached_property
    def groundtruth(self) -> GroundTruth | None:
        try:
            csv = _groundtruth_csv(self.mav0)
        except DatasetError:
            return None
        return read_groundtruth(csv)

    def imu_between(self, t0_ns: int, t1_ns: int) -> ImuSamples:
        """IMU samples with t0_ns < stamp <= t1_ns."""
        return self.imu.between(t0_ns, t1_ns)

    def camera_trajectory(self):
        """Ground-truth camera poses T_world_cam at the frame stamps (camera clock).

        The body ground truth is interpolated at each frame's IMU-clock time (stamp + Kalibr's
        ``timeshift_cam_imu``), moved to the camera by T_BS, and stamped with the frame stamp, so it
        compares directly with an engine's camera poses. Frames outside the ground truth are left out.
        """
        from arcoord.common.trajectory import Trajectory

        gt = self.groundtruth
        if gt is None:
            raise DatasetError(f"{self.root}: no ground truth to give camera poses from")
        body = gt.trajectory
        shift_ns = int(round(self.imu_calibration.timeshift_cam_imu_s * 1e9))
        imu_time = self.frame_stamps_ns + shift_ns
        inside = (imu_time >= body.stamps_ns[0]) & (imu_time <= body.stamps_ns[-1])
        cam = body.interpolate(imu_time[inside]).of_sensor(self.camera.T_body_cam)
        return Trajectory(self.frame_stamps_ns[inside], cam.positions_m, cam.quats_wxyz)


def read_euroc(root: str | Path) -> EurocSequence:
    """Open a EuRoC sequence given its folder or its mav0 folder."""
    return EurocSequence(_find_mav0(Path(root)))


# ---------------------------------------------------------------------------------------- writing


def _fmt(value: float) -> str:
    """Shortest round-trip text of a float that YAML 1.1 and OpenCV both read as a float."""
    value = float(value)
    if value.is_integer() and abs(value) < 1e15:
        return f"{value:.1f}"
    text = repr(value)
    if "e" in text and "." not in text.split("e")[0]:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text


def _fmt_rate(rate_hz: float) -> str:
    return str(int(rate_hz)) if float(rate_hz).is_integer() else _fmt(rate_hz)


def _fmt_T_BS(T: np.ndarray) -> str:
    rows = [", ".join(_fmt(v) for v in row) for row in T]
    body = ",\n         ".join(rows)
    return f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{body}]\n"


def camera_sensor_yaml(camera: CameraCalibration, timeshift_cam_imu_s: float = 0.0) -> str:
    """cam0/sensor.yaml text, keys in EuRoC's order, plus the arcoord time-shift key."""
    return (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        "comment: arcoord cam0\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"{_fmt_T_BS(camera.T_body_cam)}\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {_fmt_rate(camera.rate_hz)}\n"
        f"resolution: [{camera.width}, {camera.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{', '.join(_fmt(v) for v in camera.intrinsics)}] #fu, fv, cu, cv\n"
        f"distortion_model: {camera.distortion_model}\n"
        f"distortion_coefficients: [{', '.join(_fmt(v) for v in camera.distortion_coefficients)}]\n\n"
        "# Camera-IMU time offset in seconds, Kalibr convention: t_imu = t_cam + timeshift_cam_imu.\n"
        f"{TIMESHIFT_KEY}: {_fmt(timeshift_cam_imu_s)}\n"
    )


def imu_sensor_yaml(imu: ImuCalibration) -> str:
    """imu0/sensor.yaml text, keys in EuRoC's order."""
    return (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: imu\n"
        "comment: arcoord imu0\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        f"{_fmt_T_BS(imu.T_body_imu)}"
        f"rate_hz: {_fmt_rate(imu.rate_hz)}\n\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {_fmt(imu.gyroscope_noise_density)}     # [ rad / s / sqrt(Hz) ]\n"
        f"gyroscope_random_walk: {_fmt(imu.gyroscope_random_walk)}       # [ rad / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_noise_density: {_fmt(imu.accelerometer_noise_density)}  # [ m / s^2 / sqrt(Hz) ]\n"
        f"accelerometer_random_walk: {_fmt(imu.accelerometer_random_walk)}    # [ m / s^3 / sqrt(Hz) ]\n"
    )


def _rows_text(stamps_ns: np.ndarray, values: np.ndarray) -> str:
    lines = [
        f"{stamp}," + ",".join(map(repr, row)) for stamp, row in zip(stamps_ns.tolist(), values.tolist())
    ]
    return "\n".join(lines) + "\n" if lines else ""


class EurocWriter:
    """Writes a EuRoC ASL folder frame by frame; use as a context manager.

    The calibration files are written on entry; ``cam0/data.csv`` grows with each ``write_frame``.
    """

    def __init__(self, root: str | Path, camera: CameraCalibration, imu_calibration: ImuCalibration):
        self.root = Path(root)
        self.mav0 = self.root / "mav0"
        self.camera = camera
        self.imu_calibration = imu_calibration
        self._cam_csv = None
        self._last_frame_ns: int | None = None
        self._last_imu_ns: int | None = None
        self.frame_count = 0

    def __enter__(self) -> "EurocWriter":
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def open(self) -> None:
        if self.mav0.exists() and any(self.mav0.iterdir()):
            raise DatasetError(f"{self.mav0} already exists and is not empty; remove it or pick another folder")
        (self.mav0 / "cam0" / "data").mkdir(parents=True, exist_ok=True)
        (self.mav0 / "imu0").mkdir(parents=True, exist_ok=True)
        (self.mav0 / "cam0" / "sensor.yaml").write_text(
            camera_sensor_yaml(self.camera, self.imu_calibration.timeshift_cam_imu_s)
        )
        (self.mav0 / "imu0" / "sensor.yaml").write_text(imu_sensor_yaml(self.imu_calibration))
        (self.mav0 / "body.yaml").write_text("%YAML:1.0\ncomment: arcoord body frame = imu0\n")
        (self.mav0 / "imu0" / "data.csv").write_text(IMU_HEADER + "\n")
        self._cam_csv = (self.mav0 / "cam0" / "data.csv").open("w")
        self._cam_csv.write(CAM_HEADER + "\n")

    def close(self) -> None:
        if self._cam_csv is not None:
            self._cam_csv.close()
            self._cam_csv = None

    def write_frame(self, stamp_ns: int, image: np.ndarray) -> Path:
        """Write one 8-bit grayscale frame as ``cam0/data/<stamp_ns>.png``."""
        if self._cam_csv is None:
            raise DatasetError("EurocWriter is not open: use it as a context manager")
        stamp_ns = int(stamp_ns)
        if self._last_frame_ns is not None and stamp_ns <= self._last_frame_ns:
            raise DatasetError(f"frame stamp {stamp_ns} is not after the previous {self._last_frame_ns}")
        image = np.asarray(image)
        expected = (self.camera.height, self.camera.width)
        if image.dtype != np.uint8 or image.shape != expected:
            raise DatasetError(f"frame must be uint8 of shape {expected}, got {image.dtype} {image.shape}")
        name = f"{stamp_ns}.png"
        path = self.mav0 / "cam0" / "data" / name
        import cv2

        if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]):
            raise DatasetError(f"cannot write {path}")
        self._cam_csv.write(f"{stamp_ns},{name}\n")
        self._last_frame_ns = stamp_ns
        self.frame_count += 1
        return path

    def write_imu(self, samples: ImuSamples) -> None:
        """Append IMU samples to ``imu0/data.csv`` (may be called repeatedly, in time order)."""
        if len(samples) == 0:
            return
        if self._last_imu_ns is not None and samples.stamps_ns[0] <= self._last_imu_ns:
            raise DatasetError(f"IMU stamp {samples.stamps_ns[0]} is not after the previous {self._last_imu_ns}")
        values = np.hstack([samples.gyro_rad_s, samples.accel_m_s2])
        with (self.mav0 / "imu0" / "data.csv").open("a") as f:
            f.write(_rows_text(samples.stamps_ns, values))
        self._last_imu_ns = int(samples.stamps_ns[-1])

    def write_groundtruth(self, groundtruth: GroundTruth) -> Path:
        """Write ``state_groundtruth_estimate0/data.csv`` with EuRoC's header."""
        folder = self.mav0 / GROUNDTRUTH_DIR
        folder.mkdir(parents=True, exist_ok=True)
        values = np.hstack(
            [
                groundtruth.positions_m,
                groundtruth.quats_wxyz,
                groundtruth.velocities_m_s,
                groundtruth.gyro_bias_rad_s,
                groundtruth.accel_bias_m_s2,
            ]
        )
        path = folder / "data.csv"
        path.write_text(GROUNDTRUTH_HEADER + "\n" + _rows_text(groundtruth.stamps_ns, values))
        return path

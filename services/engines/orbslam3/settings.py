"""ORB-SLAM3 settings files (``File.version: "1.0"``) written from arcoord calibrations.

The keys and types follow ORB-SLAM3's ``Settings.cc``: integers where it reads ``int``
(``Camera.width``/``height``/``fps``/``RGB``, ORB extractor counts and thresholds; a real number
there makes ORB-SLAM3 exit), ``IMU.T_b_c1`` = T_body_cam as an ``!!opencv-matrix`` of floats.
Radial-tangential pinhole cameras become ``PinHole`` with k1 k2 p1 p2 [k3] (omitted when all zero,
so ORB-SLAM3 skips undistortion); equidistant cameras become ``KannalaBrandt8`` with k1..k4.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration
from arcoord.common.errors import ArcoordError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OrbExtractorSettings:
    """ORB-SLAM3's feature extractor parameters (its EuRoC monocular-inertial defaults)."""

    n_features: int = 1000
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_fast_threshold: int = 20
    min_fast_threshold: int = 7


def _f(value: float) -> str:
    """A float OpenCV's YAML reader parses as a real (it needs a '.' or an exponent)."""
    text = repr(float(value))
    return text if any(c in text for c in ".en") else text + ".0"


def _camera_lines(camera: CameraCalibration) -> list[str]:
    lines = []
    coefficients = [float(c) for c in camera.distortion_coefficients]
    model = camera.distortion_model.lower()
    if model in ("radial-tangential", "radtan", "plumb_bob", "none", ""):
        if model in ("none", "") and any(coefficients):
            raise ArcoordError(f"distortion model '{camera.distortion_model}' with non-zero coefficients")
        if len(coefficients) not in (0, 4, 5):
            raise ArcoordError(f"radial-tangential needs 4 or 5 coefficients (k1 k2 p1 p2 [k3]), got {coefficients}")
        lines.append('Camera.type: "PinHole"')
        lines += [f"Camera1.{n}: {_f(v)}" for n, v in zip(("fx", "fy", "cx", "cy"), camera.intrinsics)]
        if any(coefficients):
            lines += [f"Camera1.{n}: {_f(v)}" for n, v in zip(("k1", "k2", "p1", "p2", "k3"), coefficients)]
    elif model == "equidistant":
        if len(coefficients) != 4:
            raise ArcoordError(f"equidistant distortion needs 4 coefficients, got {coefficients}")
        lines.append('Camera.type: "KannalaBrandt8"')
        lines += [f"Camera1.{n}: {_f(v)}" for n, v in zip(("fx", "fy", "cx", "cy"), camera.intrinsics)]
        lines += [f"Camera1.{n}: {_f(v)}" for n, v in zip(("k1", "k2", "k3", "k4"), coefficients)]
    else:
        raise ArcoordError(f"ORB-SLAM3 has no camera model for distortion '{camera.distortion_model}'")
    return lines


def settings_yaml(
    camera: CameraCalibration,
    imu: ImuCalibration | None = None,
    orb: OrbExtractorSettings = OrbExtractorSettings(),
    rgb: bool = False,
) -> str:
    """Text of an ORB-SLAM3 settings file; pass ``imu`` for the inertial modes.

    ``rgb`` is ``Camera.RGB`` (colour order of 3-channel input; ignored for grayscale).
    """
    fps = int(round(camera.rate_hz))
    if abs(fps - camera.rate_hz) > 1e-6:
        log.warning("ORB-SLAM3 takes an integer Camera.fps: %.3f Hz written as %d", camera.rate_hz, fps)
    lines = [
        "%YAML:1.0",
        "# Written by arcoord from a EuRoC-style calibration.",
        'File.version: "1.0"',
        "",
        *_camera_lines(camera),
        f"Camera.width: {int(camera.width)}",
        f"Camera.height: {int(camera.height)}",
        f"Camera.fps: {fps}",
        f"Camera.RGB: {1 if rgb else 0}",
        "",
    ]
    if imu is not None:
        T_body_cam = np.asarray(camera.T_body_cam, dtype=float)
        T_imu_cam = np.linalg.inv(imu.T_body_imu) @ T_body_cam  # ORB-SLAM3's body is the IMU
        data = ",\n         ".join(", ".join(_f(v) for v in row) for row in T_imu_cam)
        lines += [
            "# T_b_c1: camera 1 in the IMU (body) frame, T_imu_cam",
            "IMU.T_b_c1: !!opencv-matrix",
            "   rows: 4",
            "   cols: 4",
            "   dt: f",
            f"   data: [{data}]",
            f"IMU.NoiseGyro: {_f(imu.gyroscope_noise_density)}",
            f"IMU.NoiseAcc: {_f(imu.accelerometer_noise_density)}",
            f"IMU.GyroWalk: {_f(imu.gyroscope_random_walk)}",
            f"IMU.AccWalk: {_f(imu.accelerometer_random_walk)}",
            f"IMU.Frequency: {_f(imu.rate_hz)}",
            "",
        ]
    lines += [
        f"ORBextractor.nFeatures: {int(orb.n_features)}",
        f"ORBextractor.scaleFactor: {_f(orb.scale_factor)}",
        f"ORBextractor.nLevels: {int(orb.n_levels)}",
        f"ORBextractor.iniThFAST: {int(orb.ini_fast_threshold)}",
        f"ORBextractor.minThFAST: {int(orb.min_fast_threshold)}",
        "",
        # Read by ORB-SLAM3 even without the viewer (optional then, but silent when present).
        "Viewer.KeyFrameSize: 0.05",
        "Viewer.KeyFrameLineWidth: 1.0",
        "Viewer.GraphLineWidth: 0.9",
        "Viewer.PointSize: 2.0",
        "Viewer.CameraSize: 0.08",
        "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0",
        "Viewer.ViewpointY: -0.7",
        "Viewer.ViewpointZ: -3.5",
        "Viewer.ViewpointF: 500.0",
    ]
    return "\n".join(lines) + "\n"


def write_settings(
    path: str | Path,
    camera: CameraCalibration,
    imu: ImuCalibration | None = None,
    orb: OrbExtractorSettings = OrbExtractorSettings(),
    rgb: bool = False,
) -> Path:
    """Write ``settings_yaml(...)`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(settings_yaml(camera, imu, orb, rgb))
    return path

"""A device's camera and IMU calibration as plain JSON, for registration and for the per-device services.

The dict mirrors EuRoC's ``sensor.yaml`` fields (``CameraCalibration``, ``ImuCalibration``); 4x4
transforms are row-major lists of 16 numbers.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from arcoord.common.datasets.euroc import CameraCalibration, EurocSequence, ImuCalibration
from arcoord.common.errors import DatasetError

# cv2.undistortPoints' iterations (TERM_CRITERIA_COUNT | EPS): its default 5 leave ~0.2 px at the corners of
# EuRoC's lens
_UNDISTORT_ITERATIONS, _UNDISTORT_EPS = 30, 1e-7


def undistort_pixels(camera: CameraCalibration, raw_px: np.ndarray) -> np.ndarray:
    """(N, 2) float32 pixels of the ideal pinhole camera ``camera.K`` of raw (distorted) image pixels: the
    keypoint convention of the bus ``Keyframe`` (a copy when the calibration has no distortion)."""
    import cv2  # only where pixels are undistorted: the services that read calibrations alone need no OpenCV

    raw_px = np.asarray(raw_px, np.float32).reshape(-1, 2)
    if not camera.is_distorted or raw_px.size == 0:
        return raw_px.copy()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _UNDISTORT_ITERATIONS, _UNDISTORT_EPS)
    distortion = np.asarray(camera.distortion_coefficients, np.float64)
    out = cv2.undistortPoints(raw_px.reshape(-1, 1, 2), camera.K, distortion, R=None, P=camera.K,
                              criteria=criteria)  # fmt: skip
    return out.reshape(-1, 2).astype(np.float32)


@dataclass(frozen=True, eq=False)
class DeviceCalibration:
    camera: CameraCalibration
    imu: ImuCalibration

    @classmethod
    def of_sequence(cls, sequence: EurocSequence) -> DeviceCalibration:
        return cls(sequence.camera, sequence.imu_calibration)

    def to_dict(self) -> dict:
        c, i = self.camera, self.imu
        return {
            "camera": {
                "width": c.width, "height": c.height, "fu": c.fu, "fv": c.fv, "cu": c.cu, "cv": c.cv,
                "distortion_model": c.distortion_model,
                "distortion_coefficients": list(c.distortion_coefficients),
                "T_body_cam": np.asarray(c.T_body_cam, dtype=float).ravel().tolist(),
                "rate_hz": c.rate_hz,
            },
            "imu": {
                "T_body_imu": np.asarray(i.T_body_imu, dtype=float).ravel().tolist(),
                "rate_hz": i.rate_hz,
                "gyroscope_noise_density": i.gyroscope_noise_density,
                "gyroscope_random_walk": i.gyroscope_random_walk,
                "accelerometer_noise_density": i.accelerometer_noise_density,
                "accelerometer_random_walk": i.accelerometer_random_walk,
                "timeshift_cam_imu_s": i.timeshift_cam_imu_s,
            },
        }

    @classmethod
    def from_dict(cls, data: dict) -> DeviceCalibration:
        try:
            cam = dict(data["camera"])
            imu = dict(data.get("imu", {}))
            cam["T_body_cam"] = np.asarray(cam.get("T_body_cam", np.eye(4).ravel()), dtype=float).reshape(4, 4)
            if "T_body_imu" in imu:
                imu["T_body_imu"] = np.asarray(imu["T_body_imu"], dtype=float).reshape(4, 4)
            return cls(CameraCalibration(**cam), ImuCalibration(**imu))
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"invalid device calibration: {type(exc).__name__}: {exc}") from None

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_json(cls, text: str) -> DeviceCalibration:
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as exc:
            raise DatasetError(f"device calibration is not JSON: {exc}") from None

"""Settings of the decoder (``python -m arcoord.decoder``), from ``ARCOORD_*`` environment variables."""

from __future__ import annotations

from pydantic import Field

from arcoord.common.settings import CalibratedDeviceSettings
from arcoord.decoder.sps import MAX_FRAME_PIXELS


class DecoderSettings(CalibratedDeviceSettings):
    """A device's decoder. ``width``/``height`` (0 = any) reject frames of another size, before decoding: an
    access unit whose SPS declares another size is refused, and so is one declaring more than
    ``max_frame_pixels`` coded pixels whatever the size.

    ``calibration`` (ARCOORD_CALIBRATION, optional, the JSON the engines get) gives the camera-IMU
    time shift the IMU slices follow (and the frame size when width/height are 0).
    """

    width: int = 0
    height: int = 0
    keyframe_request_interval_s: float = 1.0  # at most one keyframe request per interval
    queue_access_units: int = 30  # access units waiting to be decoded before the decoder resyncs
    max_frame_pixels: int = Field(default=MAX_FRAME_PIXELS, gt=0)
    imu_wait_ms: float = 10.0  # how long a frame may wait for its IMU batch (callbacks run on several threads)

    @property
    def timeshift_cam_imu_ns(self) -> int:
        calibration = self.device_calibration
        return 0 if calibration is None else int(round(calibration.imu.timeshift_cam_imu_s * 1e9))

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) frames must have, or None for any."""
        if self.width and self.height:
            return self.width, self.height
        calibration = self.device_calibration
        return None if calibration is None else (int(calibration.camera.width), int(calibration.camera.height))

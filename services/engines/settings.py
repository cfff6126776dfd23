"""Settings of an engine process (``python -m arcoord.engines``), from ``ARCOORD_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, field_validator

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.keys import check_id
from arcoord.common.settings import ArcoordSettings, CalibratedDeviceSettings, check_field, empty_is_none


class EngineSettings(CalibratedDeviceSettings):
    """One engine of one device: preset (ARCOORD_ENGINE), calibration JSON, vocabulary path."""

    engine: str  # registry preset, e.g. orbslam3-mono-inertial; also the engine's name on the bus
    calibration: str = Field(min_length=1)  # JSON of arcoord.common.calibration.DeviceCalibration, required
    vocabulary: Path | None = None  # ORB vocabulary (text) for the ORB-SLAM3 presets

    @field_validator("vocabulary", mode="before")
    @classmethod
    def _empty_is_none(cls, value):
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("engine")
    @classmethod
    def _valid_engine(cls, value: str) -> str:
        return check_field(lambda v: check_id(v, "engine"), value)

    @property
    def device_calibration(self) -> DeviceCalibration:
        return DeviceCalibration.from_json(self.calibration)  # required here, so never None


class IdleEngineSettings(ArcoordSettings):
    """What an idle pooled engine process knows before its device: its preset and vocabulary (what it warms)."""

    engine: str
    vocabulary: Path | None = None

    _empty_is_none = field_validator("vocabulary", mode="before")(empty_is_none)

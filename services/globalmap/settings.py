"""Settings of the global map (``python -m arcoord.globalmap``), from ``ARCOORD_*`` environment variables."""

from __future__ import annotations

from pydantic import field_validator

from arcoord.common.keys import check_id
from arcoord.common.settings import ArcoordSettings, check_field

DEFAULT_MAX_KEYFRAMES_PER_MAP = 2000


def check_max_keyframes(value: int) -> int:
    """``value`` if it is a usable bound on a map's keyframes (``ValueError`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_keyframes_per_map must be a whole number >= 1, not {value!r}")
    return value


class GlobalMapSettings(ArcoordSettings):
    """The global map of one space (ARCOORD_SPACE). A per-space service: there is no ARCOORD_DEVICE.

    ``max_keyframes_per_map`` (ARCOORD_MAX_KEYFRAMES_PER_MAP) bounds each engine map of each device; the
    oldest keyframes beyond it are dropped (and counted).
    """

    space: str
    grpc_port: int = 0  # gRPC control + health; 0 = pick a free port
    max_keyframes_per_map: int = DEFAULT_MAX_KEYFRAMES_PER_MAP

    @field_validator("space")
    @classmethod
    def _valid_space(cls, value: str, info) -> str:
        return check_field(lambda v: check_id(v, info.field_name), value)

    @field_validator("max_keyframes_per_map")
    @classmethod
    def _valid_max(cls, value: int) -> int:
        return check_max_keyframes(value)

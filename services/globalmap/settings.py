"""Settings of the global map (``python -m arcoord.globalmap``), from ``ARCOORD_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import field_validator

from arcoord.common.keys import check_id
from arcoord.common.limits import MAX_ANCHORS_PER_SPACE as MAX_ANCHORS_LIMIT
from arcoord.common.settings import ArcoordSettings, check_field, check_store_key, empty_is_none

DEFAULT_MAX_KEYFRAMES_PER_MAP = 2000


def check_max_keyframes(value: int) -> int:
    """``value`` if it is a usable bound on a map's keyframes (``ValueError`` otherwise)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"max_keyframes_per_map must be a whole number >= 1, not {value!r}")
    return value


class GlobalMapSettings(ArcoordSettings):
    """The global map of one space (ARCOORD_SPACE). A per-space service: there is no ARCOORD_DEVICE.

    * ``store_path`` (ARCOORD_STORE_PATH): the SQLite file its state lives in (keyframes, landmarks, the pose
      graph, alignments, anchors, the space frame), so a restart loses nothing; empty: in memory only.
    * ``store_key`` (ARCOORD_STORE_KEY): encrypt that file at rest (SQLCipher) with this key (at least 32
      characters); empty: not encrypted.
    * ``vocabulary`` (ARCOORD_VOCABULARY): the ORB vocabulary (DBoW2 text) place recognition uses;
      ``retrieval`` (ARCOORD_RETRIEVAL): ``bow`` (over that vocabulary), ``faiss``, or ``auto`` (bow when a
      vocabulary is given, else faiss).
    * ``max_anchors`` (ARCOORD_MAX_ANCHORS): the space's quota of live anchors (at most 10,000);
      ``anchor_ttl_s`` (ARCOORD_ANCHOR_TTL_S): the lifetime of an anchor hosted without one.
    * ``max_keyframes_per_map`` (ARCOORD_MAX_KEYFRAMES_PER_MAP) bounds each engine map of each device; the
      oldest keyframes beyond it are dropped (and counted).
    """

    space: str
    grpc_port: int = 0  # gRPC control + health + GlobalMap; 0 = pick a free port
    store_path: Path | None = None
    store_key: str = ""
    vocabulary: Path | None = None
    retrieval: str = "auto"
    max_anchors: int = MAX_ANCHORS_LIMIT
    anchor_ttl_s: float = 7 * 24 * 3600.0
    max_keyframes_per_map: int = DEFAULT_MAX_KEYFRAMES_PER_MAP

    @field_validator("space")
    @classmethod
    def _valid_space(cls, value: str, info) -> str:
        return check_field(lambda v: check_id(v, info.field_name), value)

    @field_validator("max_keyframes_per_map")
    @classmethod
    def _valid_max(cls, value: int) -> int:
        return check_max_keyframes(value)

    _empty_is_none = field_validator("store_path", "vocabulary", mode="before")(empty_is_none)
    _store_key = field_validator("store_key")(check_store_key)

    @field_validator("retrieval")
    @classmethod
    def _known_retrieval(cls, value: str) -> str:
        from arcoord.globalmap.retrieval import RETRIEVALS

        if value != "auto" and value not in RETRIEVALS:
            raise ValueError(f"must be auto or one of {', '.join(RETRIEVALS)}, not {value!r}")
        return value

    @field_validator("max_anchors")
    @classmethod
    def _valid_max_anchors(cls, value: int) -> int:
        if not 0 < value <= MAX_ANCHORS_LIMIT:
            raise ValueError(f"must be in 1..{MAX_ANCHORS_LIMIT}, not {value}")
        return value

    @field_validator("anchor_ttl_s")
    @classmethod
    def _valid_ttl(cls, value: float) -> float:
        if not value > 0:
            raise ValueError(f"must be a positive number of seconds, not {value}")
        return value

"""The REST shape of a space's anchors: bodies checked before any call to the global map, the replies, and their
translation to and from bus.proto's ``AnchorRequest`` / ``Anchor``."""

from __future__ import annotations

import base64
import binascii
import math
from datetime import datetime, timezone

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from arcoord.common.limits import MAX_ANCHOR_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES
from arcoord.common.pb import bus_pb2

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
MAX_ATTRIBUTES = 32
MAX_ATTRIBUTE_KEY_CHARS = 64
MAX_ATTRIBUTE_VALUE_CHARS = 1024
MAX_TTL_S = 10 * 365 * 24 * 3600.0
# How far from 1 a quaternion's norm may be: JSON clients round to a few digits; it is normalised before use.
UNIT_QUATERNION_TOLERANCE = 1e-3


class PoseIn(BaseModel):
    """A pose in the space's frame: where the anchor is (``T_global_anchor``)."""

    model_config = ConfigDict(extra="forbid")

    position_m: tuple[float, float, float] = Field(description="x, y, z in the space's frame (m)")
    quat_wxyz: tuple[float, float, float, float] = Field(description="unit quaternion w, x, y, z")

    @field_validator("position_m", "quat_wxyz")
    @classmethod
    def _finite(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError("every number must be finite")
        return value

    @field_validator("quat_wxyz")
    @classmethod
    def _unit(cls, value: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        norm = math.sqrt(sum(v * v for v in value))
        if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
            raise ValueError(f"must be a unit quaternion (its norm is {norm:.6g})")
        return tuple(v / norm for v in value)

    def pb(self) -> bus_pb2.Pose:
        (x, y, z), (w, qx, qy, qz) = self.position_m, self.quat_wxyz
        return bus_pb2.Pose(position_m=bus_pb2.Vec3(x=x, y=y, z=z), qw=w, qx=qx, qy=qy, qz=qz)


class _AnchorFields(BaseModel):
    model_config = ConfigDict(extra="forbid")

    payload_b64: str | None = Field(
        default=None, description=f"base64 of the application's bytes (at most {MAX_PAYLOAD_BYTES})"
    )
    attributes: dict[str, str] | None = Field(
        default=None, description=f"at most {MAX_ATTRIBUTES} names of 1-{MAX_ATTRIBUTE_KEY_CHARS} characters"
    )
    ttl_s: float | None = Field(default=None, gt=0, le=MAX_TTL_S, description="lifetime from now")

    @field_validator("payload_b64")
    @classmethod
    def _payload(cls, value: str | None) -> str | None:
        if value is None:
            return None
        try:
            decoded = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError):
            raise ValueError("must be base64 (RFC 4648, with padding)") from None
        if len(decoded) > MAX_PAYLOAD_BYTES:
            raise ValueError(f"decodes to {len(decoded)} bytes, more than {MAX_PAYLOAD_BYTES}")
        return value

    @field_validator("attributes")
    @classmethod
    def _attributes(cls, value: dict[str, str] | None) -> dict[str, str] | None:
        if value is None:
            return None
        if len(value) > MAX_ATTRIBUTES:
            raise ValueError(f"at most {MAX_ATTRIBUTES} attributes, not {len(value)}")
        for key, text in value.items():
            if not 0 < len(key) <= MAX_ATTRIBUTE_KEY_CHARS:
                raise ValueError(f"attribute names are 1-{MAX_ATTRIBUTE_KEY_CHARS} characters ({key[:80]!r})")
            if len(text) > MAX_ATTRIBUTE_VALUE_CHARS:
                raise ValueError(f"attribute {key!r}: at most {MAX_ATTRIBUTE_VALUE_CHARS} characters")
        return value

    @property
    def payload(self) -> bytes | None:
        return base64.b64decode(self.payload_b64) if self.payload_b64 is not None else None


class AnchorIn(_AnchorFields):
    """An anchor to host in the space's frame (``ttl_s`` omitted: the space's ``anchor_ttl_s``)."""

    anchor_id: str | None = Field(default=None, pattern=ID_PATTERN, description="omitted: the global map makes one")
    T_global_anchor: PoseIn

    def request(self) -> bus_pb2.AnchorRequest:
        request = bus_pb2.AnchorRequest(
            op=bus_pb2.ANCHOR_OP_HOST, anchor_id=self.anchor_id or "", T_global_anchor=self.T_global_anchor.pb(),
            ttl_s=self.ttl_s or 0.0, attributes=self.attributes or {},
        )  # fmt: skip
        if self.payload is not None:
            request.payload = self.payload
        return request


class AnchorUpdateIn(_AnchorFields):
    """What to change of an anchor: the fields given (``attributes`` replace the old ones; ``payload_b64`` ""
    clears the payload)."""

    T_global_anchor: PoseIn | None = None

    @model_validator(mode="after")
    def _something(self) -> AnchorUpdateIn:
        if all(getattr(self, name) is None for name in ("T_global_anchor", "payload_b64", "attributes", "ttl_s")):
            raise ValueError("name at least one field to change (T_global_anchor, payload_b64, attributes, ttl_s)")
        return self

    def request(self, anchor_id: str, if_match: str) -> bus_pb2.AnchorRequest:
        request = bus_pb2.AnchorRequest(
            op=bus_pb2.ANCHOR_OP_UPDATE, anchor_id=anchor_id, if_match=if_match, ttl_s=self.ttl_s or 0.0
        )
        if self.T_global_anchor is not None:
            request.T_global_anchor.CopyFrom(self.T_global_anchor.pb())
        if self.payload is not None:
            request.payload = self.payload
        if self.attributes is not None:
            request.attributes.update(self.attributes)
            request.replace_attributes = True
        return request


class PoseOut(BaseModel):
    position_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]


class AnchorOut(BaseModel):
    space: str
    anchor_id: str
    T_global_anchor: PoseOut = Field(description="moves with the map when the global map optimises it again")
    created_by: str = Field(description='the device that hosted it ("" for the admin API)')
    attributes: dict[str, str]
    payload_b64: str
    expires_at: datetime | None = Field(description="when it disappears (null: never)")
    etag: str = Field(description="changes with every update; If-Match of PUT and DELETE")
    version: int
    updated_at: datetime | None

    @classmethod
    def of(cls, anchor: bus_pb2.Anchor) -> AnchorOut:
        pose = anchor.T_global_anchor
        return cls(
            space=anchor.space,
            anchor_id=anchor.anchor_id,
            T_global_anchor=PoseOut(
                position_m=(pose.position_m.x, pose.position_m.y, pose.position_m.z),
                quat_wxyz=(pose.qw, pose.qx, pose.qy, pose.qz),
            ),
            created_by=anchor.created_by,
            attributes=dict(anchor.attributes),
            payload_b64=base64.b64encode(anchor.payload).decode(),
            expires_at=_time_ms(anchor.expires_unix_ms),
            etag=anchor.etag,
            version=anchor.version,
            updated_at=_time_ms(anchor.updated_unix_ms),
        )


def _time_ms(unix_ms: int) -> datetime | None:
    return datetime.fromtimestamp(unix_ms / 1000.0, tz=timezone.utc) if unix_ms > 0 else None


def etag_header(etag: str) -> str:
    """The HTTP ``ETag`` of an anchor's etag (a strong entity tag, quoted)."""
    return f'"{etag}"'


def if_match_etag(header: str | None) -> str:
    """The etag an ``If-Match`` header asks for ("" for none or ``*``: any current one)."""
    if header is None or header.strip() == "*":
        return ""
    value = header.strip()
    if len(value) >= 2 and value[0] == value[-1] == '"':
        return value[1:-1]
    return value  # unquoted: taken as it is (a weak or listed tag never equals an etag: 412)

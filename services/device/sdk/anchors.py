"""The device side of protocol version 2's anchors and alignment (PROTOCOL.md), pure: what the gateway's JSON
says, and the frame changes between the device's local frame, its camera and the space's frame.

An app works in its own local frame (the frame of the poses it receives). An anchor is hosted relative to the
camera of one frame whose pose the device has: ``T_cam_anchor = T_local_cam^-1 T_local_anchor``. An anchor
comes back in the space's frame and is shown through the same pose the camera is shown with:
``T_local_anchor = (T_global_cam T_local_cam^-1)^-1 T_global_anchor``, so anchor and camera never disagree.
"""

from __future__ import annotations

import base64
import math
from dataclasses import dataclass, field

import numpy as np

from arcoord.common.errors import ArcoordError, WireError
from arcoord.common.geometry import invert_transform, make_transform, quat_wxyz_from_rotation, rotation_from_quat_wxyz

# Statuses of an ``anchor_result`` (the gateway's), and the SDK's own for what never reached an answer.
STATUSES = ("ok", "not_found", "conflict", "invalid", "quota", "not_placed", "unavailable", "busy")
TIMEOUT, UNSUPPORTED = "timeout", "unsupported"


class AnchorError(ArcoordError):
    """An anchor request that did not succeed; ``status`` is the gateway's (``STATUSES``) or the SDK's own:
    ``timeout`` (no answer in time) or ``unsupported`` (the gateway speaks protocol 1)."""

    def __init__(self, status: str, message: str = ""):
        super().__init__(f"anchor request {status}: {message}" if message else f"anchor request {status}")
        self.status, self.detail = status, message


@dataclass(frozen=True)
class Alignment:
    """Whether the device is placed in its space's frame (``T_global_cam`` of its poses is meaningful)."""

    aligned: bool = False
    version: int = 0  # changes whenever the device's placement in the space does
    error_m: float = 0.0  # expected position error of the placement (1 sigma), 0 if none


@dataclass(frozen=True, eq=False)
class Anchor:
    """A virtual object's place in the space, shared by every device of it (equal when every field is)."""

    anchor_id: str
    T_global_anchor: np.ndarray  # 4x4
    payload: bytes = b""
    attributes: dict[str, str] = field(default_factory=dict)
    created_by: str = ""  # the device that hosted it ("" for the admin API)
    etag: str = ""  # changes with every update: update_anchor and delete_anchor may ask for it (if_match)
    version: int = 0  # 1 when hosted, +1 per update or move
    expires_at_ms: int = 0  # Unix ms; 0: never
    updated_at_ms: int = 0

    def __eq__(self, other) -> bool:
        if not isinstance(other, Anchor):
            return NotImplemented
        same = ("anchor_id", "payload", "attributes", "created_by", "etag", "version", "expires_at_ms", "updated_at_ms")
        return all(getattr(self, f) == getattr(other, f) for f in same) and np.array_equal(
            self.T_global_anchor, other.T_global_anchor
        )

    __hash__ = None  # a mutable array inside: not a dict key

    @classmethod
    def from_json(cls, value: dict) -> Anchor:
        """An anchor of the gateway's JSON; ``WireError`` naming what is missing or wrong."""
        try:
            return cls(
                anchor_id=str(value["anchor_id"]), T_global_anchor=matrix_from_json(value["T_global_anchor"]),
                payload=base64.b64decode(value.get("payload_b64", ""), validate=True),
                attributes={str(k): str(v) for k, v in (value.get("attributes") or {}).items()},
                created_by=str(value.get("created_by", "")), etag=str(value.get("etag", "")),
                version=int(value.get("version", 0)), expires_at_ms=int(value.get("expires_at_ms", 0)),
                updated_at_ms=int(value.get("updated_at_ms", 0)),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise WireError(f"an anchor the gateway sent is malformed ({type(exc).__name__}: {exc})") from None


def pose_json(T: np.ndarray) -> dict:
    """A 4x4 rigid transform as the protocol's JSON pose."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"a pose must be a finite 4x4 transform, got shape {T.shape}")
    quat = quat_wxyz_from_rotation(T[:3, :3])
    return {"position_m": [float(v) for v in T[:3, 3]], "quat_wxyz": [float(v) for v in quat]}


def matrix_from_json(value: dict) -> np.ndarray:
    position = [float(v) for v in value["position_m"]]
    quat = [float(v) for v in value["quat_wxyz"]]
    if len(position) != 3 or len(quat) != 4 or not all(math.isfinite(v) for v in position + quat):
        raise ValueError("a pose is 3 finite position_m and 4 finite quat_wxyz numbers")
    return make_transform(rotation_from_quat_wxyz(quat), position)


def cam_from_local(T_local_cam: np.ndarray, T_local_anchor: np.ndarray) -> np.ndarray:
    """T_cam_anchor: an anchor given in the local frame, relative to the camera of a frame with pose T_local_cam."""
    return invert_transform(T_local_cam) @ np.asarray(T_local_anchor, dtype=float)


def local_from_global(T_local_cam: np.ndarray, T_global_cam: np.ndarray, T_global_anchor: np.ndarray) -> np.ndarray:
    """T_local_anchor of an anchor of the space's frame, through one pose's T_global_local = T_global_cam T_local_cam^-1
    (the transform that pose is shown with)."""
    T_global_local = np.asarray(T_global_cam, dtype=float) @ invert_transform(T_local_cam)
    return invert_transform(T_global_local) @ np.asarray(T_global_anchor, dtype=float)

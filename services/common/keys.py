"""Every Zenoh key expression arcoord uses, built here and nowhere else (the bus contract in DESIGN.md).

Identifiers (space, device, engine, anchor) are 1-64 characters of ``[A-Za-z0-9_-]``: no ``/``, ``*``,
``$`` or ``?``, so an id can never widen a subscription into another device's data.
"""

from __future__ import annotations

import re

from arcoord.common.errors import KeyExprError

ROOT = "arcoord"
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid identifier, else raise with what it was meant to be."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise KeyExprError(f"{what} {value!r} must be 1-64 characters of letters, digits, '_' or '-'")
    return value


def _device(space: str, device: str) -> str:
    return f"{ROOT}/{check_id(space, 'space')}/{check_id(device, 'device')}"


def imu(space: str, device: str) -> str:
    return f"{_device(space, device)}/imu"


def video(space: str, device: str) -> str:
    return f"{_device(space, device)}/video"


def frame(space: str, device: str) -> str:
    return f"{_device(space, device)}/frame"


def frame_meta(space: str, device: str) -> str:
    return f"{_device(space, device)}/frame_meta"


def engine_pose(space: str, device: str, engine: str) -> str:
    return f"{_device(space, device)}/pose/{check_id(engine, 'engine')}"


def engine_poses(space: str, device: str) -> str:
    """Every engine's poses of one device."""
    return f"{_device(space, device)}/pose/*"


def keyframe(space: str, device: str, engine: str) -> str:
    return f"{_device(space, device)}/keyframe/{check_id(engine, 'engine')}"


def keyframes_of_space(space: str) -> str:
    """Every engine's keyframes of every device of a space (what the space's global map reads)."""
    return f"{ROOT}/{check_id(space, 'space')}/*/keyframe/*"


def selected_pose(space: str, device: str) -> str:
    return f"{_device(space, device)}/pose"


def keyframe_request(space: str, device: str) -> str:
    """A service asks the device (through the gateway) for an IDR frame."""
    return f"{_device(space, device)}/control/keyframe_request"


def alignment(space: str, device: str, engine: str, epoch: int) -> str:
    return (
        f"{ROOT}/{check_id(space, 'space')}/map/alignment/{check_id(device, 'device')}/"
        f"{check_id(engine, 'engine')}/{int(epoch)}"
    )


def anchor(space: str, anchor_id: str) -> str:
    return f"{ROOT}/{check_id(space, 'space')}/map/anchors/{check_id(anchor_id, 'anchor')}"


def anchors(space: str) -> str:
    """Every anchor of a space."""
    return f"{ROOT}/{check_id(space, 'space')}/map/anchors/*"


# Wildcards the shared gateway subscribes to (one subscription for all devices it serves).
ALL_SELECTED_POSES = f"{ROOT}/*/*/pose"
ALL_KEYFRAME_REQUESTS = f"{ROOT}/*/*/control/keyframe_request"


def parse_device_key(key: str) -> tuple[str, str, str]:
    """(space, device, rest) of a per-device key expression such as ``arcoord/s/d/pose``."""
    parts = str(key).split("/", 3)
    if len(parts) < 4 or parts[0] != ROOT:
        raise KeyExprError(f"{key!r} is not a per-device arcoord key")
    return parts[1], parts[2], parts[3]

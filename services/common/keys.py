"""Every Zenoh key expression arcoord uses, built here and nowhere else (the bus contract in DESIGN.md).

Identifiers (space, device, engine, anchor) are 1-64 characters of ``[A-Za-z0-9_-]``: no ``/``, ``*``,
``$`` or ``?``, so an id can never widen a subscription into another device's data.
"""

from __future__ import annotations

import re

from arcoord.common.errors import KeyExprError

ROOT = "arcoord"
_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
# The chunk after a space's id that its global map's keys use: no device may be called so.
MAP = "map"


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid identifier, else raise with what it was meant to be."""
    if not isinstance(value, str) or not _ID.fullmatch(value):
        raise KeyExprError(f"{what} {value!r} must be 1-64 characters of letters, digits, '_' or '-'")
    return value


def check_device_id(value: str) -> str:
    """``check_id`` for a device, which also may not be ``map`` (the chunk of the global map's keys)."""
    check_id(value, "device")
    if value == MAP:
        raise KeyExprError(f"device {value!r} is reserved (the global map's keys are arcoord/<space>/{MAP}/...)")
    return value


def _device(space: str, device: str) -> str:
    return f"{ROOT}/{check_id(space, 'space')}/{check_device_id(device)}"


def _map(space: str) -> str:
    return f"{ROOT}/{check_id(space, 'space')}/{MAP}"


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


def keyframes_of_device(space: str, device: str) -> str:
    """Every engine's keyframes of one device."""
    return f"{_device(space, device)}/keyframe/*"


def keyframes_of_space(space: str) -> str:
    """Every engine's keyframes of every device of a space (what the space's global map reads)."""
    return f"{ROOT}/{check_id(space, 'space')}/*/keyframe/*"


def engine_poses_of_space(space: str) -> str:
    """Every engine's poses of every device of a space (the global map ties a device's engines by them)."""
    return f"{ROOT}/{check_id(space, 'space')}/*/pose/*"


def selected_pose(space: str, device: str) -> str:
    return f"{_device(space, device)}/pose"


def keyframe_request(space: str, device: str) -> str:
    """A service asks the device (through the gateway) for an IDR frame."""
    return f"{_device(space, device)}/control/keyframe_request"


def admission(space: str, device: str) -> str:
    """The device's current registration (the orchestrator puts it and answers queries on it; gateways read it)."""
    return f"{_device(space, device)}/admission"


def alignment(space: str, device: str, engine: str, epoch: int) -> str:
    if int(epoch) < 0:
        raise KeyExprError(f"map epoch {epoch} is negative")
    return f"{_map(space)}/alignment/{check_device_id(device)}/{check_id(engine, 'engine')}/{int(epoch)}"


def alignments_of_device(space: str, device: str) -> str:
    """Every alignment of one device's maps (what its selector reads, and queries when it starts)."""
    return f"{_map(space)}/alignment/{check_device_id(device)}/*/*"


def alignments_of_space(space: str) -> str:
    """Every alignment of a space (what the global map publishes and answers queries on)."""
    return f"{_map(space)}/alignment/*/*/*"


def parse_alignment_key(key: str) -> tuple[str, str, str, int]:
    """(space, device, engine, epoch) of an alignment key."""
    parts = str(key).split("/")
    if len(parts) != 7 or parts[0] != ROOT or parts[2] != MAP or parts[3] != "alignment" or not parts[6].isdigit():
        raise KeyExprError(f"{key!r} is not an alignment key")
    return parts[1], parts[4], parts[5], int(parts[6])


def anchor(space: str, anchor_id: str) -> str:
    return f"{_map(space)}/anchors/{check_id(anchor_id, 'anchor')}"


def anchors(space: str) -> str:
    """Every anchor of a space."""
    return f"{_map(space)}/anchors/*"


def anchor_request(space: str, device: str) -> str:
    """Where a device's anchor requests go (a query the space's global map answers); the key names the device."""
    return f"{_map(space)}/anchor_request/{check_device_id(device)}"


def anchor_requests(space: str) -> str:
    """Every device's anchor requests of a space (the global map's queryable)."""
    return f"{_map(space)}/anchor_request/*"


def parse_map_key(key: str) -> tuple[str, str, str]:
    """(space, topic, rest) of a global-map key such as ``arcoord/s/map/anchors/cup`` (topic ``anchors``)."""
    parts = str(key).split("/", 4)
    if len(parts) < 5 or parts[0] != ROOT or parts[2] != MAP:
        raise KeyExprError(f"{key!r} is not a global-map key")
    return parts[1], parts[3], parts[4]


# Wildcards the shared gateway subscribes to (one subscription for all devices it serves).
ALL_SELECTED_POSES = f"{ROOT}/*/*/pose"
ALL_KEYFRAME_REQUESTS = f"{ROOT}/*/*/control/keyframe_request"
ALL_ANCHORS = f"{ROOT}/*/{MAP}/anchors/*"
ALL_ADMISSIONS = f"{ROOT}/*/*/admission"
ALL_ANCHOR_REQUESTS = f"{ROOT}/*/{MAP}/anchor_request/*"  # the gateway's queries, one device's key each
# Every device's and space's keys of a kind, as the shared router's access rules name them (arcoord.common.busacl).
ALL_IMU = f"{ROOT}/*/*/imu"
ALL_VIDEO = f"{ROOT}/*/*/video"
ALL_ENGINE_POSES = f"{ROOT}/*/*/pose/*"
ALL_KEYFRAMES = f"{ROOT}/*/*/keyframe/*"
ALL_ALIGNMENTS = f"{ROOT}/*/{MAP}/alignment/*/*/*"


def parse_device_key(key: str) -> tuple[str, str, str]:
    """(space, device, rest) of a per-device key expression such as ``arcoord/s/d/pose``."""
    parts = str(key).split("/", 3)
    if len(parts) < 4 or parts[0] != ROOT:
        raise KeyExprError(f"{key!r} is not a per-device arcoord key")
    return parts[1], parts[2], parts[3]

"""The anchor messages of protocol version 2 (PROTOCOL.md), pure: device requests checked and turned into the
global map's ``AnchorRequest``; its ``Anchor``s and ``AnchorReply``s turned into the JSON a device reads.

Everything a device sends is checked here before the bus, so a bad request is answered ``invalid`` with the
field at fault and never reaches the global map; the session's space and device come from its token, never
from the message.
"""

from __future__ import annotations

import base64
import binascii
import json
import math

from arcoord.common import keys
from arcoord.common.errors import BusError, KeyExprError, WireError
from arcoord.common.limits import MAX_ANCHOR_ATTRIBUTE_CHARS as MAX_ATTRIBUTE_CHARS
from arcoord.common.limits import MAX_ANCHOR_ATTRIBUTES as MAX_ATTRIBUTES
from arcoord.common.limits import MAX_ANCHOR_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES
from arcoord.common.pb import bus_pb2

MAX_PAYLOAD_B64_CHARS = 4 * math.ceil(MAX_PAYLOAD_BYTES / 3)
MAX_REQUEST_ID_CHARS = 64
MAX_ETAG_CHARS = 256
UNIT_QUATERNION_TOLERANCE = 1e-3  # |q| within this of 1: float32 clients are far closer, a wrong q far off
MAX_FRAME_SEQ = 2**64 - 1
REMOVAL_REASONS = ("deleted", "expired")  # the attachment of the global map's DELETE of an anchor key

REQUEST_OPS = {
    "anchor_host": bus_pb2.ANCHOR_OP_HOST,
    "anchor_resolve": bus_pb2.ANCHOR_OP_RESOLVE,
    "anchor_update": bus_pb2.ANCHOR_OP_UPDATE,
    "anchor_delete": bus_pb2.ANCHOR_OP_DELETE,
    "anchor_list": bus_pb2.ANCHOR_OP_LIST,
}
OP_NAMES = {op: kind.removeprefix("anchor_") for kind, op in REQUEST_OPS.items()}
STATUS_NAMES = {
    bus_pb2.ANCHOR_STATUS_OK: "ok",
    bus_pb2.ANCHOR_STATUS_NOT_FOUND: "not_found",
    bus_pb2.ANCHOR_STATUS_CONFLICT: "conflict",
    bus_pb2.ANCHOR_STATUS_INVALID: "invalid",
    bus_pb2.ANCHOR_STATUS_QUOTA: "quota",
    bus_pb2.ANCHOR_STATUS_NOT_PLACED: "not_placed",
}
INVALID = STATUS_NAMES[bus_pb2.ANCHOR_STATUS_INVALID]  # the gateway's checks answer it too
UNAVAILABLE, BUSY = "unavailable", "busy"  # the gateway's own: no answer from the global map; too many outstanding
STATUSES = (*STATUS_NAMES.values(), UNAVAILABLE, BUSY)


class InvalidAnchorRequest(WireError):
    """A device's anchor request that fails a check; ``field`` names what is wrong."""

    reason = "invalid"

    def __init__(self, field: str, message: str, request_id: str | None = None):
        super().__init__(f"{field}: {message}")
        self.field, self.request_id = field, request_id


# ---------------------------------------------------------------------------------------------- device -> bus


def parse_request(message: dict, space: str, device: str) -> tuple[str, bus_pb2.AnchorRequest]:
    """(request_id, the global map's request) of an ``anchor_*`` message of ``space``/``device``'s session."""
    kind = message.get("type")
    if kind not in REQUEST_OPS:
        raise InvalidAnchorRequest("type", f"{kind!r} is not an anchor request")
    request_id = message.get("request_id")
    if not isinstance(request_id, str) or not 0 < len(request_id) <= MAX_REQUEST_ID_CHARS:
        raise InvalidAnchorRequest("request_id", f"must be a string of 1-{MAX_REQUEST_ID_CHARS} characters")
    op = REQUEST_OPS[kind]
    request = bus_pb2.AnchorRequest(op=op, space=space, device=device)
    try:
        _fill(request, op, message)
    except InvalidAnchorRequest as exc:
        exc.request_id = request_id
        raise
    return request_id, request


def _fill(request: bus_pb2.AnchorRequest, op: int, message: dict) -> None:
    # A field absent and a field null are the same: JSON encoders of typed languages write nulls.
    if op == bus_pb2.ANCHOR_OP_LIST:
        return
    anchor_id = message.get("anchor_id")
    if anchor_id is not None or op != bus_pb2.ANCHOR_OP_HOST:
        if anchor_id is None:
            raise InvalidAnchorRequest("anchor_id", "missing")
        if op != bus_pb2.ANCHOR_OP_HOST or anchor_id != "":  # HOST: "" asks the global map to make one
            try:
                keys.check_id(anchor_id, "anchor_id")
            except KeyExprError as exc:
                raise InvalidAnchorRequest("anchor_id", str(exc).removeprefix("anchor_id ")) from None
        request.anchor_id = anchor_id
    if op in (bus_pb2.ANCHOR_OP_UPDATE, bus_pb2.ANCHOR_OP_DELETE):
        if_match = message.get("if_match")
        if if_match is not None:
            if not isinstance(if_match, str) or len(if_match) > MAX_ETAG_CHARS:
                raise InvalidAnchorRequest("if_match", f"must be an etag string of at most {MAX_ETAG_CHARS} characters")
            request.if_match = if_match
    if op not in (bus_pb2.ANCHOR_OP_HOST, bus_pb2.ANCHOR_OP_UPDATE):
        return
    frame_seq, T_cam_anchor = message.get("frame_seq"), message.get("T_cam_anchor")
    if op == bus_pb2.ANCHOR_OP_HOST or frame_seq is not None or T_cam_anchor is not None:
        for name, value in (("frame_seq", frame_seq), ("T_cam_anchor", T_cam_anchor)):
            if value is None:
                raise InvalidAnchorRequest(name, "missing (a pose is frame_seq and T_cam_anchor together)")
        if not isinstance(frame_seq, int) or isinstance(frame_seq, bool) or not 0 <= frame_seq <= MAX_FRAME_SEQ:
            raise InvalidAnchorRequest("frame_seq", "must be an integer frame number >= 0")
        request.frame_seq = frame_seq
        request.T_cam_anchor.CopyFrom(parse_pose(T_cam_anchor, "T_cam_anchor"))
    payload = message.get("payload_b64")
    if payload is not None:
        request.payload = _payload(payload)
    ttl_s = message.get("ttl_s")
    if ttl_s is not None:
        if not _finite(ttl_s) or ttl_s < 0:
            raise InvalidAnchorRequest("ttl_s", "must be a finite number of seconds >= 0 (0: the default)")
        request.ttl_s = float(ttl_s)
    attributes = message.get("attributes")
    if attributes is not None:
        request.attributes.update(_attributes(attributes))
    if op == bus_pb2.ANCHOR_OP_UPDATE:
        replace = message.get("replace_attributes")
        if replace is not None:
            if not isinstance(replace, bool):
                raise InvalidAnchorRequest("replace_attributes", "must be true or false")
            request.replace_attributes = replace


def _finite(value) -> bool:
    """A JSON number that is a finite double (JSON integers may be longer than any double)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def parse_pose(value, field: str) -> bus_pb2.Pose:
    """A JSON pose {"position_m": [x, y, z], "quat_wxyz": [w, x, y, z]}: finite, the quaternion unit (normalised)."""
    if not isinstance(value, dict):
        raise InvalidAnchorRequest(field, 'must be {"position_m": [x, y, z], "quat_wxyz": [w, x, y, z]}')
    position, quat = value.get("position_m"), value.get("quat_wxyz")
    for name, item, n in (("position_m", position, 3), ("quat_wxyz", quat, 4)):
        if not isinstance(item, list) or len(item) != n or not all(_finite(v) for v in item):
            raise InvalidAnchorRequest(f"{field}.{name}", f"must be a list of {n} finite numbers")
    norm = math.sqrt(sum(float(v) * float(v) for v in quat))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
        raise InvalidAnchorRequest(f"{field}.quat_wxyz", f"must be a unit quaternion (its norm is {norm:.6g})")
    pose = bus_pb2.Pose(qw=quat[0] / norm, qx=quat[1] / norm, qy=quat[2] / norm, qz=quat[3] / norm)
    pose.position_m.x, pose.position_m.y, pose.position_m.z = (float(v) for v in position)
    return pose


def _payload(value) -> bytes:
    if not isinstance(value, str) or len(value) > MAX_PAYLOAD_B64_CHARS:
        raise InvalidAnchorRequest("payload_b64", f"must be base64 of at most {MAX_PAYLOAD_BYTES} bytes")
    try:
        payload = base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise InvalidAnchorRequest("payload_b64", "is not base64 (RFC 4648, with padding)") from None
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InvalidAnchorRequest("payload_b64", f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}")
    return payload


def _attributes(value) -> dict[str, str]:
    if not isinstance(value, dict) or len(value) > MAX_ATTRIBUTES:
        raise InvalidAnchorRequest("attributes", f"must be an object of at most {MAX_ATTRIBUTES} entries")
    for name, item in value.items():
        if not name or len(name) > MAX_ATTRIBUTE_CHARS or not isinstance(item, str) or len(item) > MAX_ATTRIBUTE_CHARS:
            raise InvalidAnchorRequest(
                "attributes", f"{name[:40]!r}: names and values are strings of at most {MAX_ATTRIBUTE_CHARS} "
                "characters (names not empty)"
            )
    return dict(value)


# ---------------------------------------------------------------------------------------------- bus -> device


def pose_json(pose: bus_pb2.Pose) -> dict:
    p = pose.position_m
    return {"position_m": [p.x, p.y, p.z], "quat_wxyz": [pose.qw, pose.qx, pose.qy, pose.qz]}


def checked_anchor(anchor: bus_pb2.Anchor, space: str, anchor_id: str | None = None) -> str:
    """The id of a global map's ``anchor`` of ``space`` (published on ``anchor_id``'s key, if given), checked.

    ``BusError`` if it names another space or anchor than its key, or cannot be shown to a device.
    """
    if anchor.space and anchor.space != space:
        raise BusError(f"anchor of space {anchor.space!r} on space {space!r}'s key")
    if anchor_id is not None and anchor.anchor_id and anchor.anchor_id != anchor_id:
        raise BusError(f"anchor {anchor.anchor_id!r} on anchor {anchor_id!r}'s key")
    anchor_id = anchor_id or anchor.anchor_id
    try:
        keys.check_id(anchor_id, "anchor")
    except KeyExprError as exc:
        raise BusError(str(exc)) from None
    pose = anchor.T_global_anchor
    numbers = (pose.position_m.x, pose.position_m.y, pose.position_m.z, pose.qw, pose.qx, pose.qy, pose.qz)
    if not all(math.isfinite(v) for v in numbers):
        raise BusError(f"anchor {anchor_id!r} has a pose that is not finite")
    if len(anchor.payload) > MAX_PAYLOAD_BYTES:
        raise BusError(f"anchor {anchor_id!r} has a payload of {len(anchor.payload)} bytes")
    return anchor_id


def anchor_json(anchor: bus_pb2.Anchor, anchor_id: str | None = None) -> dict:
    """What a device reads of an anchor (``checked_anchor`` first)."""
    return {
        "anchor_id": anchor_id or anchor.anchor_id,
        "T_global_anchor": pose_json(anchor.T_global_anchor),
        "payload_b64": base64.b64encode(anchor.payload).decode(),
        "attributes": dict(sorted(anchor.attributes.items())),
        "created_by": anchor.created_by,
        "expires_at_ms": anchor.expires_unix_ms,
        "updated_at_ms": anchor.updated_unix_ms,
        "etag": anchor.etag,
        "version": anchor.version,
    }


def anchor_message(anchor: bus_pb2.Anchor, anchor_id: str | None = None) -> dict:
    return {"type": "anchor", "anchor": anchor_json(anchor, anchor_id)}


def removal_reason(attachment: bytes | None) -> str:
    """The reason of an anchor DELETE from its attachment ("deleted" unless it says "expired")."""
    reason = (attachment or b"").decode("ascii", "replace")
    return reason if reason in REMOVAL_REASONS else "deleted"


def removed_message(anchor_id: str, reason: str) -> dict:
    return {"type": "anchor_removed", "anchor_id": anchor_id, "reason": reason}


def synced_message(count: int, answered: bool) -> dict:
    return {"type": "anchors_synced", "count": count, "answered": answered}


def result_message(request_id: str | None, status: str, message: str = "", anchor: dict | None = None,
                   anchors: list | None = None, more: bool = False) -> dict:
    return {"type": "anchor_result", "request_id": request_id, "status": status, "message": message,
            "anchor": anchor, "anchors": anchors or [], "more": more}


def reply_results(request_id: str, op: int, reply: bus_pb2.AnchorReply, space: str,
                  max_bytes: int) -> tuple[str, list[dict]]:
    """(status, the ``anchor_result`` messages) answering a request with the global map's ``reply``.

    A LIST's anchors are split over messages of at most ``max_bytes`` each, every one but the last ``more``;
    the other ops answer with their one anchor (if any) in ``anchor``. ``BusError`` for an anchor of another space.
    """
    status = STATUS_NAMES.get(reply.status)
    if status is None:
        return UNAVAILABLE, [result_message(request_id, UNAVAILABLE, f"the global map answered status {reply.status}")]
    shown = [anchor_json(a, checked_anchor(a, space)) for a in reply.anchors]
    if op != bus_pb2.ANCHOR_OP_LIST:
        return status, [result_message(request_id, status, reply.message, shown[0] if shown else None)]
    room = max_bytes - len(json.dumps(result_message(request_id, status, reply.message, more=True))) - 16
    chunks: list[list[dict]] = [[]]
    used = 0
    for item in shown:
        size = len(json.dumps(item)) + 2
        if chunks[-1] and used + size > room:
            chunks.append([])
            used = 0
        chunks[-1].append(item)
        used += size
    return status, [
        result_message(request_id, status, reply.message, None, chunk, more=i < len(chunks) - 1)
        for i, chunk in enumerate(chunks)
    ]

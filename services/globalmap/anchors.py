"""A space's anchors: virtual objects with a pose, kept relative to the keyframe nearest their host.

Pure (numpy): no bus, no threads. An anchor is stored as ``T_node_anchor``: its pose in the camera frame of a
graph node (the host's keyframe nearest the camera that placed it), so it moves with the map when the graph is
optimised again; ``T_global_anchor`` is what the last placement gave. An anchor on no node (every node it could
sit on went with a deleted device and none was left to move it to) keeps its global pose. Lifetimes are absolute
(Unix ms), the etag changes with every update an application makes (not with a move of the map), the version with
both.
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from arcoord.common.errors import ArcoordError, KeyExprError
from arcoord.common.keys import check_id
from arcoord.common.limits import MAX_ANCHOR_ATTRIBUTE_CHARS as MAX_ATTRIBUTE_CHARS
from arcoord.common.limits import MAX_ANCHOR_ATTRIBUTES as MAX_ATTRIBUTES
from arcoord.common.limits import MAX_ANCHOR_PAYLOAD_BYTES as MAX_PAYLOAD_BYTES


class AnchorError(ArcoordError):
    """An anchor request the space refuses; ``status`` is the bus's AnchorStatus name without its prefix."""

    def __init__(self, status: str, message: str):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True, eq=False)
class Anchor:
    anchor_id: str
    node_id: int | None  # the node it is kept relative to (None: fixed in the global frame)
    T_node_anchor: np.ndarray | None
    T_global_anchor: np.ndarray
    created_by: str
    created_unix_ms: int
    updated_unix_ms: int
    expires_unix_ms: int  # 0: never
    etag: str
    version: int
    payload: bytes = b""
    attributes: Mapping[str, str] = field(default_factory=dict)


def new_etag() -> str:
    return secrets.token_hex(8)


def check_payload(payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise AnchorError("INVALID", f"payload of {len(payload)} bytes: at most {MAX_PAYLOAD_BYTES}")
    return bytes(payload)


def check_attributes(attributes: Mapping[str, str]) -> dict[str, str]:
    if len(attributes) > MAX_ATTRIBUTES:
        raise AnchorError("INVALID", f"{len(attributes)} attributes: at most {MAX_ATTRIBUTES}")
    for key, value in attributes.items():
        if not key or len(key) > MAX_ATTRIBUTE_CHARS or len(value) > MAX_ATTRIBUTE_CHARS:
            raise AnchorError("INVALID", f"attribute {key[:40]!r}: keys 1-{MAX_ATTRIBUTE_CHARS} characters, "
                                         f"values at most {MAX_ATTRIBUTE_CHARS}")  # fmt: skip
    return dict(attributes)


def check_ttl(ttl_s: float) -> float:
    if not np.isfinite(ttl_s) or ttl_s < 0:
        raise AnchorError("INVALID", f"ttl_s {ttl_s} must be a finite number of seconds >= 0")
    return float(ttl_s)


def check_anchor_id(anchor_id: str) -> str:
    try:
        return check_id(anchor_id, "anchor")
    except KeyExprError as exc:
        raise AnchorError("INVALID", str(exc)) from None


def check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, float)
    R = T[:3, :3]
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise AnchorError("INVALID", f"{what} is not a finite rigid transform")
    return T


class AnchorBook:
    """The live anchors of one space, at most ``max_anchors``."""

    def __init__(self, max_anchors: int, default_ttl_s: float):
        self.max_anchors = int(max_anchors)
        self.default_ttl_s = float(default_ttl_s)
        self._anchors: dict[str, Anchor] = {}

    def __len__(self) -> int:
        return len(self._anchors)

    def get(self, anchor_id: str) -> Anchor:
        anchor = self._anchors.get(anchor_id)
        if anchor is None:
            raise AnchorError("NOT_FOUND", f"no anchor {anchor_id!r} in this space")
        return anchor

    def all(self) -> list[Anchor]:
        return sorted(self._anchors.values(), key=lambda a: a.anchor_id)

    def host(
        self, anchor_id: str, node_id: int | None, T_node_anchor: np.ndarray | None, T_global_anchor: np.ndarray,
        created_by: str, now_unix_ms: int, ttl_s: float = 0.0, payload: bytes = b"",
        attributes: Mapping[str, str] | None = None,
    ) -> Anchor:  # fmt: skip
        """A new anchor (``anchor_id`` "" makes one); ``AnchorError`` CONFLICT if the id is live, QUOTA when full."""
        payload, attributes, ttl_s = check_payload(payload), check_attributes(attributes or {}), check_ttl(ttl_s)
        if anchor_id:
            check_anchor_id(anchor_id)
            if anchor_id in self._anchors:
                raise AnchorError("CONFLICT", f"anchor {anchor_id!r} exists (update it, or host another id)")
        else:
            anchor_id = f"a-{secrets.token_hex(6)}"
        if len(self._anchors) >= self.max_anchors:
            raise AnchorError("QUOTA", f"the space holds its maximum of {self.max_anchors} live anchors")
        ttl = ttl_s or self.default_ttl_s
        anchor = Anchor(
            anchor_id, node_id, None if T_node_anchor is None else np.array(T_node_anchor, float),
            np.array(T_global_anchor, float), created_by, now_unix_ms, now_unix_ms, now_unix_ms + int(round(ttl * 1e3)),
            new_etag(), 1, payload, attributes,
        )  # fmt: skip
        self._anchors[anchor_id] = anchor
        return anchor

    def update(
        self, anchor_id: str, now_unix_ms: int, if_match: str = "", place: tuple | None = None,
        payload: bytes | None = None, ttl_s: float = 0.0, attributes: Mapping[str, str] | None = None,
        replace_attributes: bool = False,
    ) -> Anchor:  # fmt: skip
        """Change what is given (``place``: (node_id, T_node_anchor, T_global_anchor)); a new etag."""
        anchor = self._check_match(anchor_id, if_match)
        changes: dict = {}
        if place is not None:
            node_id, T_node_anchor, T_global_anchor = place
            changes.update(node_id=node_id, T_node_anchor=T_node_anchor, T_global_anchor=np.array(T_global_anchor))
        if payload is not None:
            changes["payload"] = check_payload(payload)
        if ttl_s:
            changes["expires_unix_ms"] = now_unix_ms + int(round(check_ttl(ttl_s) * 1e3))
        if attributes is not None:
            merged = dict(attributes) if replace_attributes else {**anchor.attributes, **attributes}
            changes["attributes"] = check_attributes(merged)
        updated = replace(anchor, **changes, updated_unix_ms=now_unix_ms, etag=new_etag(), version=anchor.version + 1)
        self._anchors[anchor_id] = updated
        return updated

    def delete(self, anchor_id: str, if_match: str = "") -> Anchor:
        anchor = self._check_match(anchor_id, if_match)
        del self._anchors[anchor_id]
        return anchor

    def _check_match(self, anchor_id: str, if_match: str) -> Anchor:
        anchor = self.get(anchor_id)
        if if_match and if_match != anchor.etag:
            raise AnchorError("CONFLICT", f"anchor {anchor_id!r} has etag {anchor.etag}, not {if_match}")
        return anchor

    def expire(self, now_unix_ms: int) -> list[Anchor]:
        """Remove (and return) the anchors whose lifetime ended."""
        gone = [a for a in self._anchors.values() if a.expires_unix_ms and a.expires_unix_ms <= now_unix_ms]
        for anchor in gone:
            del self._anchors[anchor.anchor_id]
        return gone

    def replace(self, anchor: Anchor) -> None:
        """Put an anchor back as it is (restoring a saved space)."""
        self._anchors[anchor.anchor_id] = anchor

    def follow(self, estimate: Callable[[int], np.ndarray | None], min_move_m: float = 1e-3,
               min_move_deg: float = 0.05) -> list[Anchor]:  # fmt: skip
        """Move every anchor with its node's new estimate (T_global_cam); the anchors that moved noticeably."""
        moved = []
        for anchor in list(self._anchors.values()):
            if anchor.node_id is None:
                continue
            T_global_node = estimate(anchor.node_id)
            if T_global_node is None:
                continue
            T = T_global_node @ anchor.T_node_anchor
            step_m = float(np.linalg.norm(T[:3, 3] - anchor.T_global_anchor[:3, 3]))
            cos = np.clip((np.trace(anchor.T_global_anchor[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)
            if step_m < min_move_m and np.degrees(np.arccos(cos)) < min_move_deg:
                continue
            updated = replace(anchor, T_global_anchor=T, version=anchor.version + 1)
            self._anchors[anchor.anchor_id] = updated
            moved.append(updated)
        return moved

    def rehome(self, folded: Mapping[int, tuple[int, np.ndarray]]) -> list[Anchor]:
        """Anchors on folded nodes go to their keepers (``folded``: node -> (keeper, T_keeper_node)), where they
        are; the anchors moved."""
        out = []
        for anchor in list(self._anchors.values()):
            if anchor.node_id not in folded:
                continue
            keeper, T_keeper_node = folded[anchor.node_id]
            updated = replace(anchor, node_id=keeper, T_node_anchor=T_keeper_node @ anchor.T_node_anchor)
            self._anchors[anchor.anchor_id] = updated
            out.append(updated)
        return out

    def reattach(self, lost_nodes: set[int], nearest: Callable[[np.ndarray], tuple[int, np.ndarray] | None]
                 ) -> list[Anchor]:  # fmt: skip
        """Anchors on ``lost_nodes`` move to the node ``nearest(T_global_anchor)`` gives ((node, T_global_node) or
        None: kept fixed in the global frame), keeping their global pose; the anchors re-attached."""
        out = []
        for anchor in list(self._anchors.values()):
            if anchor.node_id not in lost_nodes:
                continue
            found = nearest(anchor.T_global_anchor)
            if found is None:
                updated = replace(anchor, node_id=None, T_node_anchor=None)
            else:
                node_id, T_global_node = found
                T_node_anchor = np.linalg.inv(T_global_node) @ anchor.T_global_anchor
                updated = replace(anchor, node_id=node_id, T_node_anchor=T_node_anchor)
            self._anchors[anchor.anchor_id] = updated
            out.append(updated)
        return out

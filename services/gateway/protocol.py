"""Pure parts of the device protocol's versions (PROTOCOL.md): which version a session speaks, and the alignment
state a version 2 device is told about. No asyncio and no Zenoh here: the service wraps them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from arcoord.common.errors import WireError

SUPPORTED_PROTOCOLS = (3, 2, 1)  # what this gateway speaks, preferred first
LEGACY_PROTOCOLS = (1,)  # what a hello without "protocols" offers: the clients that predate version 2
MAX_OFFERED_PROTOCOLS = 16
ANCHOR_PROTOCOL = 2  # the first version with alignment and anchor messages
CONNECTION_KEY_PROTOCOL = 3  # the first version whose datagrams are keyed per connection (the welcome's nonce)
# Control messages nest 4 levels at most; far deeper JSON is an attack on the parser (json.loads recurses:
# 60,000 brackets raise RecursionError), refused before anything reads it.
MAX_JSON_DEPTH = 32


class ProtocolMismatch(WireError):
    """The hello's ``protocols`` is malformed or shares no version with the gateway (close 4406)."""

    reason = "protocol"


class ControlRefused(WireError):
    """A control message the gateway does not take (counted by ``reason``; the connection lives on)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class MessageTooDeep(WireError):
    """A control message nested deeper than ``MAX_JSON_DEPTH`` (close 1008)."""

    reason = "too_deep"


def json_depth(value, limit: int = MAX_JSON_DEPTH) -> int:
    """How deeply lists and objects nest in ``value`` (a scalar is 0), counted no further than ``limit + 1``."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        item, depth = todo.pop()
        if isinstance(item, dict | list):
            depth += 1
            deepest = max(deepest, depth)
            if deepest > limit:
                break
            todo.extend((child, depth) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def parse_message(text: str):
    """The JSON value of one control message: ``ValueError`` if it is not JSON, ``MessageTooDeep`` if it nests
    deeper than ``MAX_JSON_DEPTH``."""
    try:
        value = json.loads(text)
    except RecursionError:
        raise MessageTooDeep(f"JSON nested deeper than {MAX_JSON_DEPTH} levels") from None
    if json_depth(value) > MAX_JSON_DEPTH:
        raise MessageTooDeep(f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
    return value


def negotiate(offered, supported: tuple[int, ...] = SUPPORTED_PROTOCOLS) -> int:
    """The first version of ``offered`` (the hello's ``protocols``, None when absent) that ``supported`` holds."""
    if offered is None:
        offered = list(LEGACY_PROTOCOLS)
    if (
        not isinstance(offered, list) or not 0 < len(offered) <= MAX_OFFERED_PROTOCOLS
        or any(not isinstance(v, int) or isinstance(v, bool) for v in offered)
    ):
        raise ProtocolMismatch(
            f"protocols must be a list of 1-{MAX_OFFERED_PROTOCOLS} integers, preferred first; got {offered!r:.40}"
        )
    for version in offered:
        if version in supported:
            return version
    raise ProtocolMismatch(
        f"no protocol version in common: the client speaks {offered}, the gateway {list(supported)}"
    )


@dataclass(frozen=True)
class AlignmentState:
    """Whether a device is placed in its space's frame, as its own selected poses say."""

    aligned: bool = False
    version: int = 0  # the poses' alignment_version: changes whenever the device's placement does
    error_m: float = 0.0  # the poses' global_error_m (1 sigma), 0 if none

    @classmethod
    def of_pose(cls, pose) -> AlignmentState:
        """The state a ``SelectedPose`` reports."""
        error_m = float(pose.global_error_m)
        return cls(bool(pose.global_valid), int(pose.alignment_version), error_m if math.isfinite(error_m) else 0.0)

    def differs(self, other: AlignmentState) -> bool:
        """Whether a device must be told: a change of ``error_m`` alone comes with every pose, so it does not count."""
        return (self.aligned, self.version) != (other.aligned, other.version)

    def message(self) -> dict:
        return {"type": "alignment", "aligned": self.aligned, "version": self.version, "error_m": self.error_m}

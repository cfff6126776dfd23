"""Pure parts of the device protocol's versions (PROTOCOL.md): which version a session speaks, and the alignment
state a version 2 device is told about. No asyncio and no Zenoh here: the service wraps them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from arcoord.common.errors import WireError

SUPPORTED_PROTOCOLS = (2, 1)  # what this gateway speaks, preferred first
LEGACY_PROTOCOLS = (1,)  # what a hello without "protocols" offers: the clients that predate version 2
MAX_OFFERED_PROTOCOLS = 16
ANCHOR_PROTOCOL = 2  # the first version with alignment and anchor messages


class ProtocolMismatch(WireError):
    """The hello's ``protocols`` is malformed or shares no version with the gateway (close 4406)."""

    reason = "protocol"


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

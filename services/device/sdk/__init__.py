"""The device SDK: registration, the gateway connection (frames up, poses down; the space's anchors and the
device's alignment with protocol version 2), H.264 encoding and the conversions from ARKit's and ARCore's
conventions to arcoord's."""

from arcoord.device.sdk.anchors import Alignment, Anchor, AnchorError
from arcoord.device.sdk.client import (
    ConnectionFailed,
    DeviceClient,
    DeviceClock,
    FrameTimes,
    ReceivedPose,
    Registration,
    register,
)

__all__ = [
    "Alignment", "Anchor", "AnchorError", "ConnectionFailed", "DeviceClient", "DeviceClock", "FrameTimes",
    "ReceivedPose", "Registration", "register",
]

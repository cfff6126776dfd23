"""The device SDK: registration, the gateway connection (frames up, poses down), H.264 encoding and the
conversions from ARKit's and ARCore's conventions to arcoord's."""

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
    "ConnectionFailed", "DeviceClient", "DeviceClock", "FrameTimes", "ReceivedPose", "Registration", "register",
]

"""A simulated device: streams a EuRoC folder to a gateway in real time through the SDK."""

from arcoord.device.simulator.streamer import FrameRecord, StreamResult, stream_sequence

__all__ = ["FrameRecord", "StreamResult", "stream_sequence"]

"""H.264 encoding of gray camera frames on the device, with PyAV's libx264, tuned for latency.

``tune=zerolatency`` (no look-ahead, no frame threading), no B-frames, one access unit out per
frame in, constant-bitrate-ish VBV (default 3.5 Mbit/s), an IDR at least every ``keyint`` frames
and on request (``force_keyframe``), repeated SPS/PPS so a decoder can join at any IDR.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import av
import numpy as np

from arcoord.common.errors import ArcoordError


@dataclass(frozen=True)
class EncoderSettings:
    width: int = 640
    height: int = 480
    rate_hz: float = 30.0
    bitrate_bps: int = 3_500_000
    keyint: int = 30  # frames between IDRs: at most one second at the frame rate
    preset: str = "ultrafast"


@dataclass(frozen=True)
class EncodedFrame:
    access_unit: bytes  # Annex B
    keyframe: bool
    pts: int


class H264Encoder:
    """Gray8 frames in, one H.264 access unit out per frame."""

    def __init__(self, settings: EncoderSettings = EncoderSettings()):
        if settings.keyint > round(settings.rate_hz) or settings.keyint < 1:
            raise ArcoordError(f"keyint {settings.keyint} must be 1..{round(settings.rate_hz)} (at most one second)")
        self.settings = settings
        codec = av.CodecContext.create("libx264", "w")
        codec.width, codec.height = settings.width, settings.height
        codec.pix_fmt = "yuv420p"
        codec.time_base = Fraction(1, 90_000)
        codec.framerate = Fraction(round(settings.rate_hz * 1000), 1000)
        codec.bit_rate = settings.bitrate_bps
        codec.gop_size = settings.keyint
        codec.max_b_frames = 0
        kbps = settings.bitrate_bps // 1000
        codec.options = {
            "preset": settings.preset,
            "tune": "zerolatency",
            "x264-params": (
                f"keyint={settings.keyint}:min-keyint={settings.keyint}:scenecut=0:bframes=0:repeat-headers=1:"
                f"vbv-maxrate={kbps}:vbv-bufsize={max(kbps // 15, 1)}:threads=1:sliced-threads=0:rc-lookahead=0"
            ),
        }
        codec.open()
        self._codec = codec
        self._pts = 0
        self._force_key = False
        self._chroma = np.full((settings.height // 2, settings.width // 2), 128, np.uint8)

    def force_keyframe(self) -> None:
        """Make the next frame an IDR (the decoder asked for one)."""
        self._force_key = True

    def encode(self, gray: np.ndarray) -> EncodedFrame:
        s = self.settings
        if gray.shape != (s.height, s.width) or gray.dtype != np.uint8:
            raise ArcoordError(f"encoder expects uint8 {s.height}x{s.width} gray, got {gray.dtype} {gray.shape}")
        frame = av.VideoFrame(s.width, s.height, "yuv420p")
        _copy_plane(frame.planes[0], gray)
        _copy_plane(frame.planes[1], self._chroma)
        _copy_plane(frame.planes[2], self._chroma)
        frame.pts = self._pts
        self._pts += round(90_000 / s.rate_hz)
        if self._force_key:
            frame.pict_type = av.video.frame.PictureType.I
            self._force_key = False
        packets = self._codec.encode(frame)
        if len(packets) != 1:
            raise ArcoordError(f"libx264 gave {len(packets)} packets for one frame (expected exactly one)")
        packet = packets[0]
        return EncodedFrame(bytes(packet), bool(packet.is_keyframe), int(packet.pts or 0))

    def close(self) -> None:
        try:
            self._codec.encode(None)
        except av.error.EOFError:
            pass


def _copy_plane(plane, values: np.ndarray) -> None:
    rows, cols = values.shape
    buffer = np.frombuffer(plane, np.uint8).reshape(rows, plane.line_size)
    buffer[:, :cols] = values

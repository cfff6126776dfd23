"""H.264 access units to gray frames, the blur metric, and the IMU slice of each frame: no bus, no threads.

``H264Decoder`` wraps FFmpeg's decoder (PyAV) single-threaded with ``low_delay``, so one access unit in
gives its picture out at once (the device's encoder makes no B-frames). A corrupt access unit raises
``DecodeError``; the decoder then skips every access unit up to the next IDR, where it starts afresh. An access
unit whose SPS declares a picture over the limits raises ``RefusedError`` before FFmpeg sees it (FFmpeg
allocates the declared picture before it reads a slice).
"""

from __future__ import annotations

import threading

import av
import av.codec.context
import cv2
import numpy as np

from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.errors import ArcoordError
from arcoord.decoder.sps import MAX_DIMENSION_PX, MAX_FRAME_PIXELS, SpsError, SpsSize, declared_sizes

NAL_IDR_SLICE = 5


class DecodeError(ArcoordError):
    """An access unit that does not decode to a clean picture (garbage, truncated, or missing references)."""


class RefusedError(DecodeError):
    """An access unit refused before decoding; ``reason`` is ``declared_size`` (its SPS declares a picture over
    the limits) or ``bad_sps`` (its SPS does not parse)."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def declared_size_problem(
    size: SpsSize, frame_size: tuple[int, int] | None, max_pixels: int = MAX_FRAME_PIXELS
) -> str | None:
    """Why a stream declaring ``size`` may not be decoded (None: it may), given the device's registered
    (width, height) ``frame_size`` (None: any size up to ``max_pixels`` coded pixels)."""
    coded = f"{size.coded_width}x{size.coded_height}"
    if max(size.coded_width, size.coded_height) > MAX_DIMENSION_PX:
        return f"declares {coded} coded pixels, over {MAX_DIMENSION_PX} a side"
    if size.coded_width * size.coded_height > max_pixels:
        return f"declares {coded} coded pixels, over the {max_pixels} allowed"
    if frame_size is not None:
        width, height = frame_size
        if (size.width, size.height) != (width, height):
            return f"declares {size.width}x{size.height}, the device registered {width}x{height}"
        # whole macroblocks, and pairs of them in height for field coding: no more may be coded
        if size.coded_width > -(-width // 16) * 16 or size.coded_height > -(-height // 32) * 32:
            return f"declares {coded} coded pixels for a {width}x{height} picture"
    return None


def nal_unit_types(access_unit: bytes) -> list[int]:
    """The NAL unit types of an Annex B access unit, in order (5 = IDR slice, 7 = SPS, 8 = PPS)."""
    types = []
    i, n = 0, len(access_unit)
    while True:
        i = access_unit.find(b"\x00\x00\x01", i)
        if i < 0 or i + 3 >= n:
            return types
        types.append(access_unit[i + 3] & 0x1F)
        i += 3


def is_idr(access_unit: bytes) -> bool:
    """Whether the access unit holds an IDR slice (a decoder can start there)."""
    return NAL_IDR_SLICE in nal_unit_types(access_unit)


class H264Decoder:
    """Annex B access units in, gray8 pictures out, one for one; waits for an IDR at start and after errors.

    ``frame_size`` (width, height), when given, is the only size a stream may declare; ``max_pixels`` bounds
    the coded size of any stream.
    """

    def __init__(self, frame_size: tuple[int, int] | None = None, max_pixels: int = MAX_FRAME_PIXELS) -> None:
        self._codec: av.CodecContext | None = None
        self.frame_size = frame_size
        self.max_pixels = int(max_pixels)
        self.awaiting_idr = True  # nothing decodable until an IDR comes
        self.refused = 0  # access units refused before FFmpeg saw them

    def _open(self) -> av.CodecContext:
        codec = av.CodecContext.create("h264", "r")
        codec.thread_count = 1  # frame threads would hold pictures back by one frame per thread
        codec.thread_type = av.codec.context.ThreadType.NONE
        codec.flags |= av.codec.context.Flags.low_delay
        codec.open()
        return codec

    def decode(self, access_unit: bytes) -> np.ndarray | None:
        """The picture of ``access_unit`` as a (height, width) uint8 array, or None while waiting for an IDR.

        Raises ``DecodeError`` when the access unit is corrupt; the decoder then waits for the next IDR.
        """
        if self.awaiting_idr and not is_idr(access_unit):
            return None
        self._check_declared_size(access_unit)
        if self.awaiting_idr:
            self._codec = self._open()  # a fresh decoder: nothing of the broken stream survives
            self.awaiting_idr = False
        try:
            frames = self._codec.decode(av.Packet(access_unit))
        except (av.error.FFmpegError, ValueError) as exc:
            self._fail()
            raise DecodeError(f"corrupt access unit ({len(access_unit)} bytes): {exc}") from None
        if len(frames) != 1:
            self._fail()
            raise DecodeError(f"access unit of {len(access_unit)} bytes gave {len(frames)} pictures, not one")
        frame = frames[0]
        if frame.is_corrupt:
            self._fail()
            raise DecodeError(f"access unit of {len(access_unit)} bytes decoded to a corrupt picture")
        return _luma(frame)

    def _check_declared_size(self, access_unit: bytes) -> None:
        """Raise ``RefusedError`` when an SPS of ``access_unit`` declares a picture over the limits (every SPS
        FFmpeg may use went through here, so no later slice can make it allocate more)."""
        try:
            problems = [declared_size_problem(s, self.frame_size, self.max_pixels) for s in declared_sizes(access_unit)]
        except SpsError as exc:
            self._refuse()
            raise RefusedError(f"access unit of {len(access_unit)} bytes: {exc}", "bad_sps") from None
        problem = next((p for p in problems if p is not None), None)
        if problem is not None:
            self._refuse()
            raise RefusedError(f"access unit of {len(access_unit)} bytes {problem}", "declared_size")

    def _refuse(self) -> None:
        self.refused += 1
        self._fail()

    def _fail(self) -> None:
        self.awaiting_idr = True
        self._codec = None

    def close(self) -> None:
        self._codec = None


def _luma(frame: av.VideoFrame) -> np.ndarray:
    """The Y plane of a YUV picture (its gray image), copied out of FFmpeg's padded buffer."""
    plane = frame.planes[0]
    rows = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
    return np.ascontiguousarray(rows[:, : frame.width])


def blur_laplacian_var(gray: np.ndarray) -> float:
    """Variance of the Laplacian of ``gray`` (higher is sharper): the blur metric of every frame."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


class ImuSync:
    """Buffers a device's IMU samples and hands each frame the samples since the last frame handed out.

    A frame captured at ``t`` (camera clock) gets the samples whose camera-clock stamp
    ``stamp - timeshift`` lies in (t of the last frame handed out, t]: every sample goes to exactly one
    frame, and when frames are lost the next one reaches back to the last frame handed out. Stamps
    stay on the IMU's clock, as the device sent them. Samples that come after their frame was handed
    out are dropped and counted (``late``), and so are samples with a non-finite value (``nonfinite``: a NaN
    would poison every engine's integration); repeated stamps are dropped. Thread-safe.
    """

    def __init__(self, timeshift_cam_imu_ns: int = 0, max_samples: int = 20_000):
        self._shift_ns = int(timeshift_cam_imu_ns)
        self._max = int(max_samples)
        self._stamps = np.empty(0, np.int64)
        self._values = np.empty((0, 6), np.float64)  # gyro xyz, accel xyz
        self._last_frame_ns: int | None = None
        self._lock = threading.Lock()
        self.late = 0  # samples dropped because their frame was already handed out
        self.nonfinite = 0  # samples dropped because a value of theirs was NaN or infinite
        self.overflow = 0  # samples dropped because no frame came for max_samples samples

    def add(self, stamps_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray) -> int:
        """Buffer samples (any order; known stamps are ignored); return how many were kept."""
        stamps = np.asarray(stamps_ns, np.int64).reshape(-1)
        values = np.column_stack([np.asarray(gyro_rad_s, float).reshape(-1, 3), np.asarray(accel_m_s2, float)])
        finite = np.isfinite(values).all(axis=1)
        with self._lock:
            if not finite.all():
                self.nonfinite += int((~finite).sum())
                stamps, values = stamps[finite], values[finite]
            if self._last_frame_ns is not None:
                fresh = stamps - self._shift_ns > self._last_frame_ns
                self.late += int((~fresh).sum())
                stamps, values = stamps[fresh], values[fresh]
            if stamps.size == 0:
                return 0
            before = self._stamps.size
            all_stamps = np.concatenate([self._stamps, stamps])
            all_values = np.concatenate([self._values, values])
            unique, first = np.unique(all_stamps, return_index=True)  # sorted, first occurrence kept
            self._stamps, self._values = unique, all_values[first]
            if self._stamps.size > self._max:
                cut = self._stamps.size - self._max
                self.overflow += cut
                self._stamps, self._values = self._stamps[cut:], self._values[cut:]
            return int(self._stamps.size - before)

    def take(self, capture_ns: int) -> ImuSamples:
        """The samples of the frame captured at ``capture_ns`` (camera clock); empty if it is not newer."""
        capture_ns = int(capture_ns)
        with self._lock:
            if self._last_frame_ns is not None and capture_ns <= self._last_frame_ns:
                return ImuSamples(np.empty(0, np.int64), np.empty((0, 3)), np.empty((0, 3)))
            end = int(np.searchsorted(self._stamps - self._shift_ns, capture_ns, side="right"))
            stamps, values = self._stamps[:end], self._values[:end]
            self._stamps, self._values = self._stamps[end:], self._values[end:]
            self._last_frame_ns = capture_ns
        return ImuSamples(stamps, values[:, :3], values[:, 3:])

    @property
    def buffered(self) -> int:
        return int(self._stamps.size)

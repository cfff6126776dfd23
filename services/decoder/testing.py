"""Real parts for tests of the decoder and of what reads its output (engines, selector): a recorded H.264
stream of a camera panning over a photo, the gateway's and decoder's messages, and a bus inbox.
Imported by the conftests and tests of the decoder, engines and selector.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from arcoord.common.datasets.euroc import ImuSamples
from arcoord.common.pb import bus_pb2

T0_NS = 1_700_000_000_000_000_000


def panning_frames(n: int, width: int = 640, height: int = 480) -> list[np.ndarray]:
    """``n`` gray frames of a camera panning (4 px per frame) and drifting over scikit-image's coffee photo."""
    import skimage.data

    photo = cv2.cvtColor(skimage.data.coffee(), cv2.COLOR_RGB2GRAY)
    photo = cv2.resize(photo, (2 * width, 2 * height), interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(photo[40 + i : 40 + i + height, 4 * i : 4 * i + width]) for i in range(n)]


def imu_at(stamps_ns: np.ndarray) -> ImuSamples:
    """IMU samples at ``stamps_ns`` whose values follow their stamp (so each one is recognisable)."""
    t = (np.asarray(stamps_ns, np.int64) - T0_NS) * 1e-9
    gyro = np.column_stack([np.sin(t), np.cos(t), t])
    accel = np.column_stack([t, -t, np.full_like(t, 9.81)])
    return ImuSamples(stamps_ns, gyro, accel)


@dataclass
class Stream:
    """A device's recording: frames, their capture stamps, their access units, and the IMU."""

    frames: list[np.ndarray]
    stamps_ns: np.ndarray
    access_units: list[bytes]
    keyframes: list[bool]
    imu: ImuSamples


def record_stream(
    frames: list[np.ndarray], rate_hz: float = 30.0, keyint: int = 10, imu_rate_hz: float = 200.0
) -> Stream:
    """``frames`` encoded as the device SDK does, stamped at ``rate_hz``, with IMU from 30 ms before the first."""
    from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder

    height, width = frames[0].shape
    stamps = T0_NS + np.round(np.arange(len(frames)) * 1e9 / rate_hz).astype(np.int64)
    encoder = H264Encoder(EncoderSettings(width, height, rate_hz, keyint=keyint))
    encoded = [encoder.encode(f) for f in frames]
    encoder.close()
    imu_stamps = np.arange(stamps[0] - 30_000_000, stamps[-1] + 1, int(round(1e9 / imu_rate_hz)), dtype=np.int64)
    return Stream(frames, stamps, [e.access_unit for e in encoded], [e.keyframe for e in encoded], imu_at(imu_stamps))


def fill_imu(repeated, imu: ImuSamples) -> None:
    """Append ``imu`` to a repeated ``ImuSample`` field."""
    for t, g, a in zip(imu.stamps_ns.tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()):
        s = repeated.add(stamp_ns=t)
        s.gyro_rad_s.x, s.gyro_rad_s.y, s.gyro_rad_s.z = g
        s.accel_m_s2.x, s.accel_m_s2.y, s.accel_m_s2.z = a


def header(space: str, device: str, seq: int, stamp_ns: int) -> bus_pb2.Header:
    h = bus_pb2.Header(space=space, device=device, frame_seq=seq, capture_stamp_ns=int(stamp_ns))
    h.trace.add(service="gateway", event="published", stamp_ns=time.monotonic_ns(), host="test")
    return h


def imu_batch_message(space: str, device: str, seq: int, stamp_ns: int, imu: ImuSamples) -> bus_pb2.ImuBatch:
    batch = bus_pb2.ImuBatch(header=header(space, device, seq, stamp_ns))
    fill_imu(batch.samples, imu)
    return batch


def video_packet_message(
    space: str, device: str, seq: int, stamp_ns: int, access_unit: bytes, keyframe: bool, size=(640, 480)
) -> bus_pb2.VideoPacket:
    return bus_pb2.VideoPacket(
        header=header(space, device, seq, stamp_ns), codec=bus_pb2.CODEC_H264, access_unit=access_unit,
        keyframe=keyframe, width=size[0], height=size[1],
    )  # fmt: skip


def frame_message(space: str, device: str, seq: int, stamp_ns: int, gray: np.ndarray, imu: ImuSamples) -> bus_pb2.Frame:
    """A Frame as the decoder publishes it (without its hops)."""
    frame = bus_pb2.Frame(
        header=header(space, device, seq, stamp_ns), width=gray.shape[1], height=gray.shape[0],
        gray8=np.ascontiguousarray(gray, np.uint8).tobytes(),
    )  # fmt: skip
    fill_imu(frame.imu, imu)
    return frame


def play_stream(session, space: str, device: str, stream: Stream, period_s: float, replace=None) -> None:
    """Publish ``stream`` as the gateway does: per frame its new IMU samples (up to 3 ms after the capture)
    then its access unit (``replace`` maps frame numbers to other access units)."""
    from arcoord.common import keys

    imu_pub = session.declare_publisher(keys.imu(space, device))
    video_pub = session.declare_publisher(keys.video(space, device))
    imu, sent = stream.imu, 0
    size = stream.frames[0].shape[::-1]
    next_s = time.monotonic()
    for seq, (stamp_ns, au, key) in enumerate(zip(stream.stamps_ns, stream.access_units, stream.keyframes)):
        end = int(np.searchsorted(imu.stamps_ns, stamp_ns + 3_000_000, side="right"))
        chunk = ImuSamples(imu.stamps_ns[sent:end], imu.gyro_rad_s[sent:end], imu.accel_m_s2[sent:end])
        sent = end
        imu_pub.put(imu_batch_message(space, device, seq, stamp_ns, chunk).SerializeToString())
        au = replace.get(seq, au) if replace else au
        video_pub.put(video_packet_message(space, device, seq, stamp_ns, au, key, size).SerializeToString())
        next_s += period_s
        time.sleep(max(next_s - time.monotonic(), 0.0))
    imu_pub.undeclare()
    video_pub.undeclare()


class Inbox:
    """Every sample of a key expression, parsed as ``message_type``; ``wait(n)`` until n have come."""

    def __init__(self, session, key: str, message_type):
        self.messages: list = []
        self.keys: list[str] = []
        self.shared_memory = 0  # samples whose payload came through Zenoh shared memory
        self._type = message_type
        self._cond = threading.Condition()
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        message = self._type()
        message.ParseFromString(sample.payload.to_bytes())
        with self._cond:
            self.shared_memory += sample.payload.as_shm() is not None
            self.keys.append(str(sample.key_expr))
            self.messages.append(message)
            self._cond.notify_all()

    def wait(self, count: int, timeout_s: float = 10.0) -> list:
        with self._cond:
            self._cond.wait_for(lambda: len(self.messages) >= count, timeout_s)
            return list(self.messages)

    def quiet(self, quiet_s: float = 0.5, timeout_s: float = 30.0) -> list:
        """The messages once none has come for ``quiet_s``."""
        deadline = time.monotonic() + timeout_s
        seen = -1
        while time.monotonic() < deadline:
            with self._cond:
                n = len(self.messages)
            if n == seen:
                break
            seen = n
            time.sleep(quiet_s)
        return list(self.messages)

    def close(self) -> None:
        self._subscriber.undeclare()


def _exp_golomb(value: int) -> str:
    code = bin(value + 1)[2:]
    return "0" * (len(code) - 1) + code


def with_emulation_prevention(payload: bytes) -> bytes:
    """``payload`` with an 03 after every two zero bytes that a byte 00-03 follows (7.4.1), as encoders write it."""
    out, zeros = bytearray(), 0
    for byte in payload:
        if zeros >= 2 and byte <= 3:
            out.append(3)
            zeros = 0
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


def sps_nal(width: int, height: int, crop=(0, 0, 0, 0), frame_mbs_only: bool = True, sps_id: int = 0) -> bytes:
    """A baseline-profile SPS NAL unit (header byte first) declaring ``width`` x ``height`` coded pixels (whole
    macroblocks; field pairs when not ``frame_mbs_only``) and the cropping window ``crop`` (left, right, top,
    bottom, in crop units): what an attacker writes to make a decoder allocate a picture of that size."""
    height_map_units = height // (16 if frame_mbs_only else 32)
    bits = "{:08b}{:08b}{:08b}".format(66, 0xC0, 30)  # profile, constraint flags, level 3.0
    bits += _exp_golomb(sps_id) + _exp_golomb(0) + _exp_golomb(2)  # id, log2_max_frame_num - 4, poc type 2
    bits += _exp_golomb(1) + "0"  # one reference frame, no gaps (as libx264 writes it for a zero-latency stream)
    bits += _exp_golomb(width // 16 - 1) + _exp_golomb(height_map_units - 1)
    bits += "1" if frame_mbs_only else "00"  # (mb_adaptive_frame_field_flag 0 when fields)
    bits += "1"  # direct_8x8_inference_flag
    bits += ("1" + "".join(_exp_golomb(c) for c in crop)) if any(crop) else "0"
    bits += "0" + "1"  # no VUI; the rbsp stop bit
    bits += "0" * (-len(bits) % 8)
    payload = int(bits, 2).to_bytes(len(bits) // 8, "big")
    return b"\x67" + with_emulation_prevention(payload)


def bomb_access_unit(idr_access_unit: bytes, width: int = 16000, height: int = 16000, slice_bytes: int = 8) -> bytes:
    """A real IDR access unit cut to its SPS, PPS and ``slice_bytes`` of its slice, the SPS replaced by one
    declaring ``width`` x ``height``: a few dozen bytes that make FFmpeg allocate that picture."""
    from arcoord.decoder.sps import nal_units

    units = {nal[0] & 0x1F: nal for nal in nal_units(idr_access_unit)}
    start = b"\x00\x00\x00\x01"
    return start + sps_nal(width, height) + start + units[8] + start + units[5][:slice_bytes]

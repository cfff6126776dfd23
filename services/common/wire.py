"""The UDP datagram format between a device and the gateway, and its receive-side state (replay, reassembly).

Pure: bytes in, bytes or values out; no sockets, no bus. ``services/gateway/PROTOCOL.md`` is the
normative description (for Kotlin or Swift clients); this module is its reference implementation.

Every datagram, big-endian::

    magic "AR" | version u8 | type u8 | session_id u64 | seq u64 | body | tag (16 bytes)

Version 1 (protocols 1 and 2, ``encode``/``decode``): the body in clear, ``tag = HMAC-SHA256(session_key,
everything before it)[:16]``. Version 3 (protocol 3, ``seal``/``unseal``): the body encrypted with
ChaCha20-Poly1305 (RFC 8439) under the connection's key, the 20-byte header as associated data, the nonce the
direction and seq (``aead_nonce``), the tag Poly1305's; so a datagram has the same size either way. ``seq`` counts
datagrams per session (version 3: per connection) and direction from 1. A VIDEO body carries one fragment of an
H.264 access unit; fragment 0 also carries the IMU samples since the previous frame and, again, those of the
previous frame, so one lost fragment 0 loses no IMU.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from arcoord.common.errors import AuthError, WireError

MAGIC = b"AR"
VERSION = 1  # body in clear, HMAC tag: protocols 1 and 2
SEALED_VERSION = 3  # body sealed with ChaCha20-Poly1305: protocol 3
VERSIONS = frozenset({VERSION, SEALED_VERSION})

VIDEO = 1  # uplink: one fragment of an access unit
HELLO = 2  # uplink: empty body; tells the gateway the device's UDP address (sent every 2 s as keepalive)
POSE = 3  # downlink: a SelectedPose protobuf
TYPE_NAMES = {VIDEO: "VIDEO", HELLO: "HELLO", POSE: "POSE"}
UPLINK_TYPES = frozenset({VIDEO, HELLO})
DOWNLINK_TYPES = frozenset({POSE})

HEADER = struct.Struct(">2sBBQQ")  # magic, version, type, session_id, seq
MAC_BYTES = 16  # the HMAC's truncation, and Poly1305's tag
# The AEAD nonce: direction (UPLINK, DOWNLINK) and seq. Never reused under a key: a key is one connection's, and
# each direction numbers its datagrams from 1 upwards within a connection, once each.
NONCE = struct.Struct(">IQ")
UPLINK, DOWNLINK = 0, 1
MAX_DATAGRAM_BYTES = 1200  # every datagram, header and MAC included: below any path MTU in practice

VIDEO_HEADER = struct.Struct(">IHHqBH")  # frame_seq, frag_index, frag_count, capture_stamp_ns, flags, imu_len
FLAG_KEYFRAME = 0x01
MAX_FRAGMENTS = 4096  # about 4.6 MB per access unit: far above any 640x480 frame, bounds reassembly memory

# One IMU sample on the wire: exactly the layout of the protocol (32 bytes, big-endian).
IMU_DTYPE = np.dtype([("stamp_ns", ">i8"), ("gyro_rad_s", ">f4", (3,)), ("accel_m_s2", ">f4", (3,))])
IMU_COUNT = struct.Struct(">H")

# Room for payload in a VIDEO datagram, and for IMU samples in fragment 0 (both slices and their counts).
BODY_ROOM = MAX_DATAGRAM_BYTES - HEADER.size - MAC_BYTES
VIDEO_ROOM = BODY_ROOM - VIDEO_HEADER.size
MAX_IMU_SAMPLES = (VIDEO_ROOM - 2 * IMU_COUNT.size) // IMU_DTYPE.itemsize

REPLAY_WINDOW = 1024


# ------------------------------------------------------------------------------------------ errors


class MalformedDatagram(WireError):
    """Not a datagram of this protocol (magic, version, type, lengths, fields)."""

    reason = "malformed"


class BadMac(AuthError):
    """The MAC (version 3: the AEAD tag) does not verify with the key of the session's connection."""

    reason = "bad_mac"


class ReplayRejected(AuthError):
    """The sequence number was seen before (``replayed``) or is behind the replay window (``too_old``)."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


# ------------------------------------------------------------------------------------------ datagrams


@dataclass(frozen=True)
class Datagram:
    type: int
    session_id: int
    seq: int
    body: bytes


def mac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:MAC_BYTES]


def encode(type_: int, session_id: int, seq: int, body: bytes, key: bytes) -> bytes:
    """One datagram, MAC appended; ``WireError`` if it would exceed ``MAX_DATAGRAM_BYTES``."""
    if type_ not in TYPE_NAMES:
        raise WireError(f"unknown datagram type {type_}")
    if not 0 <= session_id < 1 << 64 or not 0 < seq < 1 << 64:
        raise WireError(f"session_id {session_id} / seq {seq} out of range (u64, seq from 1)")
    head = HEADER.pack(MAGIC, VERSION, type_, session_id, seq) + bytes(body)
    if len(head) + MAC_BYTES > MAX_DATAGRAM_BYTES:
        raise WireError(f"{TYPE_NAMES[type_]} datagram of {len(head) + MAC_BYTES} bytes > {MAX_DATAGRAM_BYTES}")
    return head + mac(key, head)


def peek(data: bytes, allowed_types: frozenset[int] = frozenset(TYPE_NAMES)) -> Datagram:
    """The unauthenticated header and body (version 3: still sealed) of ``data``, to find the session's key;
    ``MalformedDatagram``."""
    if len(data) < HEADER.size + MAC_BYTES:
        raise MalformedDatagram(f"datagram of {len(data)} bytes is shorter than header + MAC")
    if len(data) > MAX_DATAGRAM_BYTES:
        raise MalformedDatagram(f"datagram of {len(data)} bytes > {MAX_DATAGRAM_BYTES}")
    magic, version, type_, session_id, seq = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MalformedDatagram(f"bad magic {magic!r}")
    if version not in VERSIONS:
        raise MalformedDatagram(f"datagram version {version}, expected one of {sorted(VERSIONS)}")
    if type_ not in allowed_types:
        raise MalformedDatagram(f"datagram type {type_} not accepted here")
    if seq == 0:
        raise MalformedDatagram("seq 0 (sequence numbers start at 1)")
    return Datagram(type_, session_id, seq, bytes(data[HEADER.size : -MAC_BYTES]))


def verify(data: bytes, key: bytes) -> None:
    """``BadMac`` unless the datagram's MAC verifies with ``key`` (constant-time compare)."""
    if not hmac.compare_digest(mac(key, data[:-MAC_BYTES]), data[-MAC_BYTES:]):
        raise BadMac("MAC does not verify")


def decode(data: bytes, key: bytes, allowed_types: frozenset[int] = frozenset(TYPE_NAMES)) -> Datagram:
    """``peek`` then ``verify``: an authenticated datagram (replay is the caller's ``ReplayWindow``)."""
    datagram = peek(data, allowed_types)
    if data[2] != VERSION:
        raise MalformedDatagram(f"datagram version {data[2]} where {VERSION} (MACed) is expected")
    verify(data, key)
    return datagram


def aead_nonce(type_: int, seq: int) -> bytes:
    """The 12-byte ChaCha20-Poly1305 nonce of a version 3 datagram: its direction (by its type) and its seq."""
    return NONCE.pack(DOWNLINK if type_ in DOWNLINK_TYPES else UPLINK, seq)


def seal_raw(key: bytes, head: bytes, body: bytes) -> bytes:
    """``head`` (a header, unchecked) followed by ``body`` sealed under ``key``: the bytes of one datagram."""
    type_, seq = head[3], int.from_bytes(head[12:20], "big")
    return head + ChaCha20Poly1305(key).encrypt(aead_nonce(type_, seq), bytes(body), head)


def seal(type_: int, session_id: int, seq: int, body: bytes, key: bytes) -> bytes:
    """One version 3 datagram, its body encrypted and the tag appended; ``WireError`` as ``encode``."""
    if type_ not in TYPE_NAMES:
        raise WireError(f"unknown datagram type {type_}")
    if not 0 <= session_id < 1 << 64 or not 0 < seq < 1 << 64:
        raise WireError(f"session_id {session_id} / seq {seq} out of range (u64, seq from 1)")
    if HEADER.size + len(body) + MAC_BYTES > MAX_DATAGRAM_BYTES:
        raise WireError(
            f"{TYPE_NAMES[type_]} datagram of {HEADER.size + len(body) + MAC_BYTES} bytes > {MAX_DATAGRAM_BYTES}"
        )
    return seal_raw(key, HEADER.pack(MAGIC, SEALED_VERSION, type_, session_id, seq), body)


def unseal(data: bytes, key: bytes, allowed_types: frozenset[int] = frozenset(TYPE_NAMES)) -> Datagram:
    """The datagram with its body decrypted, if its tag verifies under ``key`` (``BadMac``); ``MalformedDatagram``
    as ``peek``, or for a version 1 datagram. Replay is the caller's ``ReplayWindow``, as for ``decode``."""
    datagram = peek(data, allowed_types)
    if data[2] != SEALED_VERSION:
        raise MalformedDatagram(f"datagram version {data[2]} where {SEALED_VERSION} (sealed) is expected")
    head = bytes(data[: HEADER.size])
    try:
        body = ChaCha20Poly1305(key).decrypt(aead_nonce(datagram.type, datagram.seq), bytes(data[HEADER.size :]), head)
    except InvalidTag:
        raise BadMac("AEAD tag does not verify") from None
    return Datagram(datagram.type, datagram.session_id, datagram.seq, body)


@dataclass(frozen=True)
class DatagramKey:
    """How one connection protects its datagrams: ``key`` sealing them (version 3), or MACing them (versions 1-2)."""

    key: bytes
    sealed: bool = False

    def encode(self, type_: int, session_id: int, seq: int, body: bytes) -> bytes:
        return (seal if self.sealed else encode)(type_, session_id, seq, body, self.key)

    def decode(self, data: bytes, allowed_types: frozenset[int] = frozenset(TYPE_NAMES)) -> Datagram:
        return (unseal if self.sealed else decode)(data, self.key, allowed_types)


# ------------------------------------------------------------------------------------------ IMU blocks


def imu_array(stamps_ns, gyro_rad_s, accel_m_s2) -> np.ndarray:
    """IMU samples as an ``IMU_DTYPE`` structured array (N,) from stamps (N,) and two (N, 3) arrays."""
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out = np.empty(len(stamps), IMU_DTYPE)
    out["stamp_ns"] = stamps
    out["gyro_rad_s"] = np.asarray(gyro_rad_s, dtype=np.float64).reshape(-1, 3)
    out["accel_m_s2"] = np.asarray(accel_m_s2, dtype=np.float64).reshape(-1, 3)
    return out


def as_imu_array(samples) -> np.ndarray:
    """``samples`` as an ``IMU_DTYPE`` array: one already, None (no samples), or anything with
    ``stamps_ns``, ``gyro_rad_s`` and ``accel_m_s2`` (e.g. ``ImuSamples`` of the EuRoC reader)."""
    if samples is None:
        return np.empty(0, IMU_DTYPE)
    if isinstance(samples, np.ndarray) and samples.dtype.names == IMU_DTYPE.names:
        return samples.astype(IMU_DTYPE, copy=False)
    try:
        return imu_array(samples.stamps_ns, samples.gyro_rad_s, samples.accel_m_s2)
    except (AttributeError, ValueError) as exc:
        raise WireError(f"not IMU samples ({type(samples).__name__}): {exc}") from None


def encode_imu_block(current: np.ndarray, previous: np.ndarray) -> bytes:
    return (
        IMU_COUNT.pack(len(current)) + current.astype(IMU_DTYPE, copy=False).tobytes()
        + IMU_COUNT.pack(len(previous)) + previous.astype(IMU_DTYPE, copy=False).tobytes()
    )


def decode_imu_block(block: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(current, previous) slices of an IMU block; ``MalformedDatagram`` unless it is exactly two slices."""
    slices, offset = [], 0
    for name in ("current", "previous"):
        if offset + IMU_COUNT.size > len(block):
            raise MalformedDatagram(f"IMU block of {len(block)} bytes has no {name} count")
        (count,) = IMU_COUNT.unpack_from(block, offset)
        offset += IMU_COUNT.size
        end = offset + count * IMU_DTYPE.itemsize
        if end > len(block):
            raise MalformedDatagram(f"IMU {name} slice of {count} samples overruns its {len(block)}-byte block")
        slices.append(np.frombuffer(block, IMU_DTYPE, count, offset).copy())
        offset = end
    if offset != len(block):
        raise MalformedDatagram(f"IMU block has {len(block) - offset} trailing bytes")
    return slices[0], slices[1]


# ------------------------------------------------------------------------------------------ VIDEO


@dataclass(frozen=True)
class VideoFragment:
    frame_seq: int
    frag_index: int
    frag_count: int
    capture_stamp_ns: int  # device clock
    keyframe: bool
    imu_current: np.ndarray  # IMU_DTYPE; only fragment 0 has samples
    imu_previous: np.ndarray
    payload: bytes  # this fragment's bytes of the access unit


def video_bodies(
    frame_seq: int,
    capture_stamp_ns: int,
    keyframe: bool,
    access_unit: bytes,
    imu_current=None,
    imu_previous=None,
) -> list[bytes]:
    """The VIDEO bodies of one access unit, fragment 0 first (each fits a ``MAX_DATAGRAM_BYTES`` datagram).

    ``imu_current``: the samples since the previous frame (up to ``MAX_IMU_SAMPLES``, else ``WireError``);
    ``imu_previous``: the previous frame's, repeated for recovery (its oldest samples are left out if both
    do not fit).
    """
    current, previous = as_imu_array(imu_current), as_imu_array(imu_previous)
    if len(current) > MAX_IMU_SAMPLES:
        raise WireError(
            f"frame {frame_seq}: {len(current)} IMU samples since the previous frame, at most {MAX_IMU_SAMPLES} fit"
        )
    previous = previous[len(previous) - min(len(previous), MAX_IMU_SAMPLES - len(current)) :]
    imu_block = encode_imu_block(current, previous)
    if not 0 <= frame_seq < 1 << 32:
        raise WireError(f"frame_seq {frame_seq} out of range (u32)")
    au = bytes(access_unit)
    first_room = VIDEO_ROOM - len(imu_block)
    rest = max(0, len(au) - first_room)
    frag_count = 1 + -(-rest // VIDEO_ROOM)
    if frag_count > MAX_FRAGMENTS:
        raise WireError(f"frame {frame_seq}: access unit of {len(au)} bytes needs {frag_count} > {MAX_FRAGMENTS}")
    flags = FLAG_KEYFRAME if keyframe else 0
    bodies = [VIDEO_HEADER.pack(frame_seq, 0, frag_count, capture_stamp_ns, flags, len(imu_block)) + imu_block
              + au[:first_room]]
    for index in range(1, frag_count):
        start = first_room + (index - 1) * VIDEO_ROOM
        bodies.append(
            VIDEO_HEADER.pack(frame_seq, index, frag_count, capture_stamp_ns, flags, 0) + au[start : start + VIDEO_ROOM]
        )
    return bodies


def decode_video_body(body: bytes) -> VideoFragment:
    if len(body) < VIDEO_HEADER.size:
        raise MalformedDatagram(f"VIDEO body of {len(body)} bytes is shorter than its {VIDEO_HEADER.size}-byte header")
    frame_seq, index, count, capture_ns, flags, imu_len = VIDEO_HEADER.unpack_from(body)
    if count == 0 or count > MAX_FRAGMENTS or index >= count:
        raise MalformedDatagram(f"frame {frame_seq}: fragment {index} of {count}")
    if index != 0 and imu_len:
        raise MalformedDatagram(f"frame {frame_seq}: fragment {index} carries an IMU block (only fragment 0 may)")
    if index == 0 and imu_len < 2 * IMU_COUNT.size:
        raise MalformedDatagram(f"frame {frame_seq}: fragment 0 without an IMU block")
    if VIDEO_HEADER.size + imu_len > len(body):
        raise MalformedDatagram(f"frame {frame_seq}: IMU block of {imu_len} bytes overruns the body")
    block_end = VIDEO_HEADER.size + imu_len
    if index == 0:
        current, previous = decode_imu_block(body[VIDEO_HEADER.size : block_end])
    else:
        current = previous = np.empty(0, IMU_DTYPE)
    return VideoFragment(
        frame_seq, index, count, capture_ns, bool(flags & FLAG_KEYFRAME), current, previous, body[block_end:]
    )


# ------------------------------------------------------------------------------------------ replay window


class ReplayWindow:
    """Sliding window of the last ``size`` sequence numbers, as a bitmap (the anti-replay window of DTLS).

    ``check`` before trusting a datagram's content, ``mark`` once its MAC verified (``accept`` does both).
    """

    def __init__(self, size: int = REPLAY_WINDOW):
        self.size = size
        self.top = 0  # highest sequence number accepted
        self._bits = 0  # bit i: top - i was accepted

    def check(self, seq: int) -> None:
        if seq > self.top:
            return
        behind = self.top - seq
        if behind >= self.size:
            raise ReplayRejected("too_old", f"seq {seq} is {behind} behind the newest {self.top} (window {self.size})")
        if self._bits >> behind & 1:
            raise ReplayRejected("replayed", f"seq {seq} was already received")

    def mark(self, seq: int) -> None:
        if seq > self.top:
            shift = seq - self.top
            self._bits = ((self._bits << shift) | 1) & ((1 << self.size) - 1) if shift < self.size else 1
            self.top = seq
        else:
            self._bits |= 1 << (self.top - seq)

    def accept(self, seq: int) -> None:
        self.check(seq)
        self.mark(seq)

    def start_after(self, seq: int) -> None:
        """Treat every sequence number up to ``seq`` as received (the peer continues after it)."""
        self.top = max(self.top, int(seq))
        self._bits = (1 << self.size) - 1


# ------------------------------------------------------------------------------------------ reassembly


@dataclass(frozen=True)
class ImuReleased:
    """IMU samples never published before, in stamp order, carried by fragment 0 of ``frame_seq``."""

    frame_seq: int
    capture_stamp_ns: int
    samples: np.ndarray  # IMU_DTYPE


@dataclass(frozen=True)
class FrameCompleted:
    frame_seq: int
    capture_stamp_ns: int
    keyframe: bool
    access_unit: bytes
    first_arrival_ns: int  # when the first datagram of the frame arrived (the caller's clock)
    fragments: int


@dataclass(frozen=True)
class FrameDropped:
    frame_seq: int
    reason: str  # "incomplete" (3 newer frames came) or "superseded" (a newer frame was delivered first)
    fragments_received: int
    fragments: int


ReassemblyEvent = ImuReleased | FrameCompleted | FrameDropped


@dataclass
class _Partial:
    capture_stamp_ns: int
    keyframe: bool
    frag_count: int
    first_arrival_ns: int
    payloads: dict[int, bytes] = field(default_factory=dict)


@dataclass
class ReassemblyStats:
    frames_completed: int = 0
    frames_lost: int = 0
    fragments_lost: int = 0  # sequence numbers that never came within ``LOSS_HORIZON`` of the newest
    late_fragments: int = 0  # fragments of frames already delivered or dropped
    imu_released: int = 0
    imu_duplicates: int = 0  # samples already published (the previous-slice repeats, mostly)
    imu_late: int = 0  # samples older than the newest published one, never published


class Reassembler:
    """One device's uplink: completes frames from VIDEO fragments and releases IMU samples once each.

    Feed every authenticated uplink datagram's ``seq`` (``note_seq`` for HELLO, ``add`` for VIDEO):
    a sequence number still missing ``LOSS_HORIZON`` datagrams after the newest counts as one lost fragment.
    Frames are delivered as soon as they are complete, never out of order: pending frames older than a
    delivered one are dropped, and so is an incomplete frame once ``MAX_FRAME_AGE`` newer frames arrived.
    """

    MAX_FRAME_AGE = 3
    LOSS_HORIZON = 32

    def __init__(self):
        self.stats = ReassemblyStats()
        self._pending: dict[int, _Partial] = {}
        self._newest_frame = -1
        self._delivered = -1  # frame_seq of the last delivered frame
        self._imu_newest: int | None = None  # stamp of the newest published IMU sample
        self._recent_stamps = np.empty(0, np.int64)  # the last published stamps, to tell repeats from late ones
        self._seq_top = 0
        self._seq_bits = (1 << self.LOSS_HORIZON) - 1  # bit i: seq_top - i arrived (seqs <= 0 count as arrived)

    def note_seq(self, seq: int) -> None:
        horizon = self.LOSS_HORIZON
        if seq > self._seq_top:
            shift = seq - self._seq_top
            # A jump beyond the horizon empties it: every bit leaves, so no int wider than the horizon is built
            # (shifting by an authenticated jump of 2**31 took seconds and GiB on the shared event loop).
            if shift < horizon:
                shifted = (self._seq_bits << shift) | 1
                self.stats.fragments_lost += shift - (shifted >> horizon).bit_count()
                self._seq_bits = shifted & ((1 << horizon) - 1)
            else:
                self.stats.fragments_lost += shift - self._seq_bits.bit_count()
                self._seq_bits = 1
            self._seq_top = seq
        elif self._seq_top - seq < horizon:
            self._seq_bits |= 1 << (self._seq_top - seq)

    @property
    def fragments_missing(self) -> int:
        """Sequence numbers within the loss horizon not (yet) received: lost unless they still come."""
        return self.LOSS_HORIZON - self._seq_bits.bit_count()

    def add(self, seq: int, fragment: VideoFragment, arrival_ns: int) -> list[ReassemblyEvent]:
        """Events caused by one fragment, in the order to act on them (IMU before its frame)."""
        self.note_seq(seq)
        events: list[ReassemblyEvent] = []
        f = fragment
        if f.frag_index == 0:
            released = self._release_imu(f)
            if released is not None:
                events.append(released)
        if f.frame_seq <= self._delivered or f.frame_seq <= self._newest_frame - self.MAX_FRAME_AGE:
            self.stats.late_fragments += 1  # its frame was delivered or dropped already
            return events
        partial = self._pending.get(f.frame_seq)
        if partial is None:
            partial = self._pending[f.frame_seq] = _Partial(f.capture_stamp_ns, f.keyframe, f.frag_count, arrival_ns)
        elif partial.frag_count != f.frag_count or partial.capture_stamp_ns != f.capture_stamp_ns:
            raise MalformedDatagram(
                f"frame {f.frame_seq}: fragment {f.frag_index} says {f.frag_count} fragments at {f.capture_stamp_ns}, "
                f"earlier ones {partial.frag_count} at {partial.capture_stamp_ns}"
            )
        partial.payloads.setdefault(f.frag_index, f.payload)
        if f.frame_seq > self._newest_frame:
            self._newest_frame = f.frame_seq
        if len(partial.payloads) == partial.frag_count:
            del self._pending[f.frame_seq]
            events.extend(self._drop(lambda k: k < f.frame_seq, "superseded"))
            self._delivered = f.frame_seq
            self.stats.frames_completed += 1
            access_unit = b"".join(partial.payloads[i] for i in range(partial.frag_count))
            events.append(
                FrameCompleted(
                    f.frame_seq, partial.capture_stamp_ns, partial.keyframe, access_unit, partial.first_arrival_ns,
                    partial.frag_count,
                )
            )
        events.extend(self._drop(lambda k: k <= self._newest_frame - self.MAX_FRAME_AGE, "incomplete"))
        return events

    def _drop(self, which, reason: str) -> Iterator[FrameDropped]:
        for frame_seq in sorted(k for k in self._pending if which(k)):
            partial = self._pending.pop(frame_seq)
            self.stats.frames_lost += 1
            yield FrameDropped(frame_seq, reason, len(partial.payloads), partial.frag_count)

    def _release_imu(self, f: VideoFragment) -> ImuReleased | None:
        samples = np.concatenate([f.imu_previous, f.imu_current])
        if not len(samples):
            return None
        stamps = samples["stamp_ns"].astype(np.int64)
        order = np.argsort(stamps, kind="stable")
        samples, stamps = samples[order], stamps[order]
        unique = np.concatenate([[True], np.diff(stamps) > 0])
        self.stats.imu_duplicates += int(np.count_nonzero(~unique))
        samples, stamps = samples[unique], stamps[unique]
        if self._imu_newest is not None:
            newer = stamps > self._imu_newest
            # Samples at or before the newest published stamp: repeats (equal stamps) or too late to publish.
            repeats = np.isin(stamps[~newer], self._recent_stamps)
            self.stats.imu_duplicates += int(np.count_nonzero(repeats))
            self.stats.imu_late += int(np.count_nonzero(~repeats))
            samples, stamps = samples[newer], stamps[newer]
        if not len(samples):
            return None
        self._imu_newest = int(stamps[-1])
        self._recent_stamps = np.concatenate([self._recent_stamps, stamps])[-2 * MAX_IMU_SAMPLES :]
        self.stats.imu_released += len(samples)
        return ImuReleased(f.frame_seq, f.capture_stamp_ns, samples)

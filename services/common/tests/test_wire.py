"""The device datagram format: round trips, every rejection, replay window, reassembly and IMU recovery."""

from __future__ import annotations

import time

import numpy as np
import pytest

from arcoord.common import wire
from arcoord.common.errors import AuthError, WireError

KEY = bytes(range(32))
SID = 0x0123456789ABCDEF


def imu_slice(t0_ns: int, n: int, step_ns: int = 5_000_000) -> np.ndarray:
    stamps = t0_ns + step_ns * np.arange(1, n + 1)
    gyro = np.column_stack([np.sin(stamps * 1e-9), np.cos(stamps * 1e-9), 0.1 * np.ones(n)])
    return wire.imu_array(stamps, gyro, gyro[:, ::-1] * 9.8)


def frame_datagrams(frame_seq: int, au: bytes, first_seq: int, current=None, previous=None, keyframe=False):
    bodies = wire.video_bodies(frame_seq, 1_000_000_000 + frame_seq * 33_333_333, keyframe, au, current, previous)
    return [wire.encode(wire.VIDEO, SID, first_seq + i, b, KEY) for i, b in enumerate(bodies)]


# ------------------------------------------------------------------------------------------ datagrams


@pytest.mark.parametrize("type_,body", [(wire.VIDEO, b"\x01" * 100), (wire.HELLO, b""), (wire.POSE, b"pose")])
def test_datagram_round_trip(type_, body):
    data = wire.encode(type_, SID, 42, body, KEY)
    assert data[:2] == b"AR" and data[2] == 1 and data[3] == type_
    assert len(data) == wire.HEADER.size + len(body) + wire.MAC_BYTES
    datagram = wire.decode(data, KEY)
    assert (datagram.type, datagram.session_id, datagram.seq, datagram.body) == (type_, SID, 42, body)


def test_mac_is_truncated_hmac_sha256_of_everything_before_it():
    import hashlib
    import hmac

    data = wire.encode(wire.HELLO, 7, 1, b"", KEY)
    assert data[-16:] == hmac.new(KEY, data[:-16], hashlib.sha256).digest()[:16]


def test_random_bytes_are_rejected_as_malformed_or_bad_mac():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        data = rng.integers(0, 256, int(rng.integers(0, 1500)), dtype=np.uint8).tobytes()
        with pytest.raises((WireError, AuthError)) as info:
            wire.decode(data, KEY, wire.UPLINK_TYPES)
        assert info.value.reason in ("malformed", "bad_mac")


@pytest.mark.parametrize(
    "mangle, what",
    [
        (lambda d: d[:20], "shorter"),
        (lambda d: b"XR" + d[2:], "magic"),
        (lambda d: d[:2] + b"\x02" + d[3:], "version"),
        (lambda d: d[:3] + b"\x09" + d[4:], "type"),
        (lambda d: d + bytes(1200), "bytes >"),
    ],
)
def test_malformed_headers(mangle, what):
    data = wire.encode(wire.VIDEO, SID, 3, b"abc", KEY)
    with pytest.raises(wire.MalformedDatagram, match=what) as info:
        wire.decode(mangle(data), KEY)
    assert info.value.reason == "malformed"


def test_seq_zero_and_wrong_direction_are_malformed():
    head = wire.HEADER.pack(b"AR", 1, wire.HELLO, SID, 0)
    with pytest.raises(wire.MalformedDatagram, match="seq 0"):
        wire.decode(head + wire.mac(KEY, head), KEY)
    pose = wire.encode(wire.POSE, SID, 1, b"", KEY)
    with pytest.raises(wire.MalformedDatagram, match="not accepted"):
        wire.decode(pose, KEY, wire.UPLINK_TYPES)


def test_wrong_mac_wrong_key_and_flipped_bits_are_rejected():
    data = wire.encode(wire.VIDEO, SID, 5, b"payload" * 10, KEY)
    with pytest.raises(wire.BadMac):
        wire.decode(data, bytes(32))
    for position in (4, 12, 25, len(data) - 17, len(data) - 1):
        flipped = bytearray(data)
        flipped[position] ^= 0x10
        with pytest.raises(wire.BadMac) as info:
            wire.decode(bytes(flipped), KEY)
        assert info.value.reason == "bad_mac"


def test_truncated_fragment_does_not_authenticate_nor_parse():
    data = frame_datagrams(0, b"x" * 3000, 1, imu_slice(0, 5))[0]
    with pytest.raises((wire.BadMac, wire.MalformedDatagram)):
        wire.decode(data[:-7], KEY)
    body = wire.decode(data, KEY).body
    for cut in (5, wire.VIDEO_HEADER.size + 3, wire.VIDEO_HEADER.size + 2 + 32 * 2):
        with pytest.raises(wire.MalformedDatagram):
            wire.decode_video_body(body[:cut])


def test_encode_refuses_oversized_datagrams():
    with pytest.raises(WireError, match="1200"):
        wire.encode(wire.POSE, SID, 1, bytes(wire.BODY_ROOM + 1), KEY)
    assert len(wire.encode(wire.POSE, SID, 1, bytes(wire.BODY_ROOM), KEY)) == wire.MAX_DATAGRAM_BYTES


# ------------------------------------------------------------------------------------------ sealed (version 3)


@pytest.mark.parametrize("type_,body", [(wire.VIDEO, b"\x01" * 100), (wire.HELLO, b""), (wire.POSE, b"pose")])
def test_sealed_datagram_round_trip_at_the_size_of_a_maced_one(type_, body):
    data = wire.seal(type_, SID, 42, body, KEY)
    assert data[:2] == b"AR" and data[2] == wire.SEALED_VERSION and data[3] == type_
    assert len(data) == len(wire.encode(type_, SID, 42, body, KEY))
    datagram = wire.unseal(data, KEY)
    assert (datagram.type, datagram.session_id, datagram.seq, datagram.body) == (type_, SID, 42, body)
    assert len(wire.seal(wire.POSE, SID, 1, bytes(wire.BODY_ROOM), KEY)) == wire.MAX_DATAGRAM_BYTES
    with pytest.raises(WireError, match="1200"):
        wire.seal(wire.POSE, SID, 1, bytes(wire.BODY_ROOM + 1), KEY)


def test_sealing_is_chacha20_poly1305_with_the_header_as_associated_data_and_direction_and_seq_as_nonce():
    from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

    body = b"the plaintext of a fragment"
    up, down = wire.seal(wire.VIDEO, SID, 7, body, KEY), wire.seal(wire.POSE, SID, 7, body, KEY)
    head = up[: wire.HEADER.size]
    assert head == wire.HEADER.pack(b"AR", 3, wire.VIDEO, SID, 7)
    nonce = bytes(4) + (7).to_bytes(8, "big")
    assert up[wire.HEADER.size :] == ChaCha20Poly1305(KEY).encrypt(nonce, body, head)
    assert wire.aead_nonce(wire.POSE, 7) == (1).to_bytes(4, "big") + (7).to_bytes(8, "big")
    assert body not in up and body not in down
    assert up[wire.HEADER.size :] != down[wire.HEADER.size :]  # one seq, two directions: two nonces


def test_a_flipped_bit_anywhere_in_a_sealed_datagram_is_refused():
    data = wire.seal(wire.VIDEO, SID, 5, b"payload" * 3, KEY)
    for bit in range(len(data) * 8):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << bit % 8
        with pytest.raises((wire.BadMac, wire.MalformedDatagram)) as info:
            wire.unseal(bytes(flipped), KEY)
        # magic and version are checked as bytes (a type may be, or fail the tag), the rest by the tag
        assert info.value.reason in (("malformed", "bad_mac") if bit // 8 < 4 else ("bad_mac",)), bit
    with pytest.raises(wire.BadMac):
        wire.unseal(data, bytes(32))
    with pytest.raises((wire.BadMac, wire.MalformedDatagram)):
        wire.unseal(data[:-1], KEY)


def test_each_version_opens_only_its_own_datagrams():
    sealed, maced = wire.seal(wire.HELLO, SID, 1, b"", KEY), wire.encode(wire.HELLO, SID, 1, b"", KEY)
    with pytest.raises(wire.MalformedDatagram, match="version 3 where 1"):
        wire.decode(sealed, KEY)
    with pytest.raises(wire.MalformedDatagram, match="version 1 where 3"):
        wire.unseal(maced, KEY)
    with pytest.raises(wire.MalformedDatagram, match="not accepted"):
        wire.unseal(wire.seal(wire.POSE, SID, 1, b"", KEY), KEY, wire.UPLINK_TYPES)
    sealing, macing = wire.DatagramKey(KEY, sealed=True), wire.DatagramKey(KEY)
    assert sealing.encode(wire.HELLO, SID, 1, b"") == sealed and macing.encode(wire.HELLO, SID, 1, b"") == maced
    assert sealing.decode(sealed).seq == macing.decode(maced).seq == 1


def test_random_bytes_never_unseal():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        data = bytearray(rng.integers(0, 256, int(rng.integers(0, 1500)), dtype=np.uint8).tobytes())
        if len(data) > 4:
            data[:4] = b"AR\x03\x01"  # past the header's checks, to the tag
        with pytest.raises((WireError, AuthError)) as info:
            wire.unseal(bytes(data), KEY, wire.UPLINK_TYPES)
        assert info.value.reason in ("malformed", "bad_mac")


# ------------------------------------------------------------------------------------------ VIDEO


def test_video_fragments_round_trip_with_imu_in_fragment_zero_only():
    rng = np.random.default_rng(1)
    au = rng.integers(0, 256, 10_000, dtype=np.uint8).tobytes()
    current, previous = imu_slice(10_000_000, 7), imu_slice(0, 6, 1_000_000)
    datagrams = frame_datagrams(12, au, 100, current, previous, keyframe=True)
    assert len(datagrams) == 10 and all(len(d) <= wire.MAX_DATAGRAM_BYTES for d in datagrams)
    fragments = [wire.decode_video_body(wire.decode(d, KEY).body) for d in datagrams]
    assert [f.frag_index for f in fragments] == list(range(10))
    assert all(f.frag_count == 10 and f.keyframe and f.frame_seq == 12 for f in fragments)
    assert b"".join(f.payload for f in fragments) == au
    assert np.array_equal(fragments[0].imu_current, current) and np.array_equal(fragments[0].imu_previous, previous)
    assert all(len(f.imu_current) == len(f.imu_previous) == 0 for f in fragments[1:])
    # float32 on the wire: gyro and accel round to single precision, stamps are exact
    assert fragments[0].imu_current["stamp_ns"].tolist() == current["stamp_ns"].tolist()


def test_small_and_empty_access_units_take_one_fragment():
    for au in (b"", b"\x00\x00\x00\x01\x65"):
        (body,) = wire.video_bodies(0, 5, False, au)
        fragment = wire.decode_video_body(body)
        assert fragment.payload == au and fragment.frag_count == 1 and not fragment.keyframe


def test_imu_limits_per_frame():
    with pytest.raises(WireError, match="IMU samples"):
        wire.video_bodies(0, 0, False, b"x", imu_slice(0, wire.MAX_IMU_SAMPLES + 1))
    current, previous = imu_slice(10**9, wire.MAX_IMU_SAMPLES - 5), imu_slice(0, 20)
    fragment = wire.decode_video_body(wire.video_bodies(0, 0, False, b"x" * 5000, current, previous)[0])
    assert len(fragment.imu_current) == wire.MAX_IMU_SAMPLES - 5
    assert fragment.imu_previous["stamp_ns"].tolist() == previous["stamp_ns"][-5:].tolist()  # newest kept


@pytest.mark.parametrize(
    "header, what",
    [
        ((0, 3, 3, 0, 0, 0), "fragment 3 of 3"),
        ((0, 0, 0, 0, 0, 0), "of 0"),
        ((0, 1, 2, 0, 0, 4), "carries an IMU block"),
        ((0, 0, 2, 0, 0, 0), "without an IMU block"),
        ((0, 0, 2, 0, 0, 200), "overruns"),
    ],
)
def test_inconsistent_video_headers_are_malformed(header, what):
    with pytest.raises(wire.MalformedDatagram, match=what):
        wire.decode_video_body(wire.VIDEO_HEADER.pack(*header) + bytes(8))


def test_imu_block_with_trailing_or_missing_bytes_is_malformed():
    block = wire.encode_imu_block(imu_slice(0, 2), imu_slice(0, 1))
    for bad, what in ((block + b"\x00", "trailing"), (block[:-1], "overruns"), (block[:1], "no current")):
        with pytest.raises(wire.MalformedDatagram, match=what):
            wire.decode_imu_block(bad)


# ------------------------------------------------------------------------------------------ replay window


def test_replay_window_accepts_each_seq_once_in_any_order():
    window = wire.ReplayWindow()
    order = [1, 2, 5, 3, 4, 100, 99, 6]
    for seq in order:
        window.accept(seq)
    for seq in order:
        with pytest.raises(wire.ReplayRejected) as info:
            window.accept(seq)
        assert info.value.reason == "replayed"


def test_replay_window_edge_is_1024_behind_the_newest():
    window = wire.ReplayWindow()
    window.accept(5000)
    window.accept(5000 - 1023)  # the oldest seq the window still holds
    with pytest.raises(wire.ReplayRejected) as info:
        window.accept(5000 - 1024)
    assert info.value.reason == "too_old"
    window.accept(5000 + 5000)  # a jump larger than the window forgets everything before
    with pytest.raises(wire.ReplayRejected, match="behind"):
        window.check(5001)


def test_replay_check_does_not_mark():
    window = wire.ReplayWindow()
    window.check(3)
    window.check(3)
    window.mark(3)
    with pytest.raises(wire.ReplayRejected):
        window.check(3)


# ------------------------------------------------------------------------------------------ reassembly


def feed(reassembler: wire.Reassembler, datagrams, skip=()):
    events = []
    for i, data in enumerate(datagrams):
        datagram = wire.decode(data, KEY)
        if i in skip:
            continue
        events.extend(reassembler.add(datagram.seq, wire.decode_video_body(datagram.body), 1000 + i))
    return events


def stream(n_frames: int, au_bytes: int = 3000, imu_per_frame: int = 7):
    """Datagrams of n frames with IMU (each frame's previous slice repeats the one before), and the slices."""
    datagrams, slices, seq, previous = [], [], 1, None
    for k in range(n_frames):
        current = imu_slice(k * 100_000_000, imu_per_frame)
        frame = frame_datagrams(k, bytes([k % 256]) * au_bytes, seq, current, previous)
        seq += len(frame)
        datagrams.append(frame)
        slices.append(current)
        previous = current
    return datagrams, slices


def test_reassembly_in_order_and_shuffled():
    datagrams, _ = stream(3)
    flat = [d for frame in datagrams for d in frame]
    completed = [e for e in feed(wire.Reassembler(), flat) if isinstance(e, wire.FrameCompleted)]
    assert [c.frame_seq for c in completed] == [0, 1, 2]
    assert all(c.access_unit == bytes([c.frame_seq]) * 3000 for c in completed)
    shuffled = datagrams[0][::-1]
    (done,) = [e for e in feed(wire.Reassembler(), shuffled) if isinstance(e, wire.FrameCompleted)]
    assert done.access_unit == bytes(3000) and done.fragments == 3 and done.first_arrival_ns == 1000


def test_a_lost_fragment_loses_its_frame_and_is_counted():
    datagrams, _ = stream(40, au_bytes=1200)
    flat = [d for frame in datagrams for d in frame]
    lost = len(datagrams[0]) + 1  # frame 1, fragment 1
    r = wire.Reassembler()
    events = feed(r, flat, skip={lost})
    completed = [e.frame_seq for e in events if isinstance(e, wire.FrameCompleted)]
    dropped = [e for e in events if isinstance(e, wire.FrameDropped)]
    assert completed == [k for k in range(40) if k != 1]
    assert [(d.frame_seq, d.fragments_received, d.fragments) for d in dropped] == [(1, 1, 2)]
    assert r.stats.frames_lost == 1 and r.stats.frames_completed == 39
    assert r.stats.fragments_lost == 1 and r.fragments_missing == 0


def test_incomplete_frames_are_dropped_once_three_newer_frames_arrived():
    datagrams, _ = stream(5, au_bytes=1200)
    r = wire.Reassembler()
    # frames 0-2 each lose their last fragment; frame 3's first fragment drops frame 0 (3 newer frames)
    events = feed(r, [datagrams[k][0] for k in range(4)])
    dropped = [e for e in events if isinstance(e, wire.FrameDropped)]
    assert [(d.frame_seq, d.reason) for d in dropped] == [(0, "incomplete")]
    # the last fragment of frame 0 comes too late: ignored
    feed(r, [datagrams[0][1]])
    assert r.stats.late_fragments == 1
    events = feed(r, [datagrams[3][1]])
    assert [e.frame_seq for e in events if isinstance(e, wire.FrameCompleted)] == [3]
    assert [(e.frame_seq, e.reason) for e in events if isinstance(e, wire.FrameDropped)] == [
        (1, "superseded"), (2, "superseded")
    ]


def test_inconsistent_fragment_counts_are_malformed():
    r = wire.Reassembler()
    a = wire.decode_video_body(wire.video_bodies(0, 5, False, b"x" * 3000)[0])
    b = wire.decode_video_body(wire.video_bodies(0, 5, False, b"x" * 5000)[1])
    r.add(1, a, 0)
    with pytest.raises(wire.MalformedDatagram, match="fragments"):
        r.add(2, b, 0)


def test_imu_is_recovered_from_the_next_frame_when_fragment_zero_is_lost():
    datagrams, slices = stream(6)
    flat = [d for frame in datagrams for d in frame]
    first_of_frame_2 = sum(len(f) for f in datagrams[:2])
    r = wire.Reassembler()
    events = feed(r, flat, skip={first_of_frame_2})
    released = [e for e in events if isinstance(e, wire.ImuReleased)]
    stamps = np.concatenate([e.samples["stamp_ns"] for e in released]).tolist()
    assert stamps == np.concatenate([s["stamp_ns"] for s in slices]).tolist()  # every sample, once, in order
    assert [e.frame_seq for e in released] == [0, 1, 3, 4, 5]  # frame 3 carried frame 2's samples too
    assert r.stats.imu_released == 6 * 7 and r.stats.imu_duplicates == 3 * 7  # frames 1, 4, 5 repeat
    assert [e.frame_seq for e in events if isinstance(e, wire.FrameCompleted)] == [0, 1, 3, 4, 5]


def test_imu_of_a_repeated_fragment_zero_is_not_published_twice():
    datagrams, _ = stream(2)
    r = wire.Reassembler()
    first = wire.decode(datagrams[0][0], KEY)
    fragment = wire.decode_video_body(first.body)
    assert len(r.add(1, fragment, 0)) == 1
    events = r.add(50, fragment, 0)  # the same content under a new seq (a device resending)
    assert not [e for e in events if isinstance(e, wire.ImuReleased)]
    assert r.stats.imu_duplicates == 7


def test_fragment_loss_counts_sequence_gaps_once_beyond_the_horizon():
    r = wire.Reassembler()
    for seq in [1, 2, 4, 3, 7]:  # 3 late but within the horizon: not lost; 5 and 6 missing
        r.note_seq(seq)
    assert r.stats.fragments_lost == 0 and r.fragments_missing == 2
    horizon = wire.Reassembler.LOSS_HORIZON
    r.note_seq(7 + horizon)  # 5 and 6 fall out of the horizon: lost; 8.. are still missing, not lost
    assert r.stats.fragments_lost == 2 and r.fragments_missing == horizon - 1
    r.note_seq(10_000)  # a jump: everything up to the new horizon that never came is lost
    assert r.stats.fragments_lost == (10_000 - horizon) - 6 and r.fragments_missing == horizon - 1


def test_a_huge_sequence_jump_costs_no_more_than_the_horizon():
    # One authenticated datagram may jump seq by 2**31 or more: the loss bitmap must stay horizon-wide
    # (it used to become a 2**31-bit int: seconds and GiB on the gateway's event loop).
    r = wire.Reassembler()
    horizon = wire.Reassembler.LOSS_HORIZON
    for seq in (1, 2, 4):
        r.note_seq(seq)
    started = time.perf_counter()
    r.note_seq(4 + (1 << 31))
    assert time.perf_counter() - started < 0.5  # a generous bound: the unbounded shift took 6-11 s
    assert r._seq_bits.bit_length() <= horizon
    # lost: seq 3 and the 2**31 - 1 skipped ones, but for the horizon - 1 that may still come
    assert r.stats.fragments_lost == 1 + ((1 << 31) - 1) - (horizon - 1)
    assert r.fragments_missing == horizon - 1
    r.note_seq(5 + (1 << 31))
    r.note_seq((1 << 64) - 1)  # the largest seq the wire carries
    assert r._seq_bits.bit_length() <= horizon and r.fragments_missing == horizon - 1


def test_a_window_started_after_a_seq_refuses_everything_up_to_it():
    window = wire.ReplayWindow()
    window.start_after(500)
    for seq in (1, 499, 500):
        with pytest.raises(wire.ReplayRejected):
            window.accept(seq)
    window.accept(501)
    window.accept(10_000)

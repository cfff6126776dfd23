"""PROTOCOL.md's test vectors are what the reference implementation produces."""

from __future__ import annotations

import re
from pathlib import Path

from arcoord.common import auth, wire

DOC = Path(__file__).resolve().parents[1] / "PROTOCOL.md"
KEY = bytes(range(32))
SID = 0x0102030405060708


def doc_hex_blocks() -> str:
    """Every fenced block of hex digits, lines joined."""
    blocks = re.findall(r"```\n([0-9a-f\n]+)```", DOC.read_text())
    return "|".join(b.replace("\n", "") for b in blocks)


def test_the_test_vectors_match():
    vectors = doc_hex_blocks()
    assert wire.encode(wire.HELLO, SID, 1, b"", KEY).hex() in vectors
    imu = wire.imu_array([1_000_000_000], [[0.5, -0.25, 1.0]], [[0.0, 0.0, 9.80665]])
    (body,) = wire.video_bodies(7, 1_000_000_000, True, bytes.fromhex("000000016588"), imu, None)
    assert wire.encode(wire.VIDEO, SID, 2, body, KEY).hex() in vectors
    assert auth.session_key("arcoord-example-secret-of-32-bytes!!", 42).hex() in vectors


def test_the_documented_limits_are_the_implemented_ones():
    text = DOC.read_text()
    assert f"at most **{wire.MAX_DATAGRAM_BYTES} bytes**" in text
    assert f"a body has at most {wire.BODY_ROOM} bytes" in text
    assert f"`{wire.VIDEO_ROOM} - imu_len`" in text
    assert f"{wire.MAX_IMU_SAMPLES} samples" in text
    assert f"(1 .. {wire.MAX_FRAGMENTS})" in text
    assert f"window of the {wire.REPLAY_WINDOW} newest" in text

"""The SPS reader on real SPS of libx264 (the device's encoder and other profiles) and on hostile bytes."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from arcoord.decoder.sps import SpsError, SpsSize, declared_sizes, nal_units, parse_sps
from arcoord.decoder.testing import panning_frames, record_stream, sps_nal, with_emulation_prevention


def libx264_first_access_unit(width: int, height: int, pix_fmt: str = "yuv420p", **x264) -> bytes:
    """The first access unit libx264 writes for one frame of ``width`` x ``height`` with ``x264`` params."""
    codec = av.CodecContext.create("libx264", "w")
    codec.width, codec.height, codec.pix_fmt = width, height, pix_fmt
    codec.time_base = Fraction(1, 30)
    params = ":".join(f"{k}={v}" for k, v in {"threads": 1, **x264}.items())
    profile = {"profile": "high444"} if "444" in pix_fmt else {}
    codec.options = {"preset": "ultrafast", "x264-params": params, **profile}
    frame = av.VideoFrame.from_ndarray(np.zeros((height, width, 3), np.uint8), format="rgb24").reformat(format=pix_fmt)
    packets = [*codec.encode(frame), *codec.encode(None)]
    return bytes(packets[0])


@pytest.mark.parametrize("size", [(640, 480), (1280, 720), (1920, 1080), (322, 242)], ids=str)
def test_the_device_encoders_sps_declares_its_size(size):
    width, height = size
    stream = record_stream(panning_frames(2, width, height), keyint=10)
    (declared,) = declared_sizes(stream.access_units[0])
    coded = (-(-width // 16) * 16, -(-height // 16) * 16)  # 1080 is coded as 1088, 242 as 256, then cropped
    assert declared == SpsSize(*coded, width, height)
    assert declared_sizes(stream.access_units[1]) == []  # a P frame carries no SPS


@pytest.mark.parametrize(
    "pix_fmt, params, coded",
    [
        ("yuv420p", {"cqm": "jvt"}, (1920, 1088)),  # High profile with scaling matrices in the SPS
        ("yuv420p", {"interlaced": 1}, (1920, 1088)),  # field coding: map units of 32 rows, crop units of 4
        ("yuv444p", {}, (1920, 1088)),  # High 4:4:4: chroma_format_idc 3, crop units of one pixel
    ],
    ids=["scaling-matrices", "interlaced", "yuv444"],
)
def test_other_profiles_sps_declare_their_size(pix_fmt, params, coded):
    au = libx264_first_access_unit(1920, 1080, pix_fmt, **params)
    assert declared_sizes(au) == [SpsSize(*coded, 1920, 1080)]
    decoded = next(iter(av.CodecContext.create("h264", "r").decode(av.Packet(au))))
    assert (decoded.width, decoded.height) == (1920, 1080)  # what FFmpeg makes of it


def test_emulation_prevention_bytes_are_removed_before_reading():
    # long exp-Golomb codes put two zero bytes in a row: the encoder escapes them, the reader must unescape
    escaped = []
    for bottom in range(1 << 20, (1 << 20) + 64):
        nal = sps_nal(1 << 12, 1 << 24, crop=(0, 0, 0, bottom))
        if b"\x00\x00\x03" in nal:
            escaped.append(bottom)
            assert parse_sps(nal) == SpsSize(1 << 12, 1 << 24, 1 << 12, (1 << 24) - 2 * bottom)
    assert escaped
    assert with_emulation_prevention(b"\x00\x00\x00\x00\x01") == b"\x00\x00\x03\x00\x00\x03\x01"


def test_nal_units_split_three_and_four_byte_start_codes():
    au = b"\x00\x00\x00\x01\x67\x01\x02\x00\x00\x01\x68\x03\x00\x00\x00\x01\x65\x04\x00"
    assert nal_units(au) == [b"\x67\x01\x02", b"\x68\x03", b"\x65\x04\x00"]


@pytest.mark.parametrize(
    "nal",
    [
        b"\x67",  # nothing after the header
        sps_nal(640, 480)[:6],  # truncated
        b"\x67\x42\xc0\x1e" + b"\x00" * 5 + b"\x80",  # an exp-Golomb code of 40 bits
        b"\x68\x42\xc0\x1e",  # a PPS
        b"\x67" + b"\xff" * 2000,  # too long for an SPS
    ],
    ids=["empty", "truncated", "long-code", "not-sps", "too-long"],
)
def test_a_broken_sps_raises_sps_error(nal):
    with pytest.raises(SpsError):
        parse_sps(nal)


def test_random_sps_bytes_raise_nothing_but_sps_error():
    rng = np.random.default_rng(7)
    parsed = 0
    for _ in range(3000):
        nal = b"\x67" + bytes(rng.integers(0, 256, int(rng.integers(0, 60)), np.uint8))
        try:
            size = parse_sps(nal)
        except SpsError:
            continue
        parsed += 1
        assert size.width > 0 and size.height > 0 and size.coded_width % 16 == 0
    assert parsed > 0  # some random SPS are valid: the reader is not refusing everything

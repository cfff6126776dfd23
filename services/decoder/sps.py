"""The picture size an H.264 stream declares, read from its sequence parameter sets before anything decodes.

FFmpeg allocates pictures of the size an SPS declares before it reads a slice, so a 35-byte access unit
declaring 16000x16000 costs it seconds and hundreds of MiB; reading the SPS first (ITU-T H.264 7.3.2.1.1, up
to the cropping window) lets the decoder refuse it. Pure: bytes in, numbers out; hostile input raises
``SpsError``, never more work than the bytes given.
"""

from __future__ import annotations

from dataclasses import dataclass

from arcoord.common.errors import ArcoordError

NAL_SPS = 7
MAX_DIMENSION_PX = 8192  # the largest width or height the admin API registers
MAX_FRAME_PIXELS = 4096 * 2304  # coded pixels of a stream of no registered size: 4K, ~14 MiB a YUV picture
MAX_SPS_BYTES = 1024  # a real SPS is 10-50 bytes; more is not one
MAX_SPS_PER_ACCESS_UNIT = 32  # one per seq_parameter_set_id at most
# profile_idc values whose SPS carries chroma format, bit depths and scaling matrices (7.3.2.1.1)
_HIGH_PROFILES = frozenset({100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135})


class SpsError(ArcoordError):
    """A sequence parameter set that does not parse (truncated, or values outside the standard's ranges)."""


@dataclass(frozen=True)
class SpsSize:
    """What an SPS declares: the coded size (whole macroblocks, what the decoder allocates) and the
    displayed size after the cropping window, in pixels."""

    coded_width: int
    coded_height: int
    width: int
    height: int


def nal_units(access_unit: bytes) -> list[bytes]:
    """The NAL units of an Annex B access unit (header byte first, start codes removed), in order."""
    starts = []
    i = access_unit.find(b"\x00\x00\x01")
    while i >= 0:
        starts.append(i + 3)
        i = access_unit.find(b"\x00\x00\x01", i + 3)
    units = []
    for k, start in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else len(access_unit)
        unit = access_unit[start:end]
        units.append(unit.rstrip(b"\x00") if k + 1 < len(starts) else unit)  # a 4-byte start code's zero
    return [u for u in units if u]


def rbsp(nal: bytes) -> bytes:
    """The payload of a NAL unit without its header byte and its emulation-prevention bytes (00 00 03)."""
    return nal[1:].replace(b"\x00\x00\x03", b"\x00\x00")


class _Bits:
    """Big-endian bit reader with the exp-Golomb codes of 9.1."""

    def __init__(self, data: bytes):
        self._value = int.from_bytes(data, "big")
        self._left = 8 * len(data)

    def u(self, n: int) -> int:
        if n > self._left:
            raise SpsError("SPS ends early")
        self._left -= n
        return (self._value >> self._left) & ((1 << n) - 1)

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
            if zeros > 31:  # the standard's codes fit 32 bits
                raise SpsError("exp-Golomb code longer than 32 bits")
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k % 2 else -(k // 2)


def _skip_scaling_list(bits: _Bits, size: int) -> None:
    last, next_scale = 8, 8
    for _ in range(size):
        if next_scale:
            delta = bits.se()
            if not -128 <= delta <= 127:
                raise SpsError(f"delta_scale {delta} outside -128..127")
            next_scale = (last + delta + 256) % 256
        last = next_scale or last


def _ue_at_most(bits: _Bits, name: str, limit: int) -> int:
    value = bits.ue()
    if value > limit:
        raise SpsError(f"{name} {value} exceeds {limit}")
    return value


def parse_sps(nal: bytes) -> SpsSize:
    """The sizes an SPS NAL unit (header byte first, as ``nal_units`` gives it) declares."""
    if not nal or nal[0] & 0x1F != NAL_SPS:
        raise SpsError("not an SPS NAL unit")
    if len(nal) > MAX_SPS_BYTES:
        raise SpsError(f"SPS of {len(nal)} bytes")
    bits = _Bits(rbsp(nal))
    profile_idc = bits.u(8)
    bits.u(16)  # constraint flags, level_idc
    _ue_at_most(bits, "seq_parameter_set_id", 31)
    chroma_format_idc, separate_colour_planes = 1, 0
    if profile_idc in _HIGH_PROFILES:
        chroma_format_idc = _ue_at_most(bits, "chroma_format_idc", 3)
        if chroma_format_idc == 3:
            separate_colour_planes = bits.u(1)
        _ue_at_most(bits, "bit_depth_luma_minus8", 6)
        _ue_at_most(bits, "bit_depth_chroma_minus8", 6)
        bits.u(1)  # qpprime_y_zero_transform_bypass_flag
        if bits.u(1):  # seq_scaling_matrix_present_flag
            for i in range(8 if chroma_format_idc != 3 else 12):
                if bits.u(1):
                    _skip_scaling_list(bits, 16 if i < 6 else 64)
    _ue_at_most(bits, "log2_max_frame_num_minus4", 12)
    poc_type = _ue_at_most(bits, "pic_order_cnt_type", 2)
    if poc_type == 0:
        _ue_at_most(bits, "log2_max_pic_order_cnt_lsb_minus4", 12)
    elif poc_type == 1:
        bits.u(1)  # delta_pic_order_always_zero_flag
        bits.se()  # offset_for_non_ref_pic
        bits.se()  # offset_for_top_to_bottom_field
        for _ in range(_ue_at_most(bits, "num_ref_frames_in_pic_order_cnt_cycle", 255)):
            bits.se()
    bits.ue()  # max_num_ref_frames
    bits.u(1)  # gaps_in_frame_num_value_allowed_flag
    width_mbs = bits.ue() + 1
    height_map_units = bits.ue() + 1
    frame_mbs_only = bits.u(1)
    if not frame_mbs_only:
        bits.u(1)  # mb_adaptive_frame_field_flag
    bits.u(1)  # direct_8x8_inference_flag
    coded_width = 16 * width_mbs
    coded_height = 16 * height_map_units * (2 - frame_mbs_only)  # map units are field pairs when interlaced
    crop = (0, 0, 0, 0)
    if bits.u(1):  # frame_cropping_flag
        crop = (bits.ue(), bits.ue(), bits.ue(), bits.ue())  # left, right, top, bottom
    chroma_array_type = 0 if separate_colour_planes else chroma_format_idc
    sub_width, sub_height = {0: (1, 1), 1: (2, 2), 2: (2, 1), 3: (1, 1)}[chroma_array_type]
    crop_x, crop_y = sub_width, sub_height * (2 - frame_mbs_only)
    width = coded_width - crop_x * (crop[0] + crop[1])
    height = coded_height - crop_y * (crop[2] + crop[3])
    if width <= 0 or height <= 0:
        raise SpsError(f"cropping window {crop} leaves nothing of {coded_width}x{coded_height}")
    return SpsSize(coded_width, coded_height, width, height)


def declared_sizes(access_unit: bytes) -> list[SpsSize]:
    """The sizes every SPS of ``access_unit`` declares (none when it carries no SPS)."""
    sps = [nal for nal in nal_units(access_unit) if nal[0] & 0x1F == NAL_SPS]
    if len(sps) > MAX_SPS_PER_ACCESS_UNIT:
        raise SpsError(f"{len(sps)} SPS in one access unit")
    return [parse_sps(nal) for nal in sps]

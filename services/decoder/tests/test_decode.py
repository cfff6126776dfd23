"""The decoder's pure parts on real H.264: decoding, corruption and resync, blur, IMU slicing."""

from __future__ import annotations

import resource

import cv2
import numpy as np
import pytest

from arcoord.decoder.decode import DecodeError, H264Decoder, ImuSync, RefusedError, blur_laplacian_var, is_idr
from arcoord.decoder.testing import bomb_access_unit, panning_frames, record_stream, sps_nal


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return float(10 * np.log10(255.0**2 / mse))


def test_every_access_unit_gives_its_picture_at_once(stream):
    decoder = H264Decoder()
    for frame, au in zip(stream.frames, stream.access_units):
        gray = decoder.decode(au)
        assert gray is not None and gray.shape == frame.shape and gray.dtype == np.uint8
        assert psnr_db(gray, frame) > 30.0


def test_decoding_starts_at_an_idr(stream):
    decoder = H264Decoder()
    assert [is_idr(au) for au in stream.access_units[:12]] == stream.keyframes[:12]
    assert all(decoder.decode(au) is None for au in stream.access_units[3:10])  # joined mid-GOP
    assert decoder.decode(stream.access_units[10]) is not None and not decoder.awaiting_idr


@pytest.mark.parametrize(
    "damage",
    [
        lambda au: b"\x00\x00\x00\x01" + bytes(np.random.default_rng(0).integers(0, 256, 3000, np.uint8)),
        lambda au: bytes(np.random.default_rng(1).integers(0, 256, 3000, np.uint8)),
        lambda au: au[: len(au) // 2],  # a lost fragment at the end
    ],
    ids=["garbage-nal", "garbage", "truncated"],
)
def test_a_corrupt_access_unit_raises_then_the_decoder_waits_for_the_next_idr(stream, damage):
    decoder = H264Decoder()
    for au in stream.access_units[:5]:
        assert decoder.decode(au) is not None
    with pytest.raises(DecodeError):
        decoder.decode(damage(stream.access_units[5]))
    assert decoder.awaiting_idr
    assert all(decoder.decode(au) is None for au in stream.access_units[6:10])
    gray = decoder.decode(stream.access_units[10])
    assert gray is not None and psnr_db(gray, stream.frames[10]) > 30.0


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def test_a_bomb_idr_is_refused_before_ffmpeg_sees_it_and_the_stream_goes_on(stream):
    bomb = bomb_access_unit(stream.access_units[0], 16000, 16000)  # 35 bytes: FFmpeg allocated ~670 MiB for it
    decoder = H264Decoder()
    peak_before = peak_rss_mib()
    for _ in range(3):
        with pytest.raises(RefusedError, match="16000x16000") as refused:
            decoder.decode(bomb)
        assert refused.value.reason == "declared_size"
    assert decoder.refused == 3 and decoder._codec is None  # never opened: FFmpeg saw nothing
    assert peak_rss_mib() - peak_before < 64.0
    # a bomb's SPS inside a P frame's access unit, mid-stream, is refused as well
    for au in stream.access_units[:3]:
        assert decoder.decode(au) is not None
    with pytest.raises(RefusedError):
        decoder.decode(b"\x00\x00\x00\x01" + sps_nal(8192, 8192) + stream.access_units[3])
    assert decoder.awaiting_idr and decoder.refused == 4
    assert all(decoder.decode(au) is None for au in stream.access_units[4:10])
    gray = decoder.decode(stream.access_units[10])
    assert gray is not None and psnr_db(gray, stream.frames[10]) > 30.0


def test_a_stream_may_declare_only_the_registered_size():
    vga = record_stream(panning_frames(2, 640, 480), keyint=10)
    hd = record_stream(panning_frames(2, 1920, 1080), keyint=10)
    decoder = H264Decoder(frame_size=(640, 480))
    with pytest.raises(RefusedError, match="1920x1080, the device registered 640x480"):
        decoder.decode(hd.access_units[0])
    # the registered size once cropped, but a huge coded picture: refused by its coded size
    cropped = bomb_access_unit(vga.access_units[0], 2048, 2048).replace(
        sps_nal(2048, 2048), sps_nal(2048, 2048, crop=(0, (2048 - 640) // 2, 0, (2048 - 480) // 2))
    )
    with pytest.raises(RefusedError, match="2048x2048 coded pixels for a 640x480 picture"):
        decoder.decode(cropped)
    assert decoder.decode(vga.access_units[0]).shape == (480, 640)
    assert H264Decoder(frame_size=(1920, 1080)).decode(hd.access_units[0]).shape == (1080, 1920)  # coded 1088
    with pytest.raises(RefusedError, match="over the 307200 allowed"):
        H264Decoder(max_pixels=640 * 480).decode(hd.access_units[0])


def test_an_sps_that_does_not_parse_is_refused(stream):
    au = b"\x00\x00\x00\x01" + sps_nal(640, 480)[:5] + stream.access_units[0]
    decoder = H264Decoder()
    with pytest.raises(RefusedError) as refused:
        decoder.decode(au)
    assert refused.value.reason == "bad_sps" and decoder._codec is None


def test_blur_metric_is_the_variance_of_the_laplacian(stream):
    sharp = stream.frames[0]
    blurred = cv2.GaussianBlur(sharp, (9, 9), 3)
    assert blur_laplacian_var(sharp) == pytest.approx(float(cv2.Laplacian(sharp, cv2.CV_64F).var()))
    assert blur_laplacian_var(blurred) < 0.3 * blur_laplacian_var(sharp)


def test_imu_slices_partition_the_samples_whatever_the_batching(stream):
    rng = np.random.default_rng(3)
    sync = ImuSync()
    imu = stream.imu
    cuts = np.sort(rng.choice(np.arange(1, len(imu)), 25, replace=False))
    batches = np.split(np.arange(len(imu)), cuts)
    slices = []
    for i, stamp_ns in enumerate(stream.stamps_ns):
        # everything up to ~this frame arrives, in uneven batches, some repeated
        while batches and imu.stamps_ns[batches[0][0]] <= stamp_ns + 20_000_000:
            idx = batches.pop(0)
            sync.add(imu.stamps_ns[idx], imu.gyro_rad_s[idx], imu.accel_m_s2[idx])
            sync.add(imu.stamps_ns[idx[:2]], imu.gyro_rad_s[idx[:2]], imu.accel_m_s2[idx[:2]])
        if i % 7 == 3:
            continue  # a frame lost before the decoder: its samples go to the next frame
        got = sync.take(stamp_ns)
        assert np.all(got.stamps_ns <= stamp_ns)
        if slices:
            assert np.all(got.stamps_ns > slices[-1][0])
        slices.append((stamp_ns, got))
    together = np.concatenate([s.stamps_ns for _, s in slices])
    expected = imu.stamps_ns[imu.stamps_ns <= stream.stamps_ns[-1]]
    np.testing.assert_array_equal(together, expected)  # none lost, none twice, in order
    np.testing.assert_allclose(np.concatenate([s.gyro_rad_s for _, s in slices]), imu.gyro_rad_s[: len(expected)])
    assert sync.late == 0


def test_imu_slices_follow_the_camera_clock_and_count_late_samples(stream):
    imu = stream.imu
    shift_ns = 5_000_000  # t_imu = t_cam + 5 ms
    sync = ImuSync(timeshift_cam_imu_ns=shift_ns)
    sync.add(imu.stamps_ns, imu.gyro_rad_s, imu.accel_m_s2)
    first = sync.take(int(stream.stamps_ns[0]))
    assert first.stamps_ns.max() - shift_ns <= stream.stamps_ns[0]
    second = sync.take(int(stream.stamps_ns[1]))
    assert second.stamps_ns.min() - shift_ns > stream.stamps_ns[0]
    assert second.stamps_ns.max() - shift_ns <= stream.stamps_ns[1]
    assert sync.add(first.stamps_ns, first.gyro_rad_s, first.accel_m_s2) == 0 and sync.late == len(first)
    assert len(sync.take(int(stream.stamps_ns[1]))) == 0  # not newer than the last frame: nothing


def test_imu_samples_with_a_non_finite_value_are_dropped_and_counted(stream):
    imu = stream.imu
    gyro, accel = imu.gyro_rad_s.copy(), imu.accel_m_s2.copy()
    gyro[3, 1], accel[7, 2], accel[8, 0] = np.nan, np.inf, -np.inf
    sync = ImuSync()
    assert sync.add(imu.stamps_ns, gyro, accel) == len(imu) - 3 and sync.nonfinite == 3
    got = sync.take(int(stream.stamps_ns[-1]))
    assert np.isfinite(got.gyro_rad_s).all() and np.isfinite(got.accel_m_s2).all()
    assert set(imu.stamps_ns[[3, 7, 8]]).isdisjoint(got.stamps_ns)

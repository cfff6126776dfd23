"""Exposure planning, blur integration, rolling shutter, auto-exposure, lighting and sensor noise."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from arcoord.common.geometry import make_transform
from arcoord.device.synth.camera import PinholeCamera
from arcoord.device.synth.frames import FrameSynthesizer
from arcoord.device.synth.motion import BodyMotion
from arcoord.device.synth.photometric import (
    AutoExposure,
    LightingChange,
    Photometry,
    Sensor,
    integrate,
    plan_exposure,
)
from arcoord.device.synth.scene import build_room


def test_sample_count_follows_image_motion_not_a_fixed_count():
    p = Photometry(max_step_px=1.0)
    slow = plan_exposure(1.0, 0.01, 1.0, 50.0, 480, p)
    fast = plan_exposure(1.0, 0.01, 1.0, 1500.0, 480, p)
    assert len(slow.sample_times_s) == 2
    assert len(fast.sample_times_s) == 16
    assert np.isclose(fast.sample_times_s.mean(), 1.0), "samples are centred on mid-exposure"
    assert fast.sample_times_s.max() - fast.sample_times_s.min() < 0.01
    ideal = plan_exposure(1.0, 0.01, 1.0, 1500.0, 480, Photometry.ideal())
    assert list(ideal.sample_times_s) == [1.0]


def test_rolling_shutter_rows_integrate_their_own_window():
    p = Photometry(rolling_shutter_s=0.02, max_step_px=1.0)
    plan = plan_exposure(2.0, 0.004, 1.0, 2000.0, 100, p)
    np.testing.assert_allclose(plan.row_weights.sum(axis=1), 1.0)
    row_time = plan.row_weights @ plan.sample_times_s
    expected = 2.0 + (np.arange(100) / 99 - 0.5) * 0.02
    np.testing.assert_allclose(row_time, expected, atol=0.0015)


def test_integrate_weights_sum_preserves_a_constant_image():
    plan = plan_exposure(0.5, 0.01, 1.0, 900.0, 4, Photometry(rolling_shutter_s=0.01))
    imgs = [np.full((4, 6), 0.7, np.float32) for _ in plan.sample_times_s]
    np.testing.assert_allclose(integrate(plan, imgs), 0.7, rtol=1e-6)


def test_auto_exposure_lengthens_exposure_when_lights_dim_then_adds_gain():
    ae = AutoExposure(Photometry(exposure_s=0.005, exposure_max_s=0.02, max_gain=4.0, ae_time_constant_s=0.1))
    for _ in range(60):
        ae.update(0.42, 1 / 30)
    assert np.isclose(ae.exposure_s, 0.005, rtol=1e-6) and ae.gain == 1.0
    for _ in range(120):  # a scene 8x darker: exposure saturates at its maximum, gain makes up the rest
        level = 0.42 * (ae.exposure_s * ae.gain) / 0.005 / 8.0
        ae.update(level, 1 / 30)
    assert np.isclose(ae.exposure_s, 0.02) and 1.8 < ae.gain < 2.2


def test_lighting_change_ramps_and_flickers():
    dim = LightingChange(start_s=1.0, duration_s=2.0, gain=0.4, ramp_s=0.5)
    f = dim.factor(np.array([0.5, 1.25, 2.0, 3.5]))
    np.testing.assert_allclose(f, [1.0, 0.7, 0.4, 1.0])
    flicker = LightingChange(start_s=0.0, duration_s=10.0, gain=0.5, ramp_s=0.01, flicker_hz=2.0)
    vals = flicker.factor(np.linspace(0.1, 9.9, 400))
    assert set(np.round(np.unique(vals), 3)) <= {0.5, 0.75, 1.0} and (vals == 0.5).mean() > 0.3


def test_sensor_noise_follows_shot_and_read_noise():
    p = Photometry(vignetting=0.0, psf_sigma_px=0.0, read_noise_dn=1.5, shot_noise_dn_per_e=0.2)
    sensor = Sensor(p, 400, 300, seed=1)
    radiance = np.full((300, 400), 0.6, np.float32)
    img = sensor.expose(radiance, 0.006, 1.0, 1.0).astype(float)
    signal = 0.6 * 0.45 / (0.6 * 0.006) * 0.006 * 255.0
    assert abs(img.mean() - signal) < 0.3
    expected_std = np.sqrt(signal * 0.2 + 1.5**2)
    assert abs(img.std() - expected_std) / expected_std < 0.08
    quiet = Sensor(Photometry.ideal(), 400, 300).expose(radiance, 0.006, 1.0, 1.0)
    assert quiet.std() == 0


@pytest.fixture(scope="module")
def spinning_motion() -> BodyMotion:
    """A body yawing at 1.5 rad/s in the middle of a room, constant rate."""
    t = np.linspace(0.0, 3.0, 601)
    yaw = 1.5 * t
    R = np.stack([np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) for a in yaw])
    from arcoord.common.geometry import quat_wxyz_from_rotation

    return BodyMotion.from_samples(t, np.tile([0.0, 0.0, 1.4], (len(t), 1)), quat_wxyz_from_rotation(R), 0.05)


T_BODY_CAM_FORWARD_X = make_transform(
    np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]), np.zeros(3)
)


def _render(motion, photometry, t):
    scene = build_room(np.array([[-1.0, -1.0, 1.4], [1.0, 1.0, 1.4]]), seed=0)
    cam = PinholeCamera.from_fov(320, 240, 70.0)
    with FrameSynthesizer(scene, cam, photometry, motion, T_BODY_CAM_FORWARD_X) as fs:
        return fs.render(t)


def test_motion_blur_is_integrated_around_mid_exposure(spinning_motion):
    plain = Photometry(
        motion_blur=False, auto_exposure=False, exposure_s=0.02, noise=False, vignetting=0.0, psf_sigma_px=0.0
    )
    sharp = _render(spinning_motion, plain, 1.5)
    blurred = _render(spinning_motion, replace(plain, motion_blur=True), 1.5)
    early = _render(spinning_motion, plain, 1.5 - 0.01)
    # 1.5 rad/s * 0.02 s * f (228 px) = 7 px of motion: as many samples, much less sharpness.
    assert 7 <= blurred.samples <= 9
    lap = lambda im: cv2.Laplacian(im, cv2.CV_64F).var()  # noqa: E731
    assert lap(blurred.image) < 0.5 * lap(sharp.image)
    # Stamped at mid-exposure: the blurred frame equals the sharp frame at its stamp smeared by the
    # motion (a horizontal box of the blur length: the camera yaws), not a sharp frame from earlier.
    length_px = blurred.image_speed_px_s * 0.02
    kernel = np.ones((1, int(round(length_px)))) / round(length_px)
    smear = lambda im: cv2.filter2D(np.float32(im), -1, kernel)  # noqa: E731
    err_mid = np.abs(smear(sharp.image) - np.float32(blurred.image))[20:-20, 20:-20].mean()
    err_early = np.abs(smear(early.image) - np.float32(blurred.image))[20:-20, 20:-20].mean()
    assert err_mid < 0.5 * err_early

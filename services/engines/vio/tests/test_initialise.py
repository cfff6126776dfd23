"""Initialisation: a static start on real EuRoC data against its ground-truth biases, and the pieces of it."""

from __future__ import annotations

import numpy as np

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import ImuSamples, read_euroc
from arcoord.common.geometry import rotation_from_quat_wxyz, so3_exp
from arcoord.engines.offline import run_offline
from arcoord.engines.vio.engine import VioEngine
from arcoord.engines.vio.initialise import detect_stillness, gravity_aligned_rotation
from arcoord.engines.vio.settings import VioSettings


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_static_start_on_real_euroc_finds_gravity_and_the_gyro_bias(euroc_excerpt):
    """The drone rests (rotors shaking its IMU) for the excerpt's 4.7 s: a static start, then no drift.

    Bounds: gravity direction within 1.5 deg of the ground truth's (an accelerometer bias of |b_a| ~0.11
    m/s^2, in the ground truth, tilts a static start by ~0.65 deg and cannot be told apart from tilt at
    rest; measured 0.63 deg), gyro bias within 0.005 rad/s of the ground truth's (|b_g| = 0.08 rad/s;
    measured 0.002), first pose within 1 s, and under 2 cm of drift over the rest (zero-velocity updates;
    measured 6 mm, 27 cm without them).
    """
    sequence = read_euroc(euroc_excerpt)
    gt = sequence.groundtruth
    engine = VioEngine("vio", DeviceCalibration.of_sequence(sequence))
    run = run_offline(engine, sequence)
    assert run.time_to_first_pose_s() is not None and run.time_to_first_pose_s() < 1.0
    first = int(np.argmax(run.valid))
    assert run.valid[first:].all() and all(o.metric for o in run.outputs[first:])
    assert {o.state for o in run.outputs[:first]} == {"INITIALIZING"}
    assert {o.map_epoch for o in run.outputs[first:]} == {0}
    j = int(np.searchsorted(gt.stamps_ns, run.stamps_ns[first]))
    T = run.outputs[first].T_local_body
    down_estimated = T[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # gravity in the body frame
    down_true = rotation_from_quat_wxyz(gt.quats_wxyz[j]).T @ np.array([0.0, 0.0, -1.0])
    assert _angle_deg(down_estimated, down_true) < 1.5
    gyro_bias = np.asarray(engine.smoother.bias().gyroscope())
    assert np.linalg.norm(gyro_bias - gt.gyro_bias_rad_s[j]) < 0.005
    positions = run.trajectory.positions_m
    assert np.max(np.linalg.norm(positions - positions[0], axis=1)) < 0.02


def test_gravity_aligned_rotation_takes_up_onto_z():
    rng = np.random.default_rng(3)
    for _ in range(20):
        up = rng.normal(size=3)
        R = gravity_aligned_rotation(up)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ (up / np.linalg.norm(up)), [0.0, 0.0, 1.0], atol=1e-9)
    assert np.allclose(gravity_aligned_rotation(np.array([0.0, 0.0, -2.0])) @ [0, 0, -1.0], [0, 0, 1.0])


def _imu(gyro: np.ndarray, accel: np.ndarray) -> ImuSamples:
    n = len(gyro)
    return ImuSamples(np.arange(n, dtype=np.int64) * 5_000_000, gyro, accel)


def test_stillness_ignores_vibration_but_not_motion_or_image_flow():
    settings = VioSettings()
    rng = np.random.default_rng(0)
    n = 130  # 0.65 s at 200 Hz
    g_body = so3_exp(np.array([0.3, -0.2, 0.0])).T @ np.array([0.0, 0.0, 9.81])
    shaking_gyro = rng.normal(0.0, 0.04, (n, 3))  # a resting drone's rotors: large but zero-mean
    shaking_accel = g_body + rng.normal(0.0, 0.3, (n, 3))
    assert detect_stillness(_imu(shaking_gyro, shaking_accel), 0.3, settings)
    assert not detect_stillness(_imu(shaking_gyro, shaking_accel), 5.0, settings)  # the image moves
    t = np.arange(n) * 0.005
    swaying = g_body + np.outer(np.sin(2 * np.pi * 1.5 * t), [0.8, 0.0, 0.0])  # a hand's 1.5 Hz sway
    assert not detect_stillness(_imu(shaking_gyro, swaying), 0.3, settings)
    turning = shaking_gyro + np.outer(np.linspace(0.0, 0.5, n), [0.0, 0.0, 1.0])
    assert not detect_stillness(_imu(turning, shaking_accel), 0.3, settings)
    assert not detect_stillness(_imu(shaking_gyro[:40], shaking_accel[:40]), 0.3, settings)  # too short

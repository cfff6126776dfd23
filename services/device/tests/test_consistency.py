"""Images, extrinsic, stamps and IMU of a written sequence agree with each other.

The gyroscope integrated between two frames' stamps (shifted by the camera-IMU time offset, and
turned into the camera frame by T_BS) must equal the rotation estimated from the two rendered
images alone (essential matrix, LO-RANSAC and refinement with pycolmap) to under 0.1 degree.
"""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.geometry import rotation_angle_rad, so3_exp
from arcoord.device.synth.imu import ImuNoise
from arcoord.device.synth.photometric import Photometry
from arcoord.device.synth.sequence import DeviceSpec, SynthConfig, synthesize


@pytest.fixture(scope="module")
def ideal_sequence(tmp_path_factory):
    """4 s of handheld walk at 640x480 without blur or noise, noise-free IMU, a 4 ms camera-IMU shift."""
    out = tmp_path_factory.mktemp("consistency")
    spec = DeviceSpec(trajectory="walk", seconds=4.0, seed=1, timeshift_cam_imu_s=0.004)
    synthesize(SynthConfig(devices=(spec,), photometry=Photometry.ideal(), imu_noise=ImuNoise.none()), out)
    return read_euroc(out)


def gyro_rotation(stamps_ns: np.ndarray, gyro_rad_s: np.ndarray, t0_ns: int, t1_ns: int) -> np.ndarray:
    """R_b0_b1 from gyroscope samples integrated (linearly interpolated, midpoint rule) over [t0, t1]."""
    grid = np.linspace(t0_ns, t1_ns, 2001)
    g = np.stack([np.interp(grid, stamps_ns, gyro_rad_s[:, k]) for k in range(3)], axis=1)
    dt = (grid[1] - grid[0]) * 1e-9
    R = np.eye(3)
    for k in range(len(grid) - 1):
        R = R @ so3_exp(0.5 * (g[k] + g[k + 1]) * dt)
    return R


def image_rotation(img0: np.ndarray, img1: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float]:
    """R_c1_c0 from two images and its spread (deg) over bootstrap resamples of the correspondences.

    KLT tracks checked forwards and backwards, LO-RANSAC, refinement of the Sampson error. The spread
    says how well these two views determine the rotation: forward motion towards a near wall
    leaves rotation and translation coupled (the bas-relief ambiguity), and then no image-based
    check can be precise.
    """
    p0 = cv2.goodFeaturesToTrack(img0, 1500, 0.003, 6)
    lk = dict(winSize=(21, 21), maxLevel=4, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    p1, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, p0, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, None, **lk)
    ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (np.linalg.norm(back - p0, axis=2)[:, 0] < 0.1)
    x0, x1 = p0[ok, 0].astype(float), p1[ok, 0].astype(float)
    h, w = img0.shape
    cam = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    options = pycolmap.RANSACOptions()
    options.max_error = 0.5
    options.random_seed = 0
    est = pycolmap.estimate_relative_pose(cam, x0, cam, x1, options)
    inliers = np.asarray(est["inlier_mask"], bool).ravel()
    refined = pycolmap.refine_relative_pose(est["cam2_from_cam1"], cam, x0, cam, x1, inliers)
    R = refined["cam2_from_cam1"].rotation.matrix()
    rng = np.random.default_rng(0)
    idx = np.flatnonzero(inliers)
    spread = 0.0
    for _ in range(8):
        pick = rng.choice(idx, size=len(idx), replace=True)
        boot = pycolmap.refine_relative_pose(
            refined["cam2_from_cam1"], cam, x0[pick], cam, x1[pick], np.ones(len(pick), bool)
        )
        spread = max(spread, np.degrees(rotation_angle_rad(boot["cam2_from_cam1"].rotation.matrix() @ R.T)))
    assert len(idx) > 200
    return R, spread


def test_gyro_rotation_matches_the_images(ideal_sequence):
    seq = ideal_sequence
    imu, gt = seq.imu, seq.groundtruth
    shift_ns = int(round(seq.imu_calibration.timeshift_cam_imu_s * 1e9))
    R_bc = seq.camera.T_body_cam[:3, :3]
    errors_deg = []
    for i in range(15, len(seq) - 10, 6):
        j = i + 8
        t0, t1 = seq.frame_stamps_ns[i] + shift_ns, seq.frame_stamps_ns[j] + shift_ns
        p0 = [np.interp(t0, gt.stamps_ns, gt.positions_m[:, k]) for k in range(3)]
        p1 = [np.interp(t1, gt.stamps_ns, gt.positions_m[:, k]) for k in range(3)]
        if np.linalg.norm(np.subtract(p1, p0)) < 0.08:
            continue  # too little baseline for a well-conditioned essential matrix
        R_c0_c1_gyro = R_bc.T @ gyro_rotation(imu.stamps_ns, imu.gyro_rad_s, t0, t1) @ R_bc
        R_c1_c0_img, spread_deg = image_rotation(seq.image(i), seq.image(j), seq.camera.K)
        if spread_deg > 0.045:
            continue  # these two views do not pin the rotation down to well under 0.1 deg (max of 8 ~ 2 sigma)
        errors_deg.append(np.degrees(rotation_angle_rad(R_c1_c0_img @ R_c0_c1_gyro)))
    assert len(errors_deg) >= 5
    assert max(errors_deg) < 0.1, errors_deg


def test_a_wrong_time_offset_is_detected(ideal_sequence):
    """The same check fails when the camera-IMU shift is ignored on a fast-turning pair: it is not vacuous."""
    seq = ideal_sequence
    imu = seq.imu
    R_bc = seq.camera.T_body_cam[:3, :3]
    w = np.linalg.norm(imu.gyro_rad_s, axis=1)
    # The frame pair around the fastest rotation.
    stamps = seq.frame_stamps_ns
    rate_at_frames = np.interp(stamps, imu.stamps_ns, w)
    i = int(np.clip(np.argmax(rate_at_frames[:-8]), 0, len(seq) - 9))
    j = i + 8
    R_img, _ = image_rotation(seq.image(i), seq.image(j), seq.camera.K)
    errs = {}
    for shift_ns in (4_000_000, -20_000_000):
        R_gyro = (
            R_bc.T @ gyro_rotation(imu.stamps_ns, imu.gyro_rad_s, stamps[i] + shift_ns, stamps[j] + shift_ns) @ R_bc
        )
        errs[shift_ns] = np.degrees(rotation_angle_rad(R_img @ R_gyro))
    assert errs[-20_000_000] > 3 * errs[4_000_000]


def test_written_imu_dead_reckons_the_written_ground_truth(ideal_sequence):
    """The IMU file, integrated from the ground-truth state, follows the ground-truth file for 3 s."""
    from arcoord.common.geometry import rotation_from_quat_wxyz
    from arcoord.device.synth.imu import integrate_imu

    imu, gt = ideal_sequence.imu, ideal_sequence.groundtruth
    assert np.array_equal(imu.stamps_ns, gt.stamps_ns)
    k0, k1 = 100, 700  # 0.5 s to 3.5 s
    t = (imu.stamps_ns[k0:k1] - imu.stamps_ns[k0]) / 1e9
    R, p, _ = integrate_imu(
        rotation_from_quat_wxyz(gt.quats_wxyz[k0]),
        gt.positions_m[k0],
        gt.velocities_m_s[k0],
        t,
        imu.gyro_rad_s[k0:k1] - gt.gyro_bias_rad_s[k0:k1],
        imu.accel_m_s2[k0:k1] - gt.accel_bias_m_s2[k0:k1],
    )
    assert np.linalg.norm(p - gt.positions_m[k0:k1], axis=1).max() < 0.01
    R_gt = rotation_from_quat_wxyz(gt.quats_wxyz[k0:k1])
    assert np.degrees(rotation_angle_rad(np.swapaxes(R, 1, 2) @ R_gt)).max() < 0.05

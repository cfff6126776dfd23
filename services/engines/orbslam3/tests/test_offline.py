"""ORB-SLAM3 settings files and the offline runner (ORB-SLAM3 runs in a spawned process)."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pyorbslam3  # noqa: F401  (the ORB-SLAM3 bindings are a test requirement: fail loudly if missing)
import pytest

from arcoord.common.datasets.euroc import CameraCalibration, ImuCalibration, read_euroc
from arcoord.common.errors import VocabularyError
from arcoord.engines.orbslam3.offline import (
    check_vocabulary_file,
    run_orbslam3_isolated,
)
from arcoord.engines.orbslam3.settings import settings_yaml, write_settings


def read_with_opencv(path) -> cv2.FileStorage:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert storage.isOpened()
    return storage


def euroc_like_camera() -> CameraCalibration:
    T_body_cam = np.array(
        [
            [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
            [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
            [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    return CameraCalibration(
        752, 480, 458.654, 457.296, 367.215, 248.375,
        distortion_coefficients=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
        T_body_cam=T_body_cam, rate_hz=20.0,
    )  # fmt: skip


def test_settings_types_are_what_orbslam3_requires(tmp_path):
    imu = ImuCalibration(rate_hz=200.0, gyroscope_noise_density=1.6968e-04, accelerometer_random_walk=3e-3)
    fs = read_with_opencv(write_settings(tmp_path / "s.yaml", euroc_like_camera(), imu))
    assert fs.getNode("File.version").string() == "1.0"
    assert fs.getNode("Camera.type").string() == "PinHole"
    for key in ("Camera.width", "Camera.height", "Camera.fps", "Camera.RGB", "ORBextractor.nFeatures",
                "ORBextractor.nLevels", "ORBextractor.iniThFAST", "ORBextractor.minThFAST"):  # fmt: skip
        assert fs.getNode(key).isInt(), key
    for key in ("Camera1.fx", "Camera1.k1", "Camera1.p2", "IMU.NoiseGyro", "IMU.AccWalk", "IMU.Frequency",
                "ORBextractor.scaleFactor"):  # fmt: skip
        assert fs.getNode(key).isReal(), key
    assert fs.getNode("Camera.fps").real() == 20 and fs.getNode("Camera.width").real() == 752
    assert fs.getNode("Camera1.cy").real() == 248.375 and fs.getNode("Camera1.p2").real() == 1.76187114e-05
    assert fs.getNode("IMU.NoiseGyro").real() == 1.6968e-04 and fs.getNode("IMU.Frequency").real() == 200.0
    T_b_c1 = fs.getNode("IMU.T_b_c1").mat()
    assert T_b_c1.dtype == np.float32  # dt: f, as ORB-SLAM3's Converter expects
    np.testing.assert_allclose(T_b_c1, euroc_like_camera().T_body_cam, atol=1e-7)
    assert fs.getNode("Camera1.k3").empty()


def test_settings_without_imu_or_distortion(tmp_path):
    camera = CameraCalibration(640, 480, 400.0, 400.0, 319.5, 239.5, rate_hz=30.0)
    text = settings_yaml(camera)
    assert "IMU." not in text and "Camera1.k1" not in text  # no undistortion pass for ideal images
    path = tmp_path / "mono.yaml"
    path.write_text(text)
    assert read_with_opencv(path).getNode("Camera1.cx").real() == 319.5


def test_settings_for_fisheye_and_body_not_imu(tmp_path):
    T_body_imu = np.eye(4)
    T_body_imu[:3, 3] = [0.1, 0.0, 0.0]
    camera = CameraCalibration(
        512, 512, 190.0, 190.0, 254.9, 256.8, distortion_model="equidistant",
        distortion_coefficients=(0.0034, 0.0007, -0.0015, 0.0002), rate_hz=20.0,
    )  # fmt: skip
    fs_path = write_settings(tmp_path / "fish.yaml", camera, ImuCalibration(T_body_imu=T_body_imu))
    fs = read_with_opencv(fs_path)
    assert fs.getNode("Camera.type").string() == "KannalaBrandt8"
    assert fs.getNode("Camera1.k4").real() == 0.0002
    # ORB-SLAM3's body is the IMU: T_b_c1 = T_imu_cam = inv(T_body_imu) T_body_cam
    np.testing.assert_allclose(fs.getNode("IMU.T_b_c1").mat()[:3, 3], [-0.1, 0.0, 0.0], atol=1e-7)


def test_vocabulary_file_checks(tmp_path, small_vocabulary_path):
    check_vocabulary_file(small_vocabulary_path)
    with pytest.raises(VocabularyError, match="does not exist"):
        check_vocabulary_file(tmp_path / "missing.txt")
    wrong_name = tmp_path / "voc.bin"
    wrong_name.write_text(small_vocabulary_path.read_text())
    with pytest.raises(VocabularyError, match=r"\*.txt"):
        check_vocabulary_file(wrong_name)
    bad = tmp_path / "bad.txt"
    bad.write_text("30 6  0 0\n0 1 " + "0 " * 32 + "1.0")
    with pytest.raises(VocabularyError, match="outside what ORB-SLAM3 accepts"):
        check_vocabulary_file(bad)


@pytest.mark.parametrize("mode", ["mono", "mono_inertial"])
def test_static_real_drone_does_not_initialise(euroc_excerpt, small_vocabulary_path, mode, tmp_path):
    """The V1_01 drone rests on the ground: no parallax, so ORB-SLAM3 honestly never initialises.

    This also proves ORB-SLAM3 loads the trained vocabulary (a bad file makes it exit).
    """
    sequence = read_euroc(euroc_excerpt)
    log_path = tmp_path / "orbslam3.log"
    live, final = run_orbslam3_isolated(sequence, small_vocabulary_path, log_path=log_path, mode=mode, max_frames=40)
    assert "Vocabulary loaded" in log_path.read_text(), "ORB-SLAM3's own output goes to the log file"
    assert len(live) == 40
    np.testing.assert_array_equal(live.stamps_ns, sequence.frame_stamps_ns[:40])
    assert set(live.states) == {"NOT_INITIALIZED"}
    assert not live.pose_valid.any() and np.isnan(live.T_world_cam).all()
    assert not live.imu_initialized.any()
    assert final is None
    assert live.load_time_s < 10.0, f"vocabulary + system load took {live.load_time_s:.1f} s"
    print(f"ORB-SLAM3 {mode} load time {live.load_time_s:.2f} s")


def test_moving_camera_initialises_and_returns_the_final_trajectory(
    planar_texture_sequence, planar_camera_pose, small_vocabulary_path
):
    """A camera moving over a textured plane: monocular ORB-SLAM3 initialises and keeps tracking."""
    sequence = read_euroc(planar_texture_sequence)
    live, final = run_orbslam3_isolated(sequence, small_vocabulary_path, mode="mono")
    assert live.pose_valid.sum() >= 40, live.states
    first_valid = int(np.argmax(live.pose_valid))
    assert live.pose_valid[first_valid:].all(), "tracking is not lost once initialised"
    assert np.isfinite(live.T_world_cam[live.pose_valid]).all()
    assert final is not None and len(final.stamps_ns) >= 40
    assert np.isin(final.stamps_ns, sequence.frame_stamps_ns).all()
    # the final poses live in the first keyframe's camera frame, as the live ones do (monocular)
    live_traj = live.trajectory()
    common, i_live, i_final = np.intersect1d(live_traj.stamps_ns, final.stamps_ns, return_indices=True)
    assert len(common) >= 40
    extent = np.ptp(final.positions_m, axis=0).max()
    gap = np.linalg.norm(live_traj.positions_m[i_live] - final.positions_m[i_final], axis=1)
    assert extent > 0.05 and np.median(gap) < 0.3 * extent
    # the estimated camera moves along the true path up to scale: compare displacement directions
    true_t = np.array([planar_camera_pose(i / 20.0)[1] for i in np.searchsorted(sequence.frame_stamps_ns, common)])
    est = final.positions_m[i_final]
    correlation = abs(np.corrcoef(true_t[:, 0], est[:, 0])[0, 1])
    assert correlation > 0.8, correlation


def test_a_second_system_in_one_process_is_refused(planar_texture_sequence, small_vocabulary_path):
    code = f"""
import sys
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.errors import ArcoordError
from arcoord.engines.orbslam3.offline import run_orbslam3
sequence = read_euroc({str(planar_texture_sequence)!r})
run_orbslam3(sequence, {str(small_vocabulary_path)!r}, progress=False, max_frames=3)
try:
    run_orbslam3(sequence, {str(small_vocabulary_path)!r}, progress=False, max_frames=3)
except ArcoordError as exc:
    sys.exit(0 if "run_orbslam3_isolated" in str(exc) else 2)
sys.exit(1)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert result.returncode == 0, result.stderr.decode()[-2000:]

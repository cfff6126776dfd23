"""EuRoC ASL reading (real excerpt), write-read round trip and error messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arcoord.common.datasets.euroc import (
    CameraCalibration,
    EurocWriter,
    GroundTruth,
    ImuCalibration,
    ImuSamples,
    read_euroc,
    read_groundtruth,
)
from arcoord.common.errors import DatasetError


def make_camera(width: int = 64, height: int = 48) -> CameraCalibration:
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.0123456789012345, -0.0646769867680001, 1e-05]
    return CameraCalibration(
        width=width,
        height=height,
        fu=458.654,
        fv=457.296,
        cu=31.5,
        cv=23.75,
        distortion_coefficients=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
        T_body_cam=T,
        rate_hz=30.0,
    )


def make_imu_calibration() -> ImuCalibration:
    return ImuCalibration(
        rate_hz=400.0,
        gyroscope_noise_density=1e-4,
        gyroscope_random_walk=3.3e-06,
        accelerometer_noise_density=0.00123456789,
        accelerometer_random_walk=5e-05,
        timeshift_cam_imu_s=-0.00337,
    )


def make_random_sequence(rng: np.random.Generator, n_frames: int = 5, n_imu: int = 70):
    frame_stamps = 1_700_000_000_123_456_789 + np.arange(n_frames, dtype=np.int64) * 33_333_333
    images = [rng.integers(0, 256, size=(48, 64), dtype=np.uint8) for _ in range(n_frames)]
    imu_stamps = frame_stamps[0] - 1_000_001 + np.arange(n_imu, dtype=np.int64) * 2_500_000
    imu = ImuSamples(imu_stamps, rng.normal(size=(n_imu, 3)) * 0.3, rng.normal(size=(n_imu, 3)) + [0, 0, 9.81])
    q = rng.normal(size=(n_frames, 4))
    gt = GroundTruth(
        frame_stamps,
        rng.normal(size=(n_frames, 3)),
        q / np.linalg.norm(q, axis=1, keepdims=True),
        rng.normal(size=(n_frames, 3)),
        rng.normal(size=(n_frames, 3)) * 1e-3,
        rng.normal(size=(n_frames, 3)) * 1e-2,
    )
    return frame_stamps, images, imu, gt


def write_sequence(root: Path, frame_stamps, images, imu, gt) -> None:
    with EurocWriter(root, make_camera(), make_imu_calibration()) as writer:
        for stamp, image in zip(frame_stamps, images):
            writer.write_frame(stamp, image)
        writer.write_imu(ImuSamples(imu.stamps_ns[:30], imu.gyro_rad_s[:30], imu.accel_m_s2[:30]))
        writer.write_imu(ImuSamples(imu.stamps_ns[30:], imu.gyro_rad_s[30:], imu.accel_m_s2[30:]))
        writer.write_groundtruth(gt)


@pytest.fixture
def written_sequence(tmp_path):
    """A small random sequence written with EurocWriter; yields (root, frames, images, imu, gt)."""
    data = make_random_sequence(np.random.default_rng(7))
    root = tmp_path / "seq"
    write_sequence(root, *data)
    return (root, *data)


# ------------------------------------------------------------------------------- real excerpt


def test_real_excerpt_camera_and_frames(euroc_excerpt):
    seq = read_euroc(euroc_excerpt)
    assert len(seq) == 95
    cam = seq.camera
    assert (cam.width, cam.height, cam.rate_hz) == (752, 480, 20.0)
    assert cam.intrinsics == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion_model == "radial-tangential"
    assert cam.distortion_coefficients == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    np.testing.assert_allclose(cam.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    assert cam.T_body_cam[0, 0] == 0.0148655429818 and cam.T_body_cam[1, 3] == -0.064676986768
    assert cam.T_body_cam[2, 2] == 0.999660727178
    np.testing.assert_allclose(cam.T_body_cam[:3, :3] @ cam.T_body_cam[:3, :3].T, np.eye(3), atol=1e-6)
    assert seq.frame_stamps_ns.dtype == np.int64 and seq.frame_stamps_ns[0] == 1403715273262142976
    assert np.all(np.diff(seq.frame_stamps_ns) > 0)
    image = seq.image(0)
    assert image.dtype == np.uint8 and image.shape == (480, 752) and image.std() > 10
    stamp, first = next(seq.iter_frames())
    assert stamp == seq.frame_stamps_ns[0] and np.array_equal(first, image)
    # the mav0 folder opens the same sequence
    assert read_euroc(euroc_excerpt / "mav0").frame_paths == seq.frame_paths


def test_real_excerpt_imu(euroc_excerpt):
    seq = read_euroc(euroc_excerpt)
    calib = seq.imu_calibration
    assert calib.rate_hz == 200.0 and calib.timeshift_cam_imu_s == 0.0
    assert calib.gyroscope_noise_density == 1.6968e-04 and calib.gyroscope_random_walk == 1.9393e-05
    assert calib.accelerometer_noise_density == 2.0e-3 and calib.accelerometer_random_walk == 3.0e-3
    np.testing.assert_array_equal(calib.T_body_imu, np.eye(4))
    imu = seq.imu
    assert len(imu) == 29120
    assert imu.stamps_ns[0] == 1403715273262142976
    assert imu.accel_m_s2[0, 0] == 9.0874956666666655 and imu.gyro_rad_s[0, 2] == 0.07749261878854824
    np.testing.assert_allclose(np.median(np.diff(imu.stamps_ns)), 5e6, rtol=1e-3)
    # at rest: |accel| is gravity
    np.testing.assert_allclose(np.linalg.norm(imu.accel_m_s2[:400], axis=1).mean(), 9.81, atol=0.15)
    chunk = seq.imu_between(int(seq.frame_stamps_ns[0]), int(seq.frame_stamps_ns[1]))
    assert len(chunk) == 10
    assert chunk.stamps_ns[0] > seq.frame_stamps_ns[0] and chunk.stamps_ns[-1] <= seq.frame_stamps_ns[1]


def test_real_excerpt_groundtruth(euroc_excerpt):
    gt = read_euroc(euroc_excerpt).groundtruth
    assert gt is not None and len(gt) == 2895
    np.testing.assert_allclose(np.median(np.diff(gt.stamps_ns)), 50e6, rtol=1e-3)
    assert (gt.stamps_ns[-1] - gt.stamps_ns[0]) / 1e9 > 144
    np.testing.assert_array_equal(gt.positions_m[0], [0.878895, 2.1834, 0.948427])
    np.testing.assert_array_equal(gt.quats_wxyz[0], [0.069433, -0.824237, -0.106942, -0.551702])
    np.testing.assert_array_equal(gt.velocities_m_s[0], [0.00157587, 0.00179383, -0.00231615])
    np.testing.assert_array_equal(gt.gyro_bias_rad_s[0], [-0.00224703, 0.0215352, 0.0770299])
    np.testing.assert_array_equal(gt.accel_bias_m_s2[0], [-0.0180115, 0.0659796, 0.0309774])
    np.testing.assert_allclose(np.linalg.norm(gt.quats_wxyz, axis=1), 1.0, atol=1e-5)
    # the same file, given as a path
    direct = read_groundtruth(euroc_excerpt / "groundtruth_V1_01_20hz.csv")
    np.testing.assert_array_equal(direct.stamps_ns, gt.stamps_ns)


# ------------------------------------------------------------------------------- round trip


def test_round_trip_every_field(written_sequence):
    root, frame_stamps, images, imu, gt = written_sequence
    seq = read_euroc(root)

    cam, ref = seq.camera, make_camera()
    assert (cam.width, cam.height, cam.rate_hz) == (ref.width, ref.height, ref.rate_hz)
    np.testing.assert_allclose(cam.intrinsics, ref.intrinsics, rtol=1e-9)
    np.testing.assert_allclose(cam.distortion_coefficients, ref.distortion_coefficients, rtol=1e-9)
    assert cam.distortion_model == ref.distortion_model
    np.testing.assert_allclose(cam.T_body_cam, ref.T_body_cam, rtol=1e-9, atol=0)

    calib, ref_imu = seq.imu_calibration, make_imu_calibration()
    for name in (
        "rate_hz",
        "gyroscope_noise_density",
        "gyroscope_random_walk",
        "accelerometer_noise_density",
        "accelerometer_random_walk",
        "timeshift_cam_imu_s",
    ):
        assert getattr(calib, name) == pytest.approx(getattr(ref_imu, name), rel=1e-9), name
    np.testing.assert_array_equal(calib.T_body_imu, ref_imu.T_body_imu)

    np.testing.assert_array_equal(seq.frame_stamps_ns, frame_stamps)
    assert [p.name for p in seq.frame_paths] == [f"{s}.png" for s in frame_stamps]
    for i, image in enumerate(images):
        np.testing.assert_array_equal(seq.image(i), image)

    np.testing.assert_array_equal(seq.imu.stamps_ns, imu.stamps_ns)
    np.testing.assert_allclose(seq.imu.gyro_rad_s, imu.gyro_rad_s, rtol=1e-9, atol=0)
    np.testing.assert_allclose(seq.imu.accel_m_s2, imu.accel_m_s2, rtol=1e-9, atol=0)

    read_gt = seq.groundtruth
    np.testing.assert_array_equal(read_gt.stamps_ns, gt.stamps_ns)
    for name in ("positions_m", "quats_wxyz", "velocities_m_s", "gyro_bias_rad_s", "accel_bias_m_s2"):
        np.testing.assert_allclose(getattr(read_gt, name), getattr(gt, name), rtol=1e-9, atol=0, err_msg=name)


def test_written_files_follow_euroc_conventions(written_sequence):
    root = written_sequence[0]
    cam_yaml = (root / "mav0" / "cam0" / "sensor.yaml").read_text().splitlines()
    assert cam_yaml[0] == "%YAML:1.0"
    keys = [line.split(":")[0] for line in cam_yaml if line and not line.startswith((" ", "#", "%"))]
    assert keys[:9] == [
        "sensor_type",
        "comment",
        "T_BS",
        "rate_hz",
        "resolution",
        "camera_model",
        "intrinsics",
        "distortion_model",
        "distortion_coefficients",
    ]
    assert "  cols: 4" in cam_yaml and "  rows: 4" in cam_yaml
    imu_yaml = (root / "mav0" / "imu0" / "sensor.yaml").read_text()
    assert imu_yaml.startswith("%YAML:1.0\n") and "gyroscope_noise_density: 0.0001 " in imu_yaml
    assert (root / "mav0" / "body.yaml").read_text().startswith("%YAML:1.0")
    assert (root / "mav0" / "cam0" / "data.csv").read_text().startswith("#timestamp [ns],filename\n")
    gt_header = (root / "mav0" / "state_groundtruth_estimate0" / "data.csv").read_text().splitlines()[0]
    assert gt_header.startswith("#timestamp, p_RS_R_x [m]") and gt_header.count(",") == 16


def test_imu_between_is_half_open(written_sequence):
    root, _, _, imu, _ = written_sequence
    seq = read_euroc(root)
    t0, t1 = int(imu.stamps_ns[3]), int(imu.stamps_ns[8])
    np.testing.assert_array_equal(seq.imu_between(t0, t1).stamps_ns, imu.stamps_ns[4:9])
    assert len(seq.imu_between(t1, t0)) == 0


# ------------------------------------------------------------------------------- errors


def test_missing_folder_and_files(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        read_euroc(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a EuRoC sequence"):
        read_euroc(tmp_path)
    (tmp_path / "mav0" / "cam0").mkdir(parents=True)
    with pytest.raises(DatasetError, match="missing EuRoC sensor file .*cam0/sensor.yaml"):
        read_euroc(tmp_path)
    with pytest.raises(DatasetError, match="no ground truth"):
        read_groundtruth(tmp_path)


def test_malformed_rows_name_file_and_line(written_sequence):
    root = written_sequence[0]
    imu_csv = root / "mav0" / "imu0" / "data.csv"
    lines = imu_csv.read_text().splitlines()
    lines[5] = lines[5].replace(",", ",x", 1)
    imu_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"imu0/data.csv:6: malformed row"):
        read_euroc(root).imu
    lines[5] = "123,4,5"
    imu_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"imu0/data.csv:6: expected 7 comma-separated values, got 3"):
        read_euroc(root).imu


def test_unsorted_stamps_are_rejected(written_sequence):
    root = written_sequence[0]
    cam_csv = root / "mav0" / "cam0" / "data.csv"
    lines = cam_csv.read_text().splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    cam_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"cam0/data.csv:4: stamp .* is not after the previous"):
        read_euroc(root)


def test_image_size_mismatch_is_rejected(written_sequence):
    import cv2

    root = written_sequence[0]
    seq = read_euroc(root)
    cv2.imwrite(str(seq.frame_paths[2]), np.zeros((10, 20), np.uint8))
    with pytest.raises(DatasetError, match="image is 20x10 but cam0/sensor.yaml says 64x48"):
        seq.image(2)


def test_missing_image_is_rejected(written_sequence):
    root = written_sequence[0]
    seq = read_euroc(root)
    seq.frame_paths[1].unlink()
    with pytest.raises(DatasetError, match="1 image\\(s\\) listed .* are missing"):
        read_euroc(root)


def test_writer_rejects_bad_input(tmp_path):
    with EurocWriter(tmp_path / "a", make_camera(), make_imu_calibration()) as writer:
        writer.write_frame(100, np.zeros((48, 64), np.uint8))
        with pytest.raises(DatasetError, match="not after the previous"):
            writer.write_frame(100, np.zeros((48, 64), np.uint8))
        with pytest.raises(DatasetError, match="frame must be uint8 of shape"):
            writer.write_frame(200, np.zeros((48, 64), np.float32))
    with pytest.raises(DatasetError, match="already exists and is not empty"):
        EurocWriter(tmp_path / "a", make_camera(), make_imu_calibration()).open()
    with pytest.raises(DatasetError, match="strictly increasing"):
        ImuSamples(np.array([2, 1]), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(DatasetError, match="T_body_cam must be a finite 4x4"):
        CameraCalibration(10, 10, 1.0, 1.0, 5.0, 5.0, T_body_cam=np.eye(3))


def test_groundtruth_trajectory_property(written_sequence):
    gt = written_sequence[4]
    import arcoord.common.trajectory as trajectory_module
    traj = gt.trajectory
    assert isinstance(traj, trajectory_module.Trajectory)
    np.testing.assert_array_equal(traj.stamps_ns, gt.stamps_ns)
    np.testing.assert_allclose(traj.quats_wxyz, gt.quats_wxyz, atol=1e-12)


def test_camera_trajectory_is_the_body_ground_truth_moved_by_T_BS(tmp_path):
    from arcoord.common.datasets import load_trajectory
    from arcoord.common.geometry import so3_exp
    from arcoord.common.trajectory import write_tum

    stamps = 1_000_000_000 + np.arange(0, 2_000_000_001, 5_000_000, dtype=np.int64)  # 200 Hz for 2 s
    t = (stamps - stamps[0]) / 1e9
    R = so3_exp(np.c_[0.1 * t, 0.2 * t, 0.3 * t])
    from arcoord.common.geometry import quat_wxyz_from_rotation

    gt = GroundTruth(stamps, np.c_[t, 0.5 * t**2, np.zeros_like(t)], quat_wxyz_from_rotation(R),
                     np.zeros((len(t), 3)), np.zeros((len(t), 3)), np.zeros((len(t), 3)))
    camera = make_camera()
    imu_cal = ImuCalibration(timeshift_cam_imu_s=0.002)
    frames = stamps[10] + np.arange(0, 1_500_000_000, 33_333_333, dtype=np.int64)
    with EurocWriter(tmp_path / "seq", camera, imu_cal) as w:
        for s in frames:
            w.write_frame(int(s), np.zeros((camera.height, camera.width), np.uint8))
        w.write_imu(ImuSamples(stamps, np.zeros((len(t), 3)), np.zeros((len(t), 3))))
        w.write_groundtruth(gt)
    cam = read_euroc(tmp_path / "seq").camera_trajectory()
    assert np.array_equal(cam.stamps_ns, frames)
    # Frame k shows the body at IMU time stamp + 2 ms: check one against the analytic motion.
    k = 7
    tk = (frames[k] + 2_000_000 - stamps[0]) / 1e9
    T_world_body = np.eye(4)
    T_world_body[:3, :3] = so3_exp(np.array([0.1, 0.2, 0.3]) * tk)
    T_world_body[:3, 3] = [tk, 0.5 * tk**2, 0.0]
    np.testing.assert_allclose(cam.poses()[k], T_world_body @ camera.T_body_cam, atol=2e-5)
    # load_trajectory: the same through the sensor switch; a TUM file as it is.
    assert load_trajectory(tmp_path / "seq", sensor="cam0") == cam
    assert len(load_trajectory(tmp_path / "seq")) == len(stamps)
    write_tum(tmp_path / "cam.txt", cam)
    tum = load_trajectory(tmp_path / "cam.txt")
    assert np.array_equal(tum.stamps_ns, cam.stamps_ns)
    np.testing.assert_allclose(tum.positions_m, cam.positions_m, atol=1e-9)
    with pytest.raises(Exception, match="EuRoC sequence folder"):
        load_trajectory(tmp_path / "cam.txt", sensor="cam0")


@pytest.mark.parametrize(
    "camera, imu",
    [
        ({"fu": float("nan")}, {}),
        ({"width": float("nan")}, {}),
        ({"cv": float("inf")}, {}),
        ({"rate_hz": float("nan")}, {}),
        ({"distortion_coefficients": (0.0, float("nan"), 0.0, 0.0)}, {}),
        ({}, {"timeshift_cam_imu_s": float("nan")}),
        ({}, {"timeshift_cam_imu_s": 1e300}),  # finite, but no device's: int(round(1e300 * 1e9)) ns overflows
    ],
    ids=["nan-fu", "nan-width", "inf-cv", "nan-rate", "nan-distortion", "nan-timeshift", "huge-timeshift"],
)
def test_calibration_numbers_must_be_finite(camera, imu):
    with pytest.raises(DatasetError, match="finite"):
        CameraCalibration(**{"width": 640, "height": 480, "fu": 400.0, "fv": 400.0, "cu": 320.0, "cv": 240.0,
                             **camera})  # fmt: skip
        ImuCalibration(**imu)

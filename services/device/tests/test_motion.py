"""Spline body motion: fit to real mocap, analytic derivatives, frame/time changes, levelled camera, built-in paths."""

from __future__ import annotations

import numpy as np
import pytest

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import (
    make_transform,
    quat_wxyz_from_rotation,
    rotation_angle_rad,
    rotation_from_quat_wxyz,
    so3_exp,
    so3_log,
)
from arcoord.common.trajectory import read_tum
from arcoord.device.synth.motion import BodyMotion, level_camera_rotation, peak_dynamics
from arcoord.device.synth.trajectories import (
    HOUSE_CORNERS_M,
    PHONE_R_BODY_CAM,
    ROBOT_TARGET_M,
    TRAJECTORIES,
    load_motion,
)

SHARED_TRAJECTORIES = [
    "dataset-room1_512_16.txt", "dataset-room2_512_16.txt", "dataset-room3_512_16.txt",
    "table_01.txt", "table_02.txt", "table_03.txt", "table_04.txt",
    "MH_01_easy.txt", "V1_01_easy.txt", "V2_01_easy.txt",
]
# Peaks of the default fit (knots 0.15 s) on the real files: the highest measured are 10.2 m/s^2
# (table_02: the device jerked upwards) and 3.9 rad/s (TUM-VI rooms).
REAL_PEAK_ACCEL_M_S2 = 12.0
REAL_PEAK_RATE_RAD_S = 5.0


def _relative_rotation_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    return np.degrees(rotation_angle_rad(np.swapaxes(R_a, -1, -2) @ R_b))


def _interior_times(motion: BodyMotion, n: int = 400, margin_s: float = 0.5) -> np.ndarray:
    return np.linspace(motion.t_start_s + margin_s, motion.t_end_s - margin_s, n)


# ------------------------------------------------------------------------------- fits to real data
@pytest.mark.parametrize("name,seconds", [("table_01.txt", 60.0), ("dataset-room1_512_16.txt", 30.0)])
def test_fit_follows_real_samples(trajectory_path, name, seconds):
    path = trajectory_path(name)
    motion = BodyMotion.from_tum(path, seconds=seconds)
    real = read_tum(path)
    t, p, q = (real.stamps_ns - real.stamps_ns[0]) / 1e9, real.positions_m, real.quats_wxyz
    keep = t <= seconds
    positions, quats = motion.sample(t[keep])
    rms_mm = 1e3 * np.sqrt(np.mean(np.sum((positions - p[keep]) ** 2, axis=1)))
    errors_deg = _relative_rotation_deg(rotation_from_quat_wxyz(quats), rotation_from_quat_wxyz(q[keep]))
    rms_deg = np.sqrt(np.mean(errors_deg**2))
    assert motion.t_start_s == 0.0 and motion.t_end_s == seconds
    assert rms_mm < 2.0, f"position RMS residual {rms_mm:.2f} mm"
    assert rms_deg < 0.5, f"rotation RMS residual {rms_deg:.3f} deg"


@pytest.mark.parametrize("name", SHARED_TRAJECTORIES)
def test_real_trajectories_fit_smoothly_and_level(trajectory_path, name):
    motion = BodyMotion.from_tum(trajectory_path(name))
    peaks = peak_dynamics(motion)
    assert peaks["accel_max_m_s2"] < REAL_PEAK_ACCEL_M_S2, peaks
    assert peaks["gyro_max_rad_s"] < REAL_PEAK_RATE_RAD_S, peaks

    R_body_cam = level_camera_rotation(motion)
    assert np.allclose(R_body_cam.T @ R_body_cam, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_body_cam) == pytest.approx(1.0)
    R, _ = motion.pose(np.linspace(motion.t_start_s, motion.t_end_s, 2000))
    R_world_cam = R @ R_body_cam
    pitch_deg = np.degrees(np.arcsin(R_world_cam[:, 2, 2]))  # camera z above the horizontal
    roll_deg = np.degrees(np.arcsin(R_world_cam[:, 2, 0]))  # camera x above the horizontal
    assert abs(pitch_deg.mean()) < 10.0 and abs(roll_deg.mean()) < 10.0
    assert np.median(np.abs(pitch_deg)) < 20.0


def test_from_tum_window_starts_at_zero(trajectory_path):
    motion = BodyMotion.from_tum(trajectory_path("table_01.txt"), start_s=5.0, seconds=3.0)
    assert motion.t_start_s == 0.0 and motion.t_end_s == 3.0
    room = BodyMotion.from_tum(trajectory_path("dataset-room1_512_16.txt"), start_s=2.0, seconds=4.0)
    assert room.t_start_s == 0.0 and room.t_end_s == 4.0  # 120 Hz stamps off the window's ends
    full = BodyMotion.from_tum(trajectory_path("table_01.txt"), seconds=10.0)
    # The same physical pose 1.5 s into the window and 6.5 s into the file.
    assert np.linalg.norm(motion.positions_m([1.5]) - full.positions_m([6.5])) < 2e-3


def test_from_tum_parses_and_rejects(tmp_path):
    good = tmp_path / "good.txt"
    good.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(f"{100.0 + 0.1 * i:.3f} {0.1 * i} 0 1 0 0 0 1\n" for i in range(30))
        + "\n"
    )
    motion = BodyMotion.from_tum(good, start_s=1.0, knot_spacing_s=0.5)
    assert motion.t_start_s == 0.0 and motion.t_end_s == pytest.approx(1.9)
    assert motion.positions_m([0.0])[0] == pytest.approx([1.0, 0.0, 1.0], abs=1e-6)
    assert motion.velocity_m_s([1.0])[0] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)

    bad = tmp_path / "bad.txt"
    bad.write_text("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match="bad.txt:2"):
        BodyMotion.from_tum(bad)
    with pytest.raises(TrajectoryError, match="not found"):
        BodyMotion.from_tum(tmp_path / "missing.txt")
    with pytest.raises(TrajectoryError, match="no poses in the window"):
        BodyMotion.from_tum(good, start_s=50.0)


# ---------------------------------------------------------------------- analytic derivatives
def _assert_analytic_derivatives_match_finite_differences(motion: BodyMotion) -> None:
    t = _interior_times(motion)
    h = 1e-4
    vel_fd = (motion.positions_m(t + h) - motion.positions_m(t - h)) / (2 * h)
    acc_fd = (motion.velocity_m_s(t + h) - motion.velocity_m_s(t - h)) / (2 * h)
    assert np.abs(motion.velocity_m_s(t) - vel_fd).max() < 1e-6
    assert np.abs(motion.acceleration_m_s2(t) - acc_fd).max() < 1e-4

    R_minus, _ = motion.pose(t - h)
    R_plus, _ = motion.pose(t + h)
    omega_fd = so3_log(np.swapaxes(R_minus, 1, 2) @ R_plus) / (2 * h)  # body frame: R^T dR
    omega = motion.angular_velocity_body_rad_s(t)
    assert np.abs(omega - omega_fd).max() < 1e-5 * max(1.0, np.abs(omega).max())
    alpha_fd = (motion.angular_velocity_body_rad_s(t + h) - motion.angular_velocity_body_rad_s(t - h)) / (2 * h)
    assert np.abs(motion.angular_acceleration_body_rad_s2(t) - alpha_fd).max() < 1e-3
    R, _ = motion.pose(t)
    assert np.allclose(motion.angular_velocity_world_rad_s(t), np.einsum("nij,nj->ni", R, omega))


def test_analytic_derivatives_on_real_motion(trajectory_path):
    motion = BodyMotion.from_tum(trajectory_path("dataset-room1_512_16.txt"), start_s=20.0, seconds=15.0)
    _assert_analytic_derivatives_match_finite_differences(motion)


def test_analytic_derivatives_on_the_shaky_walk():
    motion, _ = TRAJECTORIES["walk"](seconds=10.0)
    _assert_analytic_derivatives_match_finite_differences(motion)


def test_constant_body_rate_is_recovered(make_constant_rate_motion):
    omega_body = np.array([0.3, -0.5, 0.8])
    motion = make_constant_rate_motion(omega_body_rad_s=omega_body)
    t = _interior_times(motion)
    assert np.abs(motion.angular_velocity_body_rad_s(t) - omega_body).max() < 1e-4
    assert np.abs(motion.angular_acceleration_body_rad_s2(t)).max() < 1e-3
    assert np.abs(motion.acceleration_m_s2(t) - [0.2, -0.1, 0.05]).max() < 1e-6


def test_gaps_in_the_samples_are_bridged_smoothly():
    t = np.arange(0.0, 10.0, 0.01)
    keep = (t < 4.0) | (t > 5.5)
    positions = np.stack([np.sin(t), np.cos(0.5 * t), 0.1 * t], axis=1)
    quats = np.stack([np.cos(0.2 * t), np.sin(0.2 * t), 0 * t, 0 * t], axis=1)
    motion = BodyMotion.from_samples(t[keep], positions[keep], quats[keep])
    assert np.abs(motion.positions_m(t) - positions).max() < 0.02
    assert np.abs(np.linalg.norm(motion.acceleration_m_s2(t), axis=1)).max() < 1.5
    assert np.abs(motion.angular_velocity_body_rad_s(t) - [0.4, 0, 0]).max() < 0.05


def test_sign_flipped_quaternions_do_not_matter():
    t = np.linspace(0.0, 4.0, 401)
    R = so3_exp(np.outer(t, [0.0, 0.0, 1.2]))
    q = quat_wxyz_from_rotation(R)
    q[::7] *= -1
    motion = BodyMotion.from_samples(t, np.zeros((len(t), 3)), q)
    assert np.abs(motion.angular_velocity_body_rad_s(_interior_times(motion)) - [0, 0, 1.2]).max() < 1e-4


# --------------------------------------------------------------------- time and frame changes
def test_shifted_restricted_transformed(make_constant_rate_motion):
    motion = make_constant_rate_motion()
    t = np.linspace(0.0, motion.t_end_s, 50)

    later = motion.shifted(2.5)
    assert later.t_start_s == 2.5 and later.t_end_s == pytest.approx(motion.t_end_s + 2.5)
    for a, b in zip(later.pose(t + 2.5), motion.pose(t)):
        assert np.allclose(a, b)
    assert np.allclose(later.rebased().positions_m(t), motion.positions_m(t))

    window = motion.restricted(1.0, 3.0)
    assert np.allclose(window.positions_m([1.0, 3.0]), motion.positions_m([1.0, 3.0]))
    with pytest.raises(TrajectoryError):
        window.positions_m([0.5])

    R_nw, p_nw = so3_exp(np.array([0.1, 0.7, -0.4])), np.array([3.0, -1.0, 0.5])
    moved = motion.transformed(make_transform(R_nw, p_nw))
    R, p = motion.pose(t)
    R2, p2 = moved.pose(t)
    assert np.allclose(R2, R_nw @ R, atol=1e-12)
    assert np.allclose(p2, p @ R_nw.T + p_nw)
    assert np.allclose(moved.velocity_m_s(t), motion.velocity_m_s(t) @ R_nw.T)
    assert np.allclose(moved.acceleration_m_s2(t), motion.acceleration_m_s2(t) @ R_nw.T)
    assert np.allclose(moved.angular_velocity_body_rad_s(t), motion.angular_velocity_body_rad_s(t))
    with pytest.raises(TrajectoryError, match="rigid"):
        motion.transformed(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_evaluation_outside_the_domain_raises(make_constant_rate_motion):
    motion = make_constant_rate_motion(seconds=2.0)
    motion.pose([0.0, 2.0])
    with pytest.raises(TrajectoryError, match="outside the motion"):
        motion.velocity_m_s([2.01])
    with pytest.raises(TrajectoryError, match="strictly increasing"):
        BodyMotion.from_samples([0.0, 0.0, 1.0], np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)))


# ------------------------------------------------------------------------------- level camera
def test_level_camera_looks_level_for_a_tilted_body(make_static_motion):
    # Body x points down and body z points horizontally: the camera must look along +-z, y along +x.
    R_world_body = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]).T
    assert np.linalg.det(R_world_body) == pytest.approx(1.0)
    motion = make_static_motion(R_world_body @ so3_exp(np.array([0.05, 0.0, 0.0])))
    R_body_cam = level_camera_rotation(motion)
    R_world_cam = motion.pose([0.0])[0][0] @ R_body_cam
    assert R_world_cam[:, 1] == pytest.approx([0.0, 0.0, -1.0], abs=1e-9)  # camera y = down
    assert abs(R_world_cam[2, 2]) < 1e-9 and abs(R_world_cam[2, 0]) < 1e-9  # z and x horizontal


# ------------------------------------------------------------------------- built-in paths
@pytest.fixture(scope="module")
def built_in():
    return {name: factory() for name, factory in TRAJECTORIES.items()}


def test_built_in_paths_are_phone_like_and_realistic(built_in):
    for name, (motion, R_body_cam) in built_in.items():
        assert np.array_equal(R_body_cam, PHONE_R_BODY_CAM)
        peaks = peak_dynamics(motion)
        assert peaks["accel_max_m_s2"] < 5.0, (name, peaks)
        assert peaks["gyro_max_rad_s"] < 2.5, (name, peaks)
        first_s = np.linspace(0.0, 1.0, 101)
        first_travel = np.ptp(motion.positions_m(first_s), axis=0).max()
        within_2s = np.ptp(motion.positions_m(np.linspace(0.0, 2.0, 201)), axis=0).max()
        assert 0.005 < first_travel < 0.15, (name, first_travel)  # small motion, not a perfect rest
        assert within_2s > 0.04, (name, within_2s)  # some parallax within 2 s


def test_arc_dimensions(built_in):
    motion, R_body_cam = built_in["arc"]
    assert motion.duration_s == pytest.approx(30.0)
    t = np.linspace(3.0, motion.t_end_s, 3000)
    p = motion.positions_m(t)
    assert np.ptp(p[:, 0]) == pytest.approx(1.2, abs=0.02)
    assert p[:, 2].max() - p[:, 2].min() == pytest.approx(0.3, abs=0.01)
    assert np.abs(p[:, 1]).max() < 1e-6
    R, _ = motion.pose(t)
    forward = (R @ R_body_cam)[:, :, 2]
    assert forward[:, 1].min() > np.cos(np.radians(20.0))  # looking at the wall ahead (+y)


def test_house_dimensions_and_corners(built_in):
    motion, R_body_cam = built_in["house"]
    t = np.linspace(0.0, motion.t_end_s, 8001)
    p = motion.positions_m(t)
    assert np.ptp(p[t > 4.0, 0]) == pytest.approx(1.0, abs=0.01)
    assert p[:, 2].min() == pytest.approx(0.8, abs=0.01) and p[:, 2].max() == pytest.approx(2.3, abs=0.01)
    speed = np.linalg.norm(motion.velocity_m_s(t), axis=1)
    for x, z in HOUSE_CORNERS_M.values():  # every corner visited, slowly: a turn, not a jump
        near = np.linalg.norm(p[:, [0, 2]] - [x, z], axis=1) < 0.01
        assert near.any() and speed[near].min() < 0.05
    R, _ = motion.pose(t)
    look = (R @ R_body_cam)[:, :, 2]
    to_target = ROBOT_TARGET_M - p
    assert np.allclose(look, to_target / np.linalg.norm(to_target, axis=1, keepdims=True), atol=5e-3)


def test_walk_loop_speed_pause_and_seed(built_in):
    motion, _ = built_in["walk"]
    t = np.linspace(0.0, motion.t_end_s, 8001)
    p = motion.positions_m(t)
    assert 3.0 < np.ptp(p[:, 0]) < 3.4 and 3.0 < np.ptp(p[:, 1]) < 3.4
    assert 1.3 < p[:, 2].mean() < 1.5
    speed = np.linalg.norm(motion.velocity_m_s(t), axis=1)
    walking = (t > 3.0) & ((t < 19.0) | (t > 26.0))
    assert 0.6 < speed[walking].mean() < 1.0
    assert (speed < 0.05).sum() * (t[1] - t[0]) > 1.0  # a pause of more than a second
    R, _ = motion.pose(t)
    yaw = np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    assert np.ptp(yaw) > 2 * np.pi  # it walks (and looks) all the way round
    other, _ = TRAJECTORIES["walk"](seed=1)
    assert not np.allclose(other.positions_m(t), p, atol=1e-4)
    again, _ = TRAJECTORIES["walk"](seed=0)
    assert np.array_equal(again.positions_m(t), p)


def test_load_motion_by_name():
    motion, R_body_cam = load_motion("arc", seconds=10.0, start_s=2.0)
    assert motion.t_start_s == 0.0 and motion.duration_s == pytest.approx(10.0)
    reference, _ = TRAJECTORIES["arc"](seconds=12.0)
    assert np.allclose(motion.positions_m([0.0, 5.0]), reference.positions_m([2.0, 7.0]))
    assert np.array_equal(R_body_cam, PHONE_R_BODY_CAM)
    with pytest.raises(TrajectoryError, match="neither a built-in"):
        load_motion("no-such-path")


def test_load_motion_from_a_tum_file(trajectory_path):
    motion, R_body_cam = load_motion(trajectory_path("table_01.txt"), seconds=5.0)
    assert motion.duration_s == 5.0
    assert np.allclose(R_body_cam, level_camera_rotation(motion))

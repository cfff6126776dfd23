"""Trajectory container, TUM reading and writing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import make_transform, so3_exp
from arcoord.common.trajectory import (
    Trajectory,
    format_stamp_s,
    parse_stamp_ns,
    read_tum,
    write_tum,
)


def _three_poses() -> Trajectory:
    return Trajectory(
        np.array([10, 20, 35]),
        np.array([[0.0, 0, 0], [1, 0, 0], [1, 2, 0]]),
        np.array([[2.0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 3]]),  # unnormalised on purpose
    )


# ----------------------------------------------------------------------------------------------
# Container


def test_construction_copies_normalises_and_freezes():
    quats = np.array([[2.0, 0, 0, 0], [0, 0, 0, 3]])
    traj = Trajectory(np.array([1, 2]), np.zeros((2, 3)), quats)
    np.testing.assert_allclose(traj.quats_wxyz, [[1, 0, 0, 0], [0, 0, 0, 1]])
    assert quats[0, 0] == 2.0  # input untouched
    assert traj.stamps_ns.dtype == np.int64
    with pytest.raises(ValueError):
        traj.positions_m[0, 0] = 1.0
    with pytest.raises(AttributeError):
        traj.stamps_ns = np.array([3, 4])


@pytest.mark.parametrize(
    "stamps, positions, quats, message",
    [
        ([1, 1], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), "increase strictly"),
        ([2, 1], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), "increase strictly"),
        ([1, 2], np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), "positions_m"),
        ([1, 2], np.zeros((2, 3)), np.tile([1.0, 0, 0], (2, 1)), "quats_wxyz"),
        ([1, 2], [[0, 0, np.nan], [0, 0, 0]], np.tile([1.0, 0, 0, 0], (2, 1)), "non-finite"),
        ([1, 2], np.zeros((2, 3)), [[1.0, 0, 0, 0], [0, 0, 0, 0]], "zero quaternion"),
        ([1.0, 2.0], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), "integer"),
    ],
)
def test_invalid_input_raises(stamps, positions, quats, message):
    with pytest.raises(TrajectoryError, match=message):
        Trajectory(np.asarray(stamps), np.asarray(positions), np.asarray(quats))


def test_poses_round_trip_and_properties():
    traj = _three_poses()
    T = traj.poses()
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T[2, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)  # 180 deg about z
    np.testing.assert_array_equal(T[:, :3, 3], traj.positions_m)
    back = Trajectory.from_poses(traj.stamps_ns, T)
    np.testing.assert_allclose(back.poses(), T, atol=1e-15)
    assert len(traj) == 3
    assert traj.duration_s == pytest.approx(25e-9)
    np.testing.assert_allclose(traj.stamps_s, [10e-9, 20e-9, 35e-9])


def test_select_by_mask_and_indices():
    traj = _three_poses()
    np.testing.assert_array_equal(traj.select(np.array([True, False, True])).stamps_ns, [10, 35])
    np.testing.assert_array_equal(traj.select([0, 1]).stamps_ns, [10, 20])
    with pytest.raises(TrajectoryError):
        traj.select([1, 0])  # would break the stamp order
    with pytest.raises(TrajectoryError):
        traj.select(np.array([True, False]))


def test_transformed_left_multiplies_after_scaling():
    traj = _three_poses()
    T = make_transform(so3_exp(np.array([0.1, 0.2, -0.3])), np.array([1.0, 2.0, 3.0]))
    out = traj.transformed(T, scale=2.0)
    expected = T @ make_transform(traj.rotations, 2.0 * traj.positions_m)
    np.testing.assert_allclose(out.poses(), expected, atol=1e-12)
    np.testing.assert_array_equal(out.stamps_ns, traj.stamps_ns)


def test_equality_compares_arrays():
    assert _three_poses() == _three_poses()
    assert _three_poses() != _three_poses().select([0, 1])


# ----------------------------------------------------------------------------------------------
# Stamps


@pytest.mark.parametrize(
    "text, ns",
    [
        ("1403715273.26214", 1403715273262140000),
        ("1403715273.262140036", 1403715273262140036),
        ("1.403715273262140036e+09", 1403715273262140036),  # evo writes "%.18e"
        ("1520530308", 1520530308000000000),
        ("-0.5", -500000000),
        (".25", 250000000),
        ("1.0000000015", 1000000002),  # beyond ns: half to even
    ],
)
def test_parse_stamp_is_exact(text, ns):
    assert parse_stamp_ns(text) == ns


def test_format_stamp_inverts_parse():
    for ns in (1403715273262140036, 0, 5, -500000001):
        assert parse_stamp_ns(format_stamp_s(ns)) == ns
    assert format_stamp_s(1403715273262140000) == "1403715273.262140000"


# ----------------------------------------------------------------------------------------------
# TUM files


def test_tum_round_trip_exact_to_the_ns(tmp_path: Path, make_smooth_trajectory):
    traj = make_smooth_trajectory(n=300)
    traj = Trajectory(traj.stamps_ns + np.arange(len(traj)) * 7, traj.positions_m, traj.quats_wxyz)  # odd ns
    path = tmp_path / "traj.txt"
    write_tum(path, traj)
    assert path.read_text().startswith("# timestamp(s) tx ty tz qx qy qz qw\n")
    back = read_tum(path)
    np.testing.assert_array_equal(back.stamps_ns, traj.stamps_ns)
    np.testing.assert_allclose(back.positions_m, traj.positions_m, atol=1e-9)
    np.testing.assert_allclose(back.quats_wxyz, traj.quats_wxyz, atol=1e-9)


def test_read_tum_skips_comments_and_blank_lines(tmp_path: Path):
    path = tmp_path / "t.txt"
    path.write_text(
        "# header\n\n1403715273.26214 1 2 3 0 0 0 1\n   \n"
        "1403715273.31214 4 5 6 0 0 1 0  # trailing comment\n"
    )
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.stamps_ns, [1403715273262140000, 1403715273312140000])
    np.testing.assert_array_equal(traj.positions_m, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(traj.quats_wxyz, [[1, 0, 0, 0], [0, 0, 0, 1]])  # xyzw -> wxyz


@pytest.mark.parametrize(
    "bad_line, message",
    [
        ("2.0 1 2 3 0 0 0", "expected 8 fields"),
        ("2.0 1 2 x 0 0 0 1", "not a number"),
        ("2.0s 1 2 3 0 0 0 1", "not a number"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path: Path, bad_line, message):
    path = tmp_path / "bad.txt"
    path.write_text(f"# header\n1.0 1 2 3 0 0 0 1\n{bad_line}\n3.0 1 2 3 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match=message) as info:
        read_tum(path)
    assert f"{path}:3:" in str(info.value)
    assert "\n" not in str(info.value)


def test_read_tum_rejects_unsorted_and_empty(tmp_path: Path):
    path = tmp_path / "unsorted.txt"
    path.write_text("2.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryError, match="unsorted.txt.*increase strictly"):
        read_tum(path)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(TrajectoryError, match="no poses"):
        read_tum(empty)
    with pytest.raises(TrajectoryError, match="not found"):
        read_tum(tmp_path / "missing.txt")


def test_reads_every_shared_trajectory(shared_trajectory_files: list[Path]):
    for path in shared_trajectory_files:
        traj = read_tum(path)
        raw = np.loadtxt(path, comments="#")
        assert len(traj) == raw.shape[0] > 1000, path.name
        np.testing.assert_allclose(traj.stamps_s, raw[:, 0], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(traj.positions_m, raw[:, 1:4])
        np.testing.assert_allclose(np.linalg.norm(traj.quats_wxyz, axis=1), 1.0, atol=1e-12)
        quats = raw[:, [7, 4, 5, 6]]
        np.testing.assert_allclose(traj.quats_wxyz, quats / np.linalg.norm(quats, axis=1)[:, None], atol=1e-12)
        assert 60.0 < traj.duration_s < 300.0, path.name
        assert np.all(np.diff(traj.stamps_ns) > 0)


def test_shared_stamp_parsed_without_float(shared_trajectory_files: list[Path]):
    v1 = next((p for p in shared_trajectory_files if p.name == "V1_01_easy.txt"), None)
    if v1 is None:
        pytest.skip("V1_01_easy.txt not among the shared trajectories")
    assert read_tum(v1).stamps_ns[0] == 1403715273262140000


def test_evo_reads_our_tum_files_unchanged(tmp_path: Path, make_smooth_trajectory):
    from evo.tools import file_interface

    traj = make_smooth_trajectory(n=200)
    write_tum(tmp_path / "t.txt", traj)
    theirs = file_interface.read_tum_trajectory_file(str(tmp_path / "t.txt"))
    np.testing.assert_allclose(theirs.timestamps, traj.stamps_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(theirs.positions_xyz, traj.positions_m, atol=1e-9)
    np.testing.assert_allclose(theirs.orientations_quat_wxyz, traj.quats_wxyz, atol=1e-9)


def test_interpolate_and_sensor_poses():
    from arcoord.common.geometry import make_transform, so3_exp

    stamps = np.array([0, 1_000_000_000, 2_000_000_000], dtype=np.int64)
    R = so3_exp(np.array([[0, 0, 0], [0, 0, 0.2], [0, 0, 0.4]]))
    traj = Trajectory.from_poses(stamps, make_transform(R, np.array([[0, 0, 0], [1, 0, 0], [2, 2, 0]])))
    mid = traj.interpolate(np.array([500_000_000, 1_500_000_000]))
    np.testing.assert_allclose(mid.positions_m, [[0.5, 0, 0], [1.5, 1, 0]])
    np.testing.assert_allclose(mid.rotations[0], so3_exp(np.array([0, 0, 0.1])), atol=1e-12)
    with pytest.raises(TrajectoryError, match="outside"):
        traj.interpolate(np.array([3_000_000_000]))
    T_body_cam = make_transform(so3_exp(np.array([0.1, 0, 0])), np.array([0.0, 0.5, 0.0]))
    cam = traj.of_sensor(T_body_cam)
    np.testing.assert_allclose(cam.poses()[2], traj.poses()[2] @ T_body_cam, atol=1e-12)

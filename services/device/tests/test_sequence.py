"""Whole synthetic sequences and scenes written as EuRoC folders, read back with the project's reader."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from arcoord.cli.__main__ import main as arcoord_main
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.geometry import make_transform, rotation_from_quat_wxyz
from arcoord.device.synth.camera import PinholeCamera
from arcoord.device.synth.imu import DEFAULT_BASE_STAMP_NS, ImuNoise
from arcoord.device.synth.photometric import LightingChange, Photometry
from arcoord.device.synth.sequence import (
    CAMERA_LEVER_ARM_M,
    DeviceSpec,
    SynthConfig,
    config_from_dict,
    read_scene,
    synthesize,
)
from arcoord.device.synth.trajectories import load_motion
from arcoord.device.synth.visibility import read_surfaces

SMALL_CAMERA = PinholeCamera.from_fov(160, 120, 70.0)


def test_single_device_sequence_round_trips_through_euroc(tmp_path):
    spec = DeviceSpec(trajectory="walk", seconds=3.0, seed=2, timeshift_cam_imu_s=0.003)
    config = SynthConfig(devices=(spec,), fps=10.0, camera=SMALL_CAMERA)
    calls = []
    results = synthesize(config, tmp_path / "seq", progress=lambda d, n: calls.append((d, n)))
    seq = read_euroc(tmp_path / "seq")
    n = results[0].frames
    assert n == len(seq) == 30 and calls[-1] == (30, 30)
    assert seq.camera.width == 160 and seq.camera.rate_hz == 10.0
    assert seq.imu_calibration.timeshift_cam_imu_s == pytest.approx(0.003)
    # Frames every 100 ms, stamped at mid-exposure less the camera-IMU shift.
    assert np.all(np.diff(seq.frame_stamps_ns) == 100_000_000)
    assert seq.frame_stamps_ns[0] == DEFAULT_BASE_STAMP_NS + 50_000_000 - 3_000_000
    # T_BS is the levelled camera rotation with the phone lever arm.
    _, R_body_cam = load_motion("walk", seconds=3.0, seed=2)
    np.testing.assert_allclose(seq.camera.T_body_cam, make_transform(R_body_cam, np.array(CAMERA_LEVER_ARM_M)))
    imu, gt = seq.imu, seq.groundtruth
    assert len(imu) == len(gt) == 601 and np.all(np.diff(imu.stamps_ns) == 5_000_000)
    assert np.abs(gt.gyro_bias_rad_s).max() > 0, "true biases are written to the ground truth"
    assert seq.image(10).std() > 10
    meta = yaml.safe_load((tmp_path / "seq" / "arcoord.yaml").read_text())
    assert meta["frames"] == n and meta["device"]["trajectory"] == "walk"
    surfaces = read_surfaces(tmp_path / "seq")
    np.testing.assert_array_equal(surfaces.stamps_ns, seq.frame_stamps_ns)
    assert np.diff(surfaces.indptr).min() >= 5, "every frame of a walk sees some patches"


def test_multi_device_scene_shares_a_world_and_states_each_start(tmp_path):
    devices = (
        DeviceSpec(name="a", trajectory="walk", seconds=3.0, seed=1),
        DeviceSpec(name="b", trajectory="walk", seconds=3.0, seed=5, delay_s=0.5, offset_m=(2.0, 0.0, 0.0), yaw_deg=90),
    )
    config = SynthConfig(
        devices=devices, fps=4.0, camera=SMALL_CAMERA, photometry=Photometry.ideal(), imu_noise=ImuNoise.none()
    )
    synthesize(config, tmp_path / "scene")
    scene = read_scene(tmp_path / "scene")
    assert [d["name"] for d in scene["devices"]] == ["a", "b"]
    a, b = read_euroc(tmp_path / "scene" / "a"), read_euroc(tmp_path / "scene" / "b")
    assert b.frame_stamps_ns[0] - a.frame_stamps_ns[0] == 500_000_000, "the second device starts 0.5 s later"
    for dev, seq in zip(scene["devices"], (a, b)):
        gt = seq.groundtruth
        i = int(np.searchsorted(gt.stamps_ns, seq.frame_stamps_ns[0]))
        assert gt.stamps_ns[i] == seq.frame_stamps_ns[0]
        T = make_transform(rotation_from_quat_wxyz(gt.quats_wxyz[i]), gt.positions_m[i])
        np.testing.assert_allclose(dev["T_world_start"], T, atol=1e-9)
    # The second path is placed 2 m along x and turned 90 degrees: its start says so.
    motion, _ = load_motion("walk", seconds=3.0, seed=5)
    R0, p0 = motion.pose(np.array([0.05]))
    R_z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(scene["devices"][1]["T_world_start"][:3, 3], R_z @ p0[0] + [2.0, 0.0, 0.0], atol=1e-9)


def test_cli_synth_writes_a_sequence_and_rejects_an_unknown_trajectory(tmp_path, capsys):
    out = tmp_path / "cli"
    code = arcoord_main(
        [
            "dataset",
            "synth",
            "--trajectory",
            "arc",
            "--seconds",
            "3",
            "--fps",
            "2",
            "--width",
            "96",
            "--height",
            "72",
            "--blur",
            "off",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    assert len(read_euroc(out)) == 6
    assert "frames/s" in capsys.readouterr().out
    code = arcoord_main(["dataset", "synth", "--trajectory", "nowhere.txt", "--out", str(tmp_path / "x")])
    assert code == 1
    assert "nowhere.txt" in capsys.readouterr().err


def test_tum_driven_sequence_keeps_real_motion(tmp_path, trajectory_path):
    path = trajectory_path("table_01.txt")
    spec = DeviceSpec(trajectory=str(path), seconds=1.0, start_s=10.0)
    synthesize(SynthConfig(devices=(spec,), fps=10.0, camera=SMALL_CAMERA), tmp_path / "t")
    seq = read_euroc(tmp_path / "t")
    gt = seq.groundtruth
    # The ground truth is the file's own motion (same world frame), not a shrunk copy.
    from arcoord.common.trajectory import read_tum

    real = read_tum(path)
    t_real = (real.stamps_ns - real.stamps_ns[0]) / 1e9
    k = int(np.searchsorted(t_real, 10.5))
    j = int(np.searchsorted((gt.stamps_ns - gt.stamps_ns[0]) / 1e9, t_real[k] - 10.0))
    assert np.linalg.norm(gt.positions_m[j] - real.positions_m[k]) < 0.01


def test_cli_synth_plain_scene_renders_the_low_texture_room(tmp_path):
    """``--scene plain``: the same motion in the low-texture room gives frames with far weaker gradients."""
    energy = {}
    for scene in ("textured", "plain"):
        out = tmp_path / scene
        argv = ["dataset", "synth", "--trajectory", "walk", "--seconds", "3", "--fps", "2", "--width", "160",
                "--height", "120", "--blur", "off", "--noise", "off", "--scene", scene, "--out", str(out)]  # fmt: skip
        assert arcoord_main(argv) == 0
        seq = read_euroc(out)
        images = [seq.image(i).astype(float) for i in range(len(seq))]
        energy[scene] = np.mean([np.abs(np.diff(im, axis=1)).mean() for im in images])
    assert energy["plain"] < 0.5 * energy["textured"]


def test_config_round_trips_through_what_arcoord_yaml_records():
    config = SynthConfig(
        devices=(
            DeviceSpec(name="a", trajectory="arc", offset_m=(12.0, 1.0, 0.0), yaw_deg=30.0, room=1),
            DeviceSpec(name="b", seconds=12.0, delay_s=1.5, timeshift_cam_imu_s=0.004),
        ),
        fps=20.0,
        camera=PinholeCamera.from_fov(320, 240, 80.0, distortion=(-0.1, 0.01, 1e-4, 0.0)),
        photometry=Photometry(lighting=(LightingChange(start_s=1.0, duration_s=2.0, gain=0.5, flicker_hz=3.0),)),
        imu_noise=ImuNoise.none(),
        scene_seed=7,
        scene_style="plain",
        shared_textures=True,
    )
    doc = yaml.safe_load(yaml.safe_dump(config.to_dict()))
    assert config_from_dict(doc) == config
    # A record from before rooms existed reads with the defaults it was rendered with.
    del doc["shared_textures"], doc["devices"][0]["room"]
    older = config_from_dict(doc)
    assert older.shared_textures is False and older.devices[0].room == 0

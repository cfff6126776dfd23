"""Writes synthetic EuRoC sequences: one or several devices moving through one rendered world.

A single-device scene is one EuRoC folder (``OUT/mav0/...``). A multi-device scene writes one
EuRoC folder per device (``OUT/<device>/mav0/...``) and ``OUT/scene.yaml`` with, for each
device, the ground-truth pose of its first frame in the shared world frame
(``T_world_start``: the body pose at its first image stamp), which is what the global map's
alignment is scored against. Every folder also holds ``arcoord.yaml``: how it was made.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from arcoord.common.datasets.euroc import CameraCalibration, EurocWriter, GroundTruth, ImuCalibration, ImuSamples
from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import make_transform

from .camera import PinholeCamera
from .frames import FrameSynthesizer
from .imu import DEFAULT_BASE_STAMP_NS, ImuNoise, synthesize_imu
from .photometric import Photometry
from .scene import TEXTURE_LICENCES, build_room
from .trajectories import load_motion

log = logging.getLogger(__name__)

# Frames start this long after the motion starts, so the first exposure window lies inside it.
LEAD_IN_S = 0.05
# Camera centre in the IMU (body) frame, metres: a phone's main camera sits a few cm from its IMU.
CAMERA_LEVER_ARM_M = (0.02, -0.05, 0.01)


@dataclass(frozen=True)
class DeviceSpec:
    """One device of a scene: its path, its window of it and when it starts in the shared clock."""

    name: str = "dev0"
    trajectory: str = "walk"  # a built-in name (arc, house, walk) or a TUM file
    seconds: float = 30.0
    start_s: float = 0.0  # where in the trajectory to start (TUM files)
    delay_s: float = 0.0  # start time in the shared clock, relative to the scene's first device
    seed: int = 0
    timeshift_cam_imu_s: float = 0.0  # Kalibr convention: t_imu = t_cam + shift
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # where the path is placed in the world
    yaw_deg: float = 0.0  # and turned about the world z axis (sets how much devices' paths overlap)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that defines a rendered scene; equal configs render equal data."""

    devices: tuple[DeviceSpec, ...] = (DeviceSpec(),)
    fps: float = 30.0
    camera: PinholeCamera = field(default_factory=PinholeCamera.from_fov)
    photometry: Photometry = field(default_factory=Photometry)
    imu_rate_hz: float = 200.0
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    scene_seed: int = 0
    scene_style: str = "textured"  # or "plain": the low-texture room (scene.SCENE_STYLES)

    def to_dict(self) -> dict:
        return to_plain(asdict(self))


@dataclass
class DeviceResult:
    """What was written for one device."""

    name: str
    root: Path
    frames: int
    T_world_start: np.ndarray
    render_s: float


def to_plain(obj):
    """A YAML-safe copy: tuples to lists, numpy to Python."""
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _calibrations(
    config: SynthConfig, T_body_cam: np.ndarray, spec: DeviceSpec
) -> tuple[CameraCalibration, ImuCalibration]:
    cam = config.camera
    n = config.imu_noise
    camera = CameraCalibration(
        width=cam.width,
        height=cam.height,
        fu=cam.fx,
        fv=cam.fy,
        cu=cam.cx,
        cv=cam.cy,
        distortion_model="radial-tangential",
        distortion_coefficients=tuple(cam.distortion),
        T_body_cam=T_body_cam,
        rate_hz=config.fps,
    )
    imu = ImuCalibration(
        T_body_imu=np.eye(4),
        rate_hz=config.imu_rate_hz,
        gyroscope_noise_density=n.gyroscope_noise_density,
        gyroscope_random_walk=n.gyroscope_random_walk,
        accelerometer_noise_density=n.accelerometer_noise_density,
        accelerometer_random_walk=n.accelerometer_random_walk,
        timeshift_cam_imu_s=spec.timeshift_cam_imu_s,
    )
    return camera, imu


def frame_times_s(seconds: float, fps: float) -> np.ndarray:
    """Mid-exposure motion times of the frames of a device's window."""
    n = int(np.floor((seconds - 2 * LEAD_IN_S) * fps)) + 1
    if n < 2:
        raise SynthesisError(f"{seconds} s at {fps} FPS gives fewer than two frames")
    return LEAD_IN_S + np.arange(n) / fps


def synthesize(
    config: SynthConfig,
    out_dir: Path,
    progress: Callable[[int, int], None] | None = None,
) -> list[DeviceResult]:
    """Render every device of ``config`` into ``out_dir``; ``progress(done, total)`` is called per frame."""
    out_dir = Path(out_dir)
    if not config.devices:
        raise SynthesisError("a scene needs at least one device")
    names = [d.name for d in config.devices]
    if len(set(names)) != len(names):
        raise SynthesisError(f"device names must be unique: {names}")
    motions = []
    for spec in config.devices:
        motion, R_body_cam = load_motion(spec.trajectory, seconds=spec.seconds, start_s=spec.start_s, seed=spec.seed)
        if spec.yaw_deg or any(spec.offset_m):
            yaw = np.radians(spec.yaw_deg)
            R_z = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
            motion = motion.transformed(make_transform(R_z, np.asarray(spec.offset_m, float)))
        if motion.duration_s + 1e-9 < spec.seconds:
            raise SynthesisError(
                f"device {spec.name}: trajectory {spec.trajectory} has {motion.duration_s:.1f} s "
                f"from {spec.start_s} s, {spec.seconds} s asked"
            )
        motions.append((motion, make_transform(R_body_cam, np.asarray(CAMERA_LEVER_ARM_M))))
    # One room around every device's camera path.
    all_positions = np.concatenate(
        [
            (m.transforms(np.linspace(0, s.seconds, max(int(s.seconds * 20), 2))) @ T_bc)[:, :3, 3]
            for (m, T_bc), s in zip(motions, config.devices)
        ]
    )
    scene = build_room(all_positions, seed=config.scene_seed, style=config.scene_style)
    total = sum(len(frame_times_s(s.seconds, config.fps)) for s in config.devices)
    done = 0
    results = []
    multi = len(config.devices) > 1
    for spec, (motion, T_body_cam) in zip(config.devices, motions):
        root = out_dir / spec.name if multi else out_dir
        base_ns = DEFAULT_BASE_STAMP_NS + int(round(spec.delay_s * 1e9))
        t0 = time.perf_counter()

        def tick(_i, _n):
            nonlocal done
            done += 1
            if progress:
                progress(done, total)

        n_frames, T_world_start = _write_device(config, spec, scene, motion, T_body_cam, root, base_ns, tick)
        results.append(DeviceResult(spec.name, root, n_frames, T_world_start, time.perf_counter() - t0))
    if multi:
        _write_scene_yaml(out_dir, config, results, scene)
    return results


def _write_device(config, spec, scene, motion, T_body_cam, root: Path, base_ns: int, tick) -> tuple[int, np.ndarray]:
    camera_cal, imu_cal = _calibrations(config, T_body_cam, spec)
    imu = synthesize_imu(
        motion, rate_hz=config.imu_rate_hz, noise=config.imu_noise, seed=spec.seed + 1000, base_stamp_ns=base_ns
    )
    times = frame_times_s(spec.seconds, config.fps)
    shift_ns = int(round(spec.timeshift_cam_imu_s * 1e9))
    stats = {"samples": [], "exposure_s": [], "gain": []}
    with (
        EurocWriter(root, camera_cal, imu_cal) as writer,
        FrameSynthesizer(scene, config.camera, config.photometry, motion, T_body_cam, seed=spec.seed) as synth,
    ):
        for i, t in enumerate(times):
            frame = synth.render(float(t))
            # The image shows the world at IMU time stamp + shift: stamp it shift earlier.
            stamp_ns = base_ns + int(round(t * 1e9)) - shift_ns
            writer.write_frame(stamp_ns, frame.image)
            stats["samples"].append(frame.samples)
            stats["exposure_s"].append(frame.exposure_s)
            stats["gain"].append(frame.gain)
            tick(i, len(times))
        writer.write_imu(ImuSamples(imu.stamps_ns, imu.gyro_rad_s, imu.accel_m_s2))
        writer.write_groundtruth(
            GroundTruth(
                stamps_ns=imu.stamps_ns,
                positions_m=imu.positions_m,
                quats_wxyz=imu.quats_wxyz,
                velocities_m_s=imu.velocities_m_s,
                gyro_bias_rad_s=imu.gyro_bias_rad_s,
                accel_bias_m_s2=imu.accel_bias_m_s2,
            )
        )
    R0, p0 = motion.pose(np.array([times[0]]))
    T_world_start = make_transform(R0[0], p0[0])
    meta = {
        "generator": "arcoord dataset synth",
        "device": to_plain(asdict(spec)),
        "config": config.to_dict(),
        "frames": len(times),
        "T_world_start": T_world_start.tolist(),
        "room_bounds_m": [scene.bounds_min_m.tolist(), scene.bounds_max_m.tolist()],
        "textures": TEXTURE_LICENCES,
        "exposure_samples": {
            "mean": float(np.mean(stats["samples"])),
            "max": int(np.max(stats["samples"])),
        },
        "exposure_s": {"min": float(np.min(stats["exposure_s"])), "max": float(np.max(stats["exposure_s"]))},
        "gain_max": float(np.max(stats["gain"])),
    }
    (root / "arcoord.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return len(times), T_world_start


def _write_scene_yaml(out_dir: Path, config: SynthConfig, results: list[DeviceResult], scene) -> None:
    doc = {
        "generator": "arcoord dataset synth",
        "world_frame": "z up, gravity (0, 0, -9.81) m/s^2; every device's ground truth is in it",
        "room_bounds_m": [scene.bounds_min_m.tolist(), scene.bounds_max_m.tolist()],
        "devices": [
            {
                "name": r.name,
                "folder": r.name,
                "frames": r.frames,
                "delay_s": spec.delay_s,
                "trajectory": spec.trajectory,
                "T_world_start": r.T_world_start.tolist(),
            }
            for r, spec in zip(results, config.devices)
        ],
    }
    (out_dir / "scene.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def read_scene(path: Path) -> dict:
    """The ``scene.yaml`` of a multi-device scene, with each ``T_world_start`` as a 4x4 array."""
    path = Path(path)
    f = path / "scene.yaml" if path.is_dir() else path
    if not f.is_file():
        raise SynthesisError(f"no scene.yaml in {path}")
    doc = yaml.safe_load(f.read_text())
    for d in doc["devices"]:
        d["T_world_start"] = np.asarray(d["T_world_start"], float)
    return doc


def with_devices(config: SynthConfig, devices: list[DeviceSpec]) -> SynthConfig:
    return replace(config, devices=tuple(devices))

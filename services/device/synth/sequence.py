"""Writes synthetic EuRoC sequences: one or several devices moving through one rendered world.

A single-device scene is one EuRoC folder (``OUT/mav0/...``). A multi-device scene writes one
EuRoC folder per device (``OUT/<device>/mav0/...``) and ``OUT/scene.yaml`` with, for each
device, the ground-truth pose of its first frame in the shared world frame
(``T_world_start``: the body pose at its first image stamp), which is what the global map's
alignment is scored against. Every folder also holds ``arcoord.yaml``: how it was made.

Devices of one ``room`` id share one room built around their paths; each room id gets its own room
around its own devices only, and each device is rendered in its own room. Rooms must lie apart in
the world frame (``DeviceSpec.offset_m`` places them). Every device folder also gets
``mav0/cam0/surfaces.npz``: which surface patches each frame sees (``visibility``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from arcoord.common.datasets.euroc import CameraCalibration, EurocWriter, GroundTruth, ImuCalibration, ImuSamples
from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import make_transform

from .frames import FrameSynthesizer
from .imu import synthesize_imu
from .scene import TEXTURE_LICENCES
from .visibility import SURFACES_FILE, RoomPatches, SurfaceObserver, patch_layout
from .world import (  # re-exported: callers take the config from here
    CAMERA_LEVER_ARM_M,
    LEAD_IN_S,
    DeviceSpec,
    SynthConfig,
    World,
    build_world,
    config_from_dict,
    device_base_stamp_ns,
    frame_stamps_ns,
    frame_times_s,
    to_plain,
)

__all__ = [
    "CAMERA_LEVER_ARM_M",
    "LEAD_IN_S",
    "DeviceResult",
    "DeviceSpec",
    "SynthConfig",
    "build_world",
    "config_from_dict",
    "frame_times_s",
    "read_scene",
    "synthesize",
    "to_plain",
    "with_devices",
]

log = logging.getLogger(__name__)


@dataclass
class DeviceResult:
    """What was written for one device."""

    name: str
    root: Path
    frames: int
    T_world_start: np.ndarray
    render_s: float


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


def synthesize(
    config: SynthConfig,
    out_dir: Path,
    progress: Callable[[int, int], None] | None = None,
) -> list[DeviceResult]:
    """Render every device of ``config`` into ``out_dir``; ``progress(done, total)`` is called per frame."""
    out_dir = Path(out_dir)
    world = build_world(config)
    patches = patch_layout(world.rooms)
    total = sum(len(frame_times_s(s.seconds, config.fps)) for s in config.devices)
    done = 0
    results = []
    multi = len(config.devices) > 1
    for index, spec in enumerate(config.devices):
        root = out_dir / spec.name if multi else out_dir
        t0 = time.perf_counter()

        def tick(_i, _n):
            nonlocal done
            done += 1
            if progress:
                progress(done, total)

        n_frames, T_world_start = _write_device(config, world, patches[spec.room], index, root, tick)
        results.append(DeviceResult(spec.name, root, n_frames, T_world_start, time.perf_counter() - t0))
    if multi:
        _write_scene_yaml(out_dir, config, results, world)
    return results


def _write_device(
    config: SynthConfig, world: World, patches: RoomPatches, index: int, root: Path, tick
) -> tuple[int, np.ndarray]:
    spec = config.devices[index]
    motion, T_body_cam, scene = world.motions[index], world.T_body_cams[index], world.rooms[spec.room]
    camera_cal, imu_cal = _calibrations(config, T_body_cam, spec)
    base_ns = device_base_stamp_ns(spec)
    imu = synthesize_imu(
        motion, rate_hz=config.imu_rate_hz, noise=config.imu_noise, seed=spec.seed + 1000, base_stamp_ns=base_ns
    )
    times = frame_times_s(spec.seconds, config.fps)
    stamps_ns = frame_stamps_ns(spec, times)
    stats = {"samples": [], "exposure_s": [], "gain": []}
    with (
        EurocWriter(root, camera_cal, imu_cal) as writer,
        FrameSynthesizer(scene, config.camera, config.photometry, motion, T_body_cam, seed=spec.seed) as synth,
        SurfaceObserver(patches, config.camera, context=synth.context) as observer,
    ):
        for i, t in enumerate(times):
            frame = synth.render(float(t))
            writer.write_frame(int(stamps_ns[i]), frame.image)
            observer.observe(synth.T_world_cam(float(t))[0])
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
        observer.record(stamps_ns).write(root / SURFACES_FILE)
    R0, p0 = motion.pose(np.array([times[0]]))
    T_world_start = make_transform(R0[0], p0[0])
    meta = {
        "generator": "arcoord dataset synth",
        "device": to_plain(asdict(spec)),
        "config": config.to_dict(),
        "frames": len(times),
        "T_world_start": T_world_start.tolist(),
        "room_bounds_m": [scene.bounds_min_m.tolist(), scene.bounds_max_m.tolist()],
        "surfaces": observer.describe(),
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


def _write_scene_yaml(out_dir: Path, config: SynthConfig, results: list[DeviceResult], world: World) -> None:
    rooms = world.rooms
    doc = {
        "generator": "arcoord dataset synth",
        "world_frame": "z up, gravity (0, 0, -9.81) m/s^2; every device's ground truth is in it",
        # The box enclosing every room (the one room's bounds when all devices share it).
        "room_bounds_m": [
            np.min([r.bounds_min_m for r in rooms.values()], axis=0).tolist(),
            np.max([r.bounds_max_m for r in rooms.values()], axis=0).tolist(),
        ],
        "rooms": [
            {
                "room": room,
                "seed": config.room_seed(room),
                "bounds_m": [scene.bounds_min_m.tolist(), scene.bounds_max_m.tolist()],
                "devices": [d.name for d in config.devices if d.room == room],
            }
            for room, scene in rooms.items()
        ],
        "devices": [
            {
                "name": r.name,
                "folder": r.name,
                "frames": r.frames,
                "delay_s": spec.delay_s,
                "trajectory": spec.trajectory,
                "room": spec.room,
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

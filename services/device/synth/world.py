"""The world a ``SynthConfig`` defines: its devices' motions and camera mounts, and the room of each room id.

Rendering (``sequence``) and the surfaces record of an existing render (``visibility``) both build
their world here, so a render's rooms can be rebuilt exactly from the config it records.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from arcoord.common.errors import SynthesisError
from arcoord.common.geometry import make_transform

from .camera import PinholeCamera
from .imu import DEFAULT_BASE_STAMP_NS, ImuNoise
from .motion import BodyMotion
from .photometric import LightingChange, Photometry
from .scene import Scene, build_room
from .trajectories import load_motion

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
    room: int = 0  # devices of one room id share a room built around their paths; other ids get their own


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
    # Every room drawn from scene_seed (else room r from scene_seed + r): the same photographs in the same
    # order (while the rooms' walls cut into as many panels) around other furniture: the aliasing case.
    shared_textures: bool = False

    def to_dict(self) -> dict:
        return to_plain(asdict(self))

    def room_seed(self, room: int) -> int:
        """The seed ``build_room`` draws room ``room`` from."""
        return self.scene_seed if self.shared_textures else self.scene_seed + room


def _from_plain(cls, doc: dict, **nested):
    """A dataclass from its ``to_plain`` form: lists back to tuples, unknown keys dropped, absent ones default."""
    names = {f.name for f in fields(cls)}
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in doc.items() if k in names}
    return cls(**{**kwargs, **nested})


def config_from_dict(doc: dict) -> SynthConfig:
    """The ``SynthConfig`` of ``SynthConfig.to_dict()`` (as ``arcoord.yaml`` records it under ``config``)."""
    photometry = doc.get("photometry", {})
    lighting = tuple(_from_plain(LightingChange, c) for c in photometry.get("lighting", []))
    return _from_plain(
        SynthConfig,
        doc,
        devices=tuple(_from_plain(DeviceSpec, d) for d in doc.get("devices", [{}])),
        camera=_from_plain(PinholeCamera, doc["camera"]) if "camera" in doc else PinholeCamera.from_fov(),
        photometry=_from_plain(Photometry, photometry, lighting=lighting),
        imu_noise=_from_plain(ImuNoise, doc.get("imu_noise", {})),
    )


@dataclass
class World:
    """What a config renders in: each device's motion and camera mount, and the room of each room id."""

    motions: list[BodyMotion]  # per device of the config, in the world frame, time from 0
    T_body_cams: list[np.ndarray]  # per device
    rooms: dict[int, Scene]  # by room id, ascending

    def camera_positions_m(self, config: SynthConfig, device: int) -> np.ndarray:
        """Camera centres (N, 3) along a device's window, 20 per second: what its room is built around."""
        spec = config.devices[device]
        t_s = np.linspace(0, spec.seconds, max(int(spec.seconds * 20), 2))
        return (self.motions[device].transforms(t_s) @ self.T_body_cams[device])[:, :3, 3]


def build_world(config: SynthConfig) -> World:
    """Load every device's motion and build one room per room id around its devices' camera paths.

    Deterministic in ``config``: rendering and the surfaces record of an existing render both build
    their rooms here. Refuses rooms whose bounding boxes meet.
    """
    if not config.devices:
        raise SynthesisError("a scene needs at least one device")
    names = [d.name for d in config.devices]
    if len(set(names)) != len(names):
        raise SynthesisError(f"device names must be unique: {names}")
    bad_rooms = sorted({d.room for d in config.devices if d.room < 0})
    if bad_rooms:
        raise SynthesisError(f"room ids must be >= 0 (they offset the room seed), got {bad_rooms}")
    motions, T_body_cams = [], []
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
        motions.append(motion)
        T_body_cams.append(make_transform(R_body_cam, np.asarray(CAMERA_LEVER_ARM_M)))
    world = World(motions, T_body_cams, {})
    for room in sorted({d.room for d in config.devices}):
        members = [i for i, d in enumerate(config.devices) if d.room == room]
        positions_m = np.concatenate([world.camera_positions_m(config, i) for i in members])
        world.rooms[room] = build_room(positions_m, seed=config.room_seed(room), style=config.scene_style)
    _check_rooms_apart(world.rooms, config)
    return world


def _check_rooms_apart(rooms: dict[int, Scene], config: SynthConfig) -> None:
    """Rooms may not share a point: a device would stand in two rooms of one world."""
    ids = list(rooms)
    for k, a in enumerate(ids):
        for b in ids[k + 1 :]:
            lo_a, hi_a = rooms[a].bounds_min_m, rooms[a].bounds_max_m
            lo_b, hi_b = rooms[b].bounds_min_m, rooms[b].bounds_max_m
            if np.all(lo_a <= hi_b) and np.all(lo_b <= hi_a):
                # The smallest shift of room b along x or y that separates the two boxes.
                overlap_m = np.minimum(hi_a, hi_b)[:2] - np.maximum(lo_a, lo_b)[:2]
                devices_b = [d.name for d in config.devices if d.room == b]
                raise SynthesisError(
                    f"rooms {a} and {b} intersect: room {a} spans {np.round(lo_a, 2).tolist()} to "
                    f"{np.round(hi_a, 2).tolist()} m, room {b} {np.round(lo_b, 2).tolist()} to "
                    f"{np.round(hi_b, 2).tolist()} m; move room {b}'s devices {devices_b} more than "
                    f"{overlap_m.min():.2f} m further along {'xy'[int(np.argmin(overlap_m))]} with DeviceSpec.offset_m"
                )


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


def frame_times_s(seconds: float, fps: float) -> np.ndarray:
    """Mid-exposure motion times of the frames of a device's window."""
    n = int(np.floor((seconds - 2 * LEAD_IN_S) * fps)) + 1
    if n < 2:
        raise SynthesisError(f"{seconds} s at {fps} FPS gives fewer than two frames")
    return LEAD_IN_S + np.arange(n) / fps


def device_base_stamp_ns(spec: DeviceSpec) -> int:
    """The stamp of motion time 0 of a device in the shared clock: its ``delay_s`` after the scene's base."""
    return DEFAULT_BASE_STAMP_NS + int(round(spec.delay_s * 1e9))


def frame_stamps_ns(spec: DeviceSpec, times_s: np.ndarray) -> np.ndarray:
    """cam0 stamps of frames at motion times ``times_s``: the image shows the world at IMU time + shift."""
    shift_ns = int(round(spec.timeshift_cam_imu_s * 1e9))
    return np.array([device_base_stamp_ns(spec) + int(round(t * 1e9)) - shift_ns for t in times_s], np.int64)

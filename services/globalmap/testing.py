"""Synthetic keyframes of known geometry for the global map's tests: landmarks on a room's walls, devices walking.

A ``PointWorld`` is a room whose walls carry landmarks, each with its own ORB-like descriptor; panels of it can be
copied elsewhere (the same pictures at another place: aliasing). A ``WalkingDevice`` walks an ellipse in it,
looking outward, in a local frame of its own (``T_world_local``, yaw and shift only: gravity-aligned), and makes
keyframes as an engine would: the visible landmarks projected with pixel noise, their descriptors with a few bits
flipped, some clutter, and the landmarks' local positions with a little map error. No rendering: every pose and
every match is known exactly, so what the global map concludes can be checked against the truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arcoord.common.geometry import invert_transform, make_transform, quat_wxyz_from_rotation, so3_exp
from arcoord.globalmap.store import StoredKeyframe, make_keyframe

WIDTH, HEIGHT = 640, 480
FX = FY = 420.0
CX, CY = 319.5, 239.5
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
# the camera looks along the body's x axis, its y down: a phone held upright
R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BODY_CAM = make_transform(R_BODY_CAM, [0.02, -0.05, 0.01])  # where the camera sits on the device's body


@dataclass(frozen=True, eq=False)
class PointWorld:
    positions_m: np.ndarray  # (N, 3) world
    descriptors: np.ndarray  # (N, 32) uint8


def room_world(size_m: float = 6.0, height_m: float = 3.0, per_m2: float = 60.0, seed: int = 0,
               offset_m=(0.0, 0.0, 0.0)) -> PointWorld:  # fmt: skip
    """Landmarks on the four walls of a square room centred on ``offset_m`` (floor at its z)."""
    rng = np.random.default_rng(seed)
    half = size_m / 2
    n = int(per_m2 * size_m * height_m)
    walls = []
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        p = np.empty((n, 3))
        p[:, axis] = sign * half
        p[:, 1 - axis] = rng.uniform(-half, half, n)
        p[:, 2] = rng.uniform(0.0, height_m, n)
        walls.append(p)
    positions = np.concatenate(walls) + np.asarray(offset_m, float)
    return PointWorld(positions, rng.integers(0, 256, (len(positions), 32), dtype=np.uint8))


def moved_panels(world: PointWorld, seed: int = 1, panel_m: float = 1.5) -> PointWorld:
    """The same pictures (every landmark's descriptor) rearranged: square panels of the walls swapped at random,
    so any one panel looks the same as in ``world`` while the room as a whole does not."""
    rng = np.random.default_rng(seed)
    p = world.positions_m
    wall = np.where(np.abs(np.abs(p[:, 0]) - np.abs(p[:, 0]).max()) < 1e-6, 0, 1)
    along = np.where(wall == 0, p[:, 1], p[:, 0])
    cell = (np.floor((along - along.min()) / panel_m)).astype(int) + 100 * (np.floor(p[:, 2] / panel_m)).astype(int)
    keys = np.unique(np.stack([wall, cell], axis=1), axis=0)
    shuffled = keys[rng.permutation(len(keys))]
    out = p.copy()
    for (w, c), (w2, c2) in zip(keys, shuffled):
        src = (wall == w) & (cell == c)
        dst = (wall == w2) & (cell == c2)
        if not src.any() or not dst.any():
            continue
        shift = p[dst].mean(axis=0) - p[src].mean(axis=0)
        out[src] = p[src] + shift
    return PointWorld(out, world.descriptors.copy())


def T_world_cam_on_ellipse(t_s: float, radius_m=(1.2, 0.8), centre_m=(0.0, 0.0), height_m: float = 1.4,
                           period_s: float = 30.0, phase: float = 0.0) -> np.ndarray:  # fmt: skip
    """A camera walking an ellipse, looking outward at the walls (and turning with the walk)."""
    a = 2 * np.pi * t_s / period_s + phase
    p = np.array([centre_m[0] + radius_m[0] * np.cos(a), centre_m[1] + radius_m[1] * np.sin(a), height_m])
    R_world_body = so3_exp(np.array([0.0, 0.0, a + 0.3 * np.sin(3 * a)]))
    return make_transform(R_world_body @ R_BODY_CAM, p)


@dataclass
class WalkingDevice:
    """A device of the synthetic world: its local frame, path and the noise of its engine's map."""

    name: str
    world: PointWorld
    T_world_local: np.ndarray
    phase: float = 0.0
    centre_m: tuple = (0.0, 0.0)
    pixel_noise_px: float = 0.5
    landmark_noise_m: float = 0.01
    bit_flips: int = 8
    clutter: int = 150
    seed: int = 0
    engine: str = "vio"
    epoch: int = 0

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)
        self._next_id = 0

    def T_world_cam(self, t_s: float) -> np.ndarray:
        return T_world_cam_on_ellipse(t_s, centre_m=self.centre_m, phase=self.phase)

    def T_local_cam(self, t_s: float) -> np.ndarray:
        return invert_transform(self.T_world_local) @ self.T_world_cam(t_s)

    def T_local_body(self, t_s: float) -> np.ndarray:
        """What the device's engine publishes as its pose."""
        return self.T_local_cam(t_s) @ invert_transform(T_BODY_CAM)

    def keyframe(
        self, t_s: float, keyframe_id: int | None = None, frame_seq: int = 0, stamp_ns: int = 0
    ) -> StoredKeyframe:
        rng = self._rng
        T_world_cam = self.T_world_cam(t_s)
        T_cam_world = invert_transform(T_world_cam)
        p_cam = self.world.positions_m @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = p_cam[:, :2] / z[:, None] * [FX, FY] + [CX, CY]
        seen = np.flatnonzero((z > 0.3) & (z < 8.0) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0)
                              & (uv[:, 1] < HEIGHT))  # fmt: skip
        seen = seen[rng.permutation(len(seen))[:600]]
        px = uv[seen] + rng.normal(0.0, self.pixel_noise_px, (len(seen), 2))
        descriptors = self.world.descriptors[seen].copy()
        bits = np.unpackbits(descriptors, axis=1)
        for row in bits:
            row[rng.choice(256, self.bit_flips, replace=False)] ^= 1
        descriptors = np.packbits(bits, axis=1)
        T_local_world = invert_transform(self.T_world_local)
        local = self.world.positions_m[seen] @ T_local_world[:3, :3].T + T_local_world[:3, 3]
        local = local + rng.normal(0.0, self.landmark_noise_m, local.shape)
        ids = seen.astype(np.int64) + 1_000_000 * (self.seed + 1)  # the engine's own ids
        clutter_px = rng.uniform([0, 0], [WIDTH, HEIGHT], (self.clutter, 2))
        clutter = rng.integers(0, 256, (self.clutter, 32), dtype=np.uint8)
        T_local_cam = T_local_world @ T_world_cam
        self._next_id += 1
        return make_keyframe(
            keyframe_id=self._next_id if keyframe_id is None else keyframe_id,
            position_m=T_local_cam[:3, 3], quat_wxyz=quat_wxyz_from_rotation(T_local_cam[:3, :3]),
            keypoints_px=np.concatenate([px, clutter_px]), descriptors=np.concatenate([descriptors, clutter]).tobytes(),
            descriptor_bytes=32, landmark_ids=np.concatenate([ids, np.full(self.clutter, -1)]),
            landmarks=dict(zip(ids.tolist(), local)), intrinsics_px=(FX, FY, CX, CY), frame_seq=frame_seq,
            capture_stamp_ns=stamp_ns, metric=True, gravity_aligned=True, body_position_m=T_BODY_CAM[:3, 3],
            body_quat_wxyz=quat_wxyz_from_rotation(T_BODY_CAM[:3, :3]),
        )  # fmt: skip


def yaw_shift(yaw_rad: float, shift_m) -> np.ndarray:
    """A gravity-aligned local frame: turned about z and shifted."""
    return make_transform(so3_exp(np.array([0.0, 0.0, yaw_rad])), np.asarray(shift_m, float))


def keyframe_message(kf: StoredKeyframe, space: str, device: str, engine: str, epoch: int):
    """The bus ``Keyframe`` an engine would publish for ``kf`` (the inverse of the service's ``keyframe_of``)."""
    from arcoord.common.pb import bus_pb2
    from arcoord.common.poses import set_pose

    fx, fy, cx, cy = kf.intrinsics_px
    message = bus_pb2.Keyframe(
        engine=engine, map_epoch=epoch, keyframe_id=kf.keyframe_id, descriptors=kf.descriptors.tobytes(),
        descriptor_bytes=kf.descriptor_bytes, fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, metric=kf.metric,
        gravity_aligned=kf.gravity_aligned, keypoint_scale_factor=kf.scale_factor,
    )  # fmt: skip
    message.header.space, message.header.device = space, device
    message.header.frame_seq, message.header.capture_stamp_ns = kf.frame_seq, kf.capture_stamp_ns
    set_pose(message.T_local_cam, kf.T_local_cam)
    set_pose(message.T_body_cam, kf.T_body_cam)
    for (x, y), octave, angle, landmark in zip(kf.keypoints_px.tolist(), kf.octaves.tolist(), kf.angles_deg.tolist(),
                                               kf.landmark_ids.tolist()):  # fmt: skip
        message.keypoints.add(x_px=x, y_px=y, octave=octave, angle_deg=angle, landmark_id=landmark)
    for landmark, p in kf.landmark_positions_local_m.items():
        point = message.landmarks.add(id=int(landmark))
        point.position_local_m.x, point.position_local_m.y, point.position_local_m.z = (float(v) for v in p)
    return message


def engine_pose_message(space: str, device: str, engine: str, epoch: int, frame_seq: int, T_local_body: np.ndarray,
                        link=None):  # fmt: skip
    """The bus ``EnginePose`` of a metric, gravity-aligned pose (``link``: (previous epoch, T, sigma m, sigma deg))."""
    from arcoord.common.pb import bus_pb2
    from arcoord.common.poses import set_pose

    pose = bus_pb2.EnginePose(engine=engine, map_epoch=epoch, pose_valid=True, metric=True, gravity_aligned=True,
                              state=bus_pb2.TRACKING_STATE_TRACKING)  # fmt: skip
    pose.header.space, pose.header.device, pose.header.frame_seq = space, device, frame_seq
    set_pose(pose.T_local_body, T_local_body)
    if link is not None:
        pose.epoch_link.previous_epoch, pose.epoch_link.sigma_m, pose.epoch_link.sigma_deg = link[0], link[2], link[3]
        set_pose(pose.epoch_link.T_previous_current, link[1])
    return pose

"""Built-in camera paths mirroring the paper's experiments (robot arc, robot house, handheld walk), and a loader.

Each path designs the CAMERA (positions and look directions) and returns ``(BodyMotion, R_body_cam)``
with the body = the IMU of a phone, R_body_cam = diag(1, -1, -1) (IMU x right, y up, z out of the
screen; the camera looks out of the back), camera and IMU at the same point.

Scene layout the paths assume (world z up, metres): the robot paths (``arc``, ``house``) move in the
plane y = 0 around x = 0 and look towards +y at a wall about 3 m away (``ROBOT_TARGET_M``); the
``walk`` loops around the origin inside a 3.2 x 3.2 m square at hand height ~1.4 m, so room walls
belong beyond |x|, |y| = 2 m.

Every path starts with about a second of small motion (a few centimetres, a few degrees) before it
moves much: engines initialise on it, and the visual ones see some parallax within 2 s.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfiltfilt

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import quat_wxyz_from_rotation, so3_exp
from arcoord.device.synth.motion import DEFAULT_KNOT_SPACING_S, BodyMotion, level_camera_rotation

PHONE_R_BODY_CAM = np.diag([1.0, -1.0, -1.0])
ROBOT_TARGET_M = np.array([0.0, 3.0, 1.3])
WORLD_UP = np.array([0.0, 0.0, 1.0])
# Designed paths are sampled densely and fitted with fine knots: exact up to ~0.1 mm, and the 1-4 Hz
# hand shake of ``walk`` survives the fit.
_DESIGN_RATE_HZ = 200.0
_DESIGN_KNOT_SPACING_S = 0.025


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C2 ramp from 0 (x <= 0) to 1 (x >= 1): 10 x^3 - 15 x^4 + 6 x^5."""
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def look_rotation(forward_world: np.ndarray) -> np.ndarray:
    """R_world_cam (N, 3, 3): camera z along ``forward_world`` (N, 3; never vertical), x level to the right, y down."""
    z = forward_world / np.linalg.norm(forward_world, axis=-1, keepdims=True)
    x = np.cross(z, WORLD_UP)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def forward_from_yaw_pitch(yaw_rad: np.ndarray, pitch_rad: np.ndarray) -> np.ndarray:
    """Unit look directions (N, 3): yaw about world z from +x, pitch up from the horizontal."""
    cos_pitch = np.cos(pitch_rad)
    return np.stack([cos_pitch * np.cos(yaw_rad), cos_pitch * np.sin(yaw_rad), np.sin(pitch_rad)], axis=-1)


def motion_from_camera_samples(
    t_s: np.ndarray,
    positions_m: np.ndarray,
    R_world_cam: np.ndarray,
    R_body_cam: np.ndarray = PHONE_R_BODY_CAM,
    knot_spacing_s: float = _DESIGN_KNOT_SPACING_S,
) -> tuple[BodyMotion, np.ndarray]:
    """Fit the body motion carrying a camera with the designed poses; returns (motion, R_body_cam)."""
    R_world_body = R_world_cam @ R_body_cam.T
    motion = BodyMotion.from_samples(t_s, positions_m, quat_wxyz_from_rotation(R_world_body), knot_spacing_s)
    return motion, R_body_cam.copy()


def _design_times(seconds: float) -> np.ndarray:
    if not (np.isfinite(seconds) and seconds >= 3.0):
        raise TrajectoryError(f"a built-in trajectory needs at least 3 s, got {seconds}")
    return np.linspace(0.0, seconds, int(round(seconds * _DESIGN_RATE_HZ)) + 1)


def _warm_up_wiggle(t: np.ndarray, amplitude_m: float = 0.03, frequency_hz: float = 1.0) -> np.ndarray:
    """Small side-to-side and up-down motion (N, 3) over the first ~2 s, fading out smoothly by t = 2 s."""
    fade = 1.0 - smoothstep(t - 1.0)
    phase = 2 * np.pi * frequency_hz * t
    return amplitude_m * fade[:, None] * np.stack([np.sin(phase), np.zeros_like(t), 0.25 * np.sin(2 * phase)], axis=-1)


def _ramped_time(t: np.ndarray, start_s: float, ramp_s: float) -> np.ndarray:
    """Warped time whose rate rises smoothly from 0 (before ``start_s``) to 1 (after ``start_s + ramp_s``)."""
    rate = smoothstep((t - start_s) / ramp_s)
    return np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(t))])


def arc(seconds: float = 30.0, seed: int = 0) -> tuple[BodyMotion, np.ndarray]:
    """The robot arm's simple path: back and forth along a circular arc in the vertical plane y = 0.

    Chord 1.2 m (x from -0.6 to 0.6 at z = 1.0 m), lifted 0.3 m at the middle (radius 0.75 m); one sweep
    there and back every 6 s (peak speed ~0.7 m/s) after a warm-up; the camera keeps looking at
    ``ROBOT_TARGET_M`` on the wall ahead (yaw within about +-12 deg). ``seed`` is unused: the robot
    paths are deterministic (same signature as every registry entry).
    """
    t = _design_times(seconds)
    chord_m, lift_m, period_s = 1.2, 0.3, 6.0
    radius_m = ((chord_m / 2) ** 2 + lift_m**2) / (2 * lift_m)
    theta_max = np.arcsin(chord_m / 2 / radius_m)
    tau = _ramped_time(t, 0.5, 2.0)
    theta = -theta_max * np.cos(2 * np.pi * tau / period_s)
    centre = np.array([0.0, 0.0, 1.0 + lift_m - radius_m])
    positions = centre + radius_m * np.stack([np.sin(theta), np.zeros_like(t), np.cos(theta)], axis=-1)
    positions += _warm_up_wiggle(t)
    return motion_from_camera_samples(t, positions, look_rotation(ROBOT_TARGET_M - positions))


# The house in the plane y = 0: a 1 m square (z 0.8-1.8 m) with a 0.5 m roof, drawn in one stroke
# ("Haus vom Nikolaus"): every edge once, diagonals included.
HOUSE_CORNERS_M = {
    "BL": (-0.5, 0.8),
    "BR": (0.5, 0.8),
    "TR": (0.5, 1.8),
    "TL": (-0.5, 1.8),
    "A": (0.0, 2.3),
}
HOUSE_STROKE = ("BL", "BR", "TL", "A", "TR", "TL", "BL", "TR", "BR")


def _segment_profile(
    length_m: float, speed_m_s: float, ramp_s: float
) -> tuple[float, Callable[[np.ndarray], np.ndarray]]:
    """(duration, distance(t)) of a stop-to-stop move: cruise at ``speed_m_s``, continuous-acceleration ramps."""
    duration = length_m / speed_m_s + ramp_s

    # Speed v(t) = V (S(t / r) - S((t - T + r) / r)) with S the cubic smoothstep 3x^2 - 2x^3: its integral.
    def ramp_integral(x: np.ndarray) -> np.ndarray:
        x = np.clip(x, 0.0, 1.0)
        return x**3 - x**4 / 2

    def distance(tt: np.ndarray) -> np.ndarray:
        up = ramp_s * ramp_integral(tt / ramp_s) + np.maximum(tt - ramp_s, 0.0)
        down = ramp_s * ramp_integral((tt - duration + ramp_s) / ramp_s) + np.maximum(tt - duration, 0.0)
        return speed_m_s * (up - down)

    return duration, distance


def house(seconds: float = 40.0, seed: int = 0) -> tuple[BodyMotion, np.ndarray]:
    """The robot arm's complex path: a synchronisation wiggle, then a house outline drawn corner to corner.

    0-3.5 s: back and forth along x (+-4 cm, 1 Hz) at the bottom-left corner. Then the one-stroke
    house (``HOUSE_STROKE``: a 1 x 1 m square, z 0.8-1.8 m, and a 0.5 m roof, 8.2 m of edges, ~19 s) at
    0.5 m/s with 0.3 s speed ramps, stopping briefly at every corner (a sharp turn without a
    discontinuity: acceleration <= 2.5 m/s^2, continuous), then the stroke reversed, and so on. The
    camera keeps looking at ``ROBOT_TARGET_M``. ``seed`` is unused (deterministic path).
    """
    t = _design_times(seconds)
    sync_s, speed_m_s, ramp_s = 3.5, 0.5, 0.3
    corners = {k: np.array([x, 0.0, z]) for k, (x, z) in HOUSE_CORNERS_M.items()}
    positions = np.repeat(corners["BL"][None], len(t), axis=0)
    sync = t < sync_s
    envelope = np.sin(np.pi * t[sync] / sync_s) ** 2
    positions[sync, 0] += 0.04 * envelope * np.sin(2 * np.pi * 1.0 * t[sync])
    positions[sync, 2] += 0.01 * envelope * np.sin(2 * np.pi * 2.0 * t[sync])
    stroke, start = list(HOUSE_STROKE), sync_s
    while start < seconds:
        for a, b in zip(stroke[:-1], stroke[1:]):
            delta = corners[b] - corners[a]
            duration, distance = _segment_profile(float(np.linalg.norm(delta)), speed_m_s, ramp_s)
            inside = (t >= start) & (t < start + duration)
            positions[inside] = corners[a] + np.outer(distance(t[inside] - start), delta / np.linalg.norm(delta))
            positions[t >= start + duration] = corners[b]
            start += duration
            if start >= seconds:
                break
        stroke.reverse()
    return motion_from_camera_samples(t, positions, look_rotation(ROBOT_TARGET_M - positions))


_SQUARENESS = 0.06  # r(phi) = e^(i phi) + k e^(-3 i phi) is convex for k < 1/9; 0.06 gives ~0.7 m corner radii
_PHI = np.linspace(0.0, 2 * np.pi, 100001)
_SQUARE_HALF_EXTENT = float(
    np.max((np.exp(0.25j * np.pi) * (np.exp(1j * _PHI) + _SQUARENESS * np.exp(-3j * _PHI))).real)
)


def _rounded_square(phi: np.ndarray, half_size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 2) and unit tangents (N, 2) of a convex rounded square centred at 0, sides along x and y."""
    rot = np.exp(0.25j * np.pi) * half_size_m / _SQUARE_HALF_EXTENT
    z = rot * (np.exp(1j * phi) + _SQUARENESS * np.exp(-3j * phi))
    dz = rot * 1j * (np.exp(1j * phi) - 3 * _SQUARENESS * np.exp(-3j * phi))
    tangents = np.stack([dz.real, dz.imag], axis=-1)
    return np.stack([z.real, z.imag], axis=-1), tangents / np.linalg.norm(tangents, axis=-1, keepdims=True)


def _band_limited_noise(rng: np.random.Generator, n: int, low_hz: float, high_hz: float, dims: int) -> np.ndarray:
    """Unit-std noise (n, dims) band-passed to [low_hz, high_hz] at the design rate (zero phase)."""
    sos = butter(2, [low_hz, high_hz], btype="bandpass", fs=_DESIGN_RATE_HZ, output="sos")
    noise = sosfiltfilt(sos, rng.standard_normal((n + 400, dims)), axis=0)[200:-200]
    return noise / noise.std(axis=0)


def walk(seconds: float = 40.0, seed: int = 0) -> tuple[BodyMotion, np.ndarray]:
    """A handheld walk around a room: loops of a 3.2 x 3.2 m rounded square at 0.8 m/s, with hand shake.

    About 1 s of near-standing (hand shake plus a 3 cm wiggle) before walking starts; for walks of
    12 s or more, a 2 s pause near 55 % of the way (the hand keeps shaking, the user looks around).
    The phone is at ~1.4 m, pitched ~10 deg down, looking along the walk plus a slow look-around (yaw
    offset up to ~40 deg); gait bob (8 mm vertical at 2 Hz, 6 mm sideways at 1 Hz, while walking) and
    band-limited shake (1-4 Hz, 2 mm and 0.6 deg std per axis). ``seed`` draws the shake and the
    look-around.
    """
    t = _design_times(seconds)
    rng = np.random.default_rng(seed)
    speed_m_s, half_size_m = 0.8, 1.6

    walking = smoothstep((t - 0.8) / 1.5)
    if seconds >= 12.0:
        pause_mid = 0.55 * seconds
        walking *= 1.0 - smoothstep((t - (pause_mid - 1.8)) / 0.8) + smoothstep((t - (pause_mid + 1.0)) / 0.8)
    distance = np.concatenate([[0.0], np.cumsum((walking[1:] + walking[:-1]) / 2 * np.diff(t))]) * speed_m_s

    phi_table = np.linspace(0.0, 2 * np.pi, 20001)
    points, _ = _rounded_square(phi_table, half_size_m)
    arc_length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    phi = np.interp(np.mod(distance, arc_length[-1]), arc_length, phi_table) - np.pi / 2  # start mid-side
    path, tangent = _rounded_square(phi, half_size_m)
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))

    side = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    positions = np.zeros((len(t), 3))
    positions[:, :2] = path + side * (0.006 * walking * np.sin(2 * np.pi * 1.0 * t))[:, None]
    positions[:, 2] = 1.4 + 0.008 * walking * np.sin(2 * np.pi * 2.0 * t)
    positions += 0.002 * _band_limited_noise(rng, len(t), 1.0, 4.0, 3)
    start_wiggle = _warm_up_wiggle(t)
    positions[:, :2] += start_wiggle[:, :1] * side
    positions[:, 2] += start_wiggle[:, 2]

    freqs = np.array([0.07, 0.13, 0.21])
    phases = rng.uniform(0, 2 * np.pi, 3)
    look = np.radians([22.0, 12.0, 6.0]) @ np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None])
    yaw = heading + look
    pitch = np.radians(-10.0) + np.radians(4.0) * np.sin(2 * np.pi * 0.09 * t + phases[0])
    R_world_cam = look_rotation(forward_from_yaw_pitch(yaw, pitch))
    shake = np.radians(0.6) * _band_limited_noise(rng, len(t), 1.0, 4.0, 3)
    R_world_cam = R_world_cam @ so3_exp(shake)
    return motion_from_camera_samples(t, positions, R_world_cam)


TRAJECTORIES: dict[str, Callable[..., tuple[BodyMotion, np.ndarray]]] = {"arc": arc, "house": house, "walk": walk}


def load_motion(
    name_or_path: str | Path,
    seconds: float | None = None,
    start_s: float = 0.0,
    seed: int = 0,
    knot_spacing_s: float = DEFAULT_KNOT_SPACING_S,
) -> tuple[BodyMotion, np.ndarray]:
    """(motion with time from 0, R_body_cam): a built-in path by name, or a TUM file fitted and levelled.

    For a built-in path the window [start_s, start_s + seconds] is cut from the path generated that
    long (its default length when ``seconds`` is None); ``knot_spacing_s`` applies to TUM files only.
    """
    name = str(name_or_path)
    if name in TRAJECTORIES:
        factory = TRAJECTORIES[name]
        motion, R_body_cam = factory(seed=seed) if seconds is None else factory(seconds=start_s + seconds, seed=seed)
        if start_s > 0:
            motion = motion.restricted(start_s, motion.t_end_s).rebased()
        return motion, R_body_cam
    path = Path(name_or_path)
    if not path.is_file():
        raise TrajectoryError(f"{name!r} is neither a built-in trajectory ({', '.join(TRAJECTORIES)}) nor a TUM file")
    motion = BodyMotion.from_tum(path, start_s=start_s, seconds=seconds, knot_spacing_s=knot_spacing_s)
    return motion, level_camera_rotation(motion)

"""Still camera views of random synthetic rooms, for training what needs many varied images (ORB vocabularies).

Each room is built around a random loop; views are taken from random places on the loop,
looking in random level-ish directions, through the standard sensor model (lens blur, noise).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from arcoord.common.geometry import make_transform

from .camera import PinholeCamera
from .photometric import Photometry, Sensor
from .render import Renderer
from .scene import build_room

VIEWS_PER_ROOM = 40


def _look(yaw: float, pitch: float) -> np.ndarray:
    """R_world_cam of a camera with the given yaw and pitch (rad) and no roll; camera y points down."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.column_stack([right, down, forward])


def random_views(n_images: int, seed: int = 0, camera: PinholeCamera | None = None) -> Iterator[np.ndarray]:
    """``n_images`` uint8 views from ``ceil(n / VIEWS_PER_ROOM)`` random rooms, deterministic per seed."""
    camera = camera or PinholeCamera.from_fov()
    rng = np.random.default_rng(seed)
    photometry = Photometry(motion_blur=False, auto_exposure=False)
    sensor = Sensor(photometry, camera.width, camera.height, seed=seed)
    made = 0
    room = 0
    while made < n_images:
        a = rng.uniform(1.0, 3.0, 2)
        t = np.linspace(0, 2 * np.pi, 64)
        path = np.stack([a[0] * np.cos(t), a[1] * np.sin(t), np.full_like(t, rng.uniform(1.1, 1.7))], axis=1)
        scene = build_room(path, seed=int(seed * 1000 + room), n_boxes=int(rng.integers(4, 10)))
        room += 1
        with Renderer(scene, camera) as renderer:
            for _ in range(min(VIEWS_PER_ROOM, n_images - made)):
                p = path[rng.integers(len(path))] + rng.normal(0, 0.1, 3)
                R = _look(rng.uniform(-np.pi, np.pi), rng.uniform(-0.5, 0.3))
                radiance, _ = renderer.render(make_transform(R, p))
                gain = float(rng.uniform(0.7, 1.4))
                yield sensor.expose(radiance, photometry.exposure_s, 1.0, gain)
                made += 1

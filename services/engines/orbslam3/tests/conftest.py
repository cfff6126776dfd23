"""Fixtures of the ORB-SLAM3 engine tests: a small trained vocabulary, real and synthetic sequences."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from arcoord.common.datasets.euroc import CameraCalibration, EurocWriter, ImuCalibration, ImuSamples
from arcoord.common.geometry import so3_exp
from arcoord.common.vocabulary import (
    bundled_training_images,
    extract_descriptors,
    train_vocabulary,
)


@pytest.fixture(scope="session")
def training_descriptors():
    """ORB descriptors of 72 views (2 scales x 2 rotations) of scikit-image's photos, 400 per image."""
    images = bundled_training_images(scales=(0.7, 1.0), angles_deg=(0.0, 40.0))
    return extract_descriptors(images, max_per_image=400)


@pytest.fixture(scope="session")
def small_vocabulary(training_descriptors):
    descriptors, image_index = training_descriptors
    return train_vocabulary(descriptors, image_index, k=10, depth=6, seed=0)


@pytest.fixture(scope="session")
def small_vocabulary_path(small_vocabulary, tmp_path_factory) -> Path:
    return small_vocabulary.write_text(tmp_path_factory.mktemp("vocabulary") / "small_voc.txt")


def planar_texture() -> np.ndarray:
    """A 1536x1536 grayscale mosaic of nine scikit-image photos."""
    tiles = list(bundled_training_images(names=("astronaut", "coffee", "rocket", "cat", "brick", "camera",
                                                "gravel", "coins", "immunohistochemistry"), scales=(1.0,),
                                         angles_deg=(0.0,)))  # fmt: skip
    tiles = [cv2.resize(t, (512, 512), interpolation=cv2.INTER_AREA) for t in tiles]
    return np.vstack([np.hstack(tiles[r * 3 : r * 3 + 3]) for r in range(3)])


def planar_camera_pose_at(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_cam, t_world_cam) of the camera moving in front of the plane z = 2 m."""
    t = np.array([0.4 * np.sin(0.8 * t_s), 0.15 * np.sin(1.3 * t_s), 0.3 * np.sin(0.5 * t_s)])
    R = so3_exp(np.array([0.05 * np.sin(0.7 * t_s), 0.08 * np.sin(0.9 * t_s), 0.03 * t_s]))
    return R, t


def write_planar_texture_sequence(root: Path, n_frames: int = 60, rate_hz: float = 20.0) -> Path:
    """A EuRoC folder of a pinhole camera translating and turning in front of a textured plane.

    Each frame is an exact homography render of the plane; the IMU file holds placeholder samples.
    """
    width, height, f = 640, 480, 400.0
    camera = CameraCalibration(width, height, f, f, (width - 1) / 2, (height - 1) / 2, rate_hz=rate_hz)
    texture = planar_texture()
    px_per_m = texture.shape[0] / 3.0  # the texture spans 3 m
    S_inv = np.linalg.inv(np.array([[px_per_m, 0, 768.0], [0, px_per_m, 768.0], [0, 0, 1.0]]))
    A = np.diag([1.0, 1.0, 2.0])  # plane z = 2 m, texture coordinates (x, y, 1)
    stamps = 1_000_000_000_000 + np.arange(n_frames, dtype=np.int64) * int(round(1e9 / rate_hz))
    with EurocWriter(root, camera, ImuCalibration()) as writer:
        for i, stamp in enumerate(stamps):
            R, t = planar_camera_pose_at(i / rate_hz)
            H = camera.K @ R.T @ (A - np.outer(t, [0.0, 0.0, 1.0])) @ S_inv
            writer.write_frame(stamp, cv2.warpPerspective(texture, H, (width, height), borderValue=128))
        writer.write_imu(ImuSamples(stamps, np.zeros((n_frames, 3)), np.tile([0.0, 0.0, 9.81], (n_frames, 1))))
    return root


@pytest.fixture
def planar_texture_sequence(tmp_path) -> Path:
    """60 frames (3 s at 20 Hz) of ``write_planar_texture_sequence`` in a temporary folder."""
    return write_planar_texture_sequence(tmp_path / "planar", n_frames=60)


@pytest.fixture
def planar_camera_pose():
    """The true (R_world_cam, t_world_cam) of the planar sequence as a function of time in seconds."""
    return planar_camera_pose_at

"""Fixtures of the direct engine tests: the shared walk read, its ground-truth camera poses, the engine's run."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def walk(rendered_walk):
    from arcoord.common.datasets.euroc import read_euroc

    return read_euroc(rendered_walk)


@pytest.fixture(scope="session")
def camera_poses(walk):
    """T_world_cam (N, 4, 4) of every frame of the walk, from its ground truth."""
    from arcoord.common.geometry import make_transform, rotation_from_quat_wxyz

    gt = walk.groundtruth.trajectory
    T_body_cam = walk.camera.T_body_cam
    poses = []
    for stamp in walk.frame_stamps_ns:
        j = int(np.argmin(np.abs(gt.stamps_ns - stamp)))
        poses.append(make_transform(rotation_from_quat_wxyz(gt.quats_wxyz[j]), gt.positions_m[j]) @ T_body_cam)
    return np.array(poses)


@pytest.fixture(scope="session")
def walk_run(walk):
    """The direct engine's offline run over the rendered walk: (sequence, OfflineRun).

    The walk is 8 s and its scale is found at about 3 s: the default 1.5 s of settling (``metric_settled_s``)
    would leave it under 2 s metric, so 0.5 s here (the settling itself is tested on its own).
    """
    from arcoord.common.calibration import DeviceCalibration
    from arcoord.engines.direct.engine import DirectEngine
    from arcoord.engines.offline import run_offline

    engine = DirectEngine("direct", DeviceCalibration.of_sequence(walk), metric_settled_s=0.5)
    return walk, run_offline(engine, walk)

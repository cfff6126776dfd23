"""The visual-inertial scale alignment on the walk's true camera path shrunk to an unknown scale, with its real IMU."""

from __future__ import annotations

import os

import numpy as np
import pytest

from arcoord.common.errors import EngineError
from arcoord.engines.direct.scale import ScaleSample, align_scale
from arcoord.engines.vio.imu import ImuBuffer, bias_of, preintegration_params

MAP_PER_METRE = 0.4  # the map's scale: 1 m is 0.4 map units


def _window(walk, camera_poses, first: int, last: int, every: int = 3):
    shift_ns = int(round(walk.imu_calibration.timeshift_cam_imu_s * 1e9))
    imu = ImuBuffer(60.0)
    imu.append(walk.imu)
    params = preintegration_params(walk.imu_calibration)
    frames = list(range(first, last, every))
    stamps = [int(walk.frame_stamps_ns[i]) + shift_ns for i in frames]
    samples = [ScaleSample(t, camera_poses[i][:3, :3], camera_poses[i][:3, 3] * MAP_PER_METRE)
               for t, i in zip(stamps, frames)]  # fmt: skip
    zero = bias_of(np.zeros(3), np.zeros(3))
    pims = [imu.preintegrate(params, zero, a, b) for a, b in zip(stamps[:-1], stamps[1:])]
    return samples, pims


def test_the_scale_and_gravity_are_recovered(walk, camera_poses):
    samples, pims = _window(walk, camera_poses, 30, 150)  # 4 s
    est = align_scale(samples, pims, walk.camera.T_body_cam)
    assert abs(est.scale * MAP_PER_METRE - 1.0) < 0.02
    assert abs(est.gravity_norm_free - 9.81) < 0.3
    assert np.degrees(np.arccos(-est.gravity_map[2] / np.linalg.norm(est.gravity_map))) < 2.0  # the world's z is up
    # the reported sigma is a-posteriori (scaled by the residuals), so conservative: 10.6 % here for a 0.7 % error
    assert abs(est.scale * MAP_PER_METRE - 1.0) < est.sigma * MAP_PER_METRE < 0.15 and est.rms_accel_m_s2 > 0.2
    # with gravity known, a later window is held at |g| and gives the same scale
    later = align_scale(*_window(walk, camera_poses, 90, 210), walk.camera.T_body_cam, gravity_map=est.gravity_map)
    assert abs(later.scale * MAP_PER_METRE - 1.0) < 0.02


def test_too_short_a_window_is_an_error(walk, camera_poses):
    samples, pims = _window(walk, camera_poses, 30, 39)
    with pytest.raises(EngineError, match="needs >= 4 samples"):
        align_scale(samples, pims, walk.camera.T_body_cam)


def test_the_solve_runs_on_one_blas_thread(walk, camera_poses, monkeypatch):
    """OpenBLAS's threads beside the engine's numba ones made each Cholesky 100x slower: the solve takes one."""
    from threadpoolctl import threadpool_info

    from arcoord.engines.direct import scale

    threads = []
    # numpy's and scipy's BLAS (OpenCV's, when loaded first, too; torch's OpenMP is not limited, nor asked to be)
    ours = {i["filepath"] for i in scale._BLAS.info() if i["user_api"] == "blas"}
    assert len(ours) >= 1

    def recording(*args, **kwargs):
        threads.extend(i["num_threads"] for i in threadpool_info() if i["filepath"] in ours)
        return cho_factor(*args, **kwargs)

    cho_factor = scale.cho_factor
    monkeypatch.setattr(scale, "cho_factor", recording)
    est = align_scale(*_window(walk, camera_poses, 30, 150), walk.camera.T_body_cam)
    assert abs(est.scale * MAP_PER_METRE - 1.0) < 0.02
    assert threads and set(threads) == {1}
    after = [i["num_threads"] for i in threadpool_info() if i["filepath"] in ours]  # and only the solve
    assert max(after) > 1 or len(os.sched_getaffinity(0)) == 1

"""The selector's training data: engine tracks cached and read back, rows replayed frame by frame, targets."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from arcoord.common.trajectory import Trajectory
from arcoord.engines.base import EngineHealth, EngineOutput
from arcoord.selector.dataset import EngineTrack, sequence_rows, sequence_targets
from arcoord.selector.features import FeatureSchema
from arcoord.selector.model import ModelError

N = 40
STAMPS = 1_000_000_000 + np.arange(N, dtype=np.int64) * 33_333_333


def poses(scale: float = 1.0) -> np.ndarray:
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, 0, 3] = 0.03 * np.arange(N) * scale
    return T


def outputs(lost_at: int = 25) -> list[EngineOutput]:
    out = [EngineOutput(False, None, "INITIALIZING")] * 5
    for i in range(5, N):
        state = "LOST" if i == lost_at else "TRACKING"
        T = poses()[i]
        out.append(EngineOutput(True, T, state, map_epoch=1, metric=True,
                                health=EngineHealth(tracked_features=200, inliers=160, residual_px=0.9)))  # fmt: skip
    return out


def test_a_track_from_engine_outputs_is_cached_and_read_back(tmp_path):
    track = EngineTrack.from_outputs("vio", STAMPS, outputs(), np.full(N, 5.0))
    assert not track.valid[:5].any() and track.valid[5:].all() and track.metric[5:].all()
    assert track.states[25] == "LOST" and track.inliers[10] == 160 and np.isnan(track.T_local_body[0]).all()
    track.save(tmp_path / "vio.npz")
    back = EngineTrack.load(tmp_path / "vio.npz")
    assert back.engine == "vio"
    np.testing.assert_array_equal(back.T_local_body, track.T_local_body)
    np.testing.assert_array_equal(back.states, track.states)
    assert back.sample(25).state == "LOST" and back.sample(10).tracked_features == 200
    (tmp_path / "bad.npz").write_bytes(b"junk")
    with pytest.raises(ModelError, match="cannot read"):
        EngineTrack.load(tmp_path / "bad.npz")
    with pytest.raises(ModelError, match="rows"):
        rest = [f.name for f in fields(EngineTrack)][3:]  # after engine, stamps_ns, valid
        EngineTrack("vio", STAMPS, track.valid[:-1], *(getattr(track, f) for f in rest))


def test_rows_replay_the_imu_up_to_each_frame_and_each_engines_answer():
    schema = FeatureSchema(("vio", "direct"))
    tracks = {"vio": EngineTrack.from_outputs("vio", STAMPS, outputs(), np.full(N, 5.0)),
              "direct": EngineTrack.from_outputs("direct", STAMPS, outputs(lost_at=30), np.full(N, 8.0))}  # fmt: skip
    imu_t = 1_000_000_000 + np.arange(0, N * 7, dtype=np.int64) * 5_000_000
    gyro = np.zeros((len(imu_t), 3))
    gyro[imu_t > STAMPS[20], 2] = 1.0  # a turn begins after frame 20
    accel = np.tile([0.0, 0.0, 9.81], (len(imu_t), 1))
    rows = sequence_rows(schema, STAMPS, np.full(N, 300.0), imu_t, gyro, accel, tracks)
    named = {name: rows[:, k] for k, name in enumerate(schema.names)}
    assert (named["gyro_norm_mean_rad_s"][:21] == 0).all() and named["gyro_norm_mean_rad_s"][21] > 0
    assert named["vio.lost"][25] == 1 and named["direct.lost"][25] == 0 and named["direct.lost"][30] == 1
    assert (named["vio.present"][:5] == 1).all() and named["vio.initializing"][0] == 1
    assert named["direct.processing_ms"][10] == 8.0
    shifted = {**tracks, "direct": EngineTrack.from_outputs("direct", STAMPS + 1, outputs(), np.zeros(N))}
    with pytest.raises(ModelError, match="other frames"):
        sequence_rows(schema, STAMPS, np.zeros(N), imu_t, gyro, accel, shifted)
    with pytest.raises(ModelError, match="no track"):
        sequence_rows(schema, STAMPS, np.zeros(N), imu_t, gyro, accel, {"vio": tracks["vio"]})


def test_targets_score_each_engine_on_its_next_frames():
    gt = Trajectory.from_poses(STAMPS, poses())
    good = EngineTrack.from_outputs("vio", STAMPS, outputs(), np.zeros(N))
    long_outputs = [EngineOutput(o.pose_valid, None if o.T_local_body is None else o.T_local_body.copy(), o.state,
                                 o.map_epoch, o.metric, o.health) for o in outputs()]  # fmt: skip
    for o in long_outputs:
        if o.T_local_body is not None:
            o.T_local_body[0, 3] *= 1.2
    long = EngineTrack.from_outputs("direct", STAMPS, long_outputs, np.zeros(N))
    y = sequence_targets(gt, {"vio": good, "direct": long}, ("vio", "direct"), horizon=10)
    assert y.shape == (N, 2)
    scored = np.isfinite(y[:, 0])
    assert not scored[:5].any() and scored[5 : N - 10].all() and not scored[N - 10 :].any()
    np.testing.assert_allclose(y[scored, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(y[scored, 1], 0.2 * 0.3, rtol=1e-9)  # 20 % of 10 frames x 3 cm

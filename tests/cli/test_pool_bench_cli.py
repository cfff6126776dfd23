"""``arcoord bench pool``'s scoring: the first pose and the first valid pose on the device's clock, and its plot."""

from __future__ import annotations

from pathlib import Path

from arcoord.cli.pool_bench import KEYS, MODES, SCENARIOS, _plot, _summary, first_pose_times
from arcoord.common.pb import bus_pb2
from arcoord.device.simulator.streamer import FrameRecord


def frame(seq: int, arrival_ns: int | None, valid: bool = False) -> FrameRecord:
    record = FrameRecord(seq, seq, seq, seq, seq, 100, seq == 0, 10)
    if arrival_ns is not None:
        record.pose, record.pose_arrival_ns = bus_pb2.SelectedPose(pose_valid=valid), arrival_ns
    return record


def test_first_pose_times_count_from_registration_and_tell_valid_poses_apart():
    registered_ns = 1_000_000_000
    frames = [frame(0, None), frame(1, 3_500_000_000), frame(2, 3_200_000_000), frame(3, 4_000_000_000, valid=True),
              frame(4, 5_000_000_000, valid=True)]  # fmt: skip
    assert first_pose_times(frames, registered_ns) == (2.2, 3.0)  # the earliest arrival, not the first frame's
    assert first_pose_times([frame(0, 2_000_000_000)], registered_ns) == (1.0, None)
    assert first_pose_times([frame(0, None)], registered_ns) == (None, None)


def test_the_summary_leaves_out_devices_without_a_pose_and_the_plot_is_written(tmp_path: Path):
    runs = [{"register_to_serving_s": s, "register_to_first_pose_s": p, "register_to_first_valid_pose_s": v}
            for s, p, v in ((1.0, 1.2, None), (2.0, 2.2, 3.0), (3.0, None, None))]  # fmt: skip
    summary = _summary(runs)
    assert summary["register_to_serving_s"] == {"p50": 2.0, "min": 1.0, "max": 3.0, "n": 3}
    assert summary["register_to_first_pose_s"]["n"] == 2 and summary["register_to_first_pose_s"]["p50"] == 1.7
    assert summary["register_to_first_valid_pose_s"] == {"p50": 3.0, "min": 3.0, "max": 3.0, "n": 1}
    assert set(summary) == {key for key, _ in KEYS}
    modes = {mode: {"scenarios": {s: {"devices": runs, "summary": summary} for s in SCENARIOS}} for mode in MODES}
    _plot(modes, tmp_path / "pool.png", "none")
    assert (tmp_path / "pool.png").stat().st_size > 10_000

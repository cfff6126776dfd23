"""A native crash inside one engine takes down only that engine's process; it comes back with a new epoch.

Everything is real: the local stack, the per-device services as processes the orchestrator starts,
H.264 through PyAV, ORB-SLAM3 through pyorbslam3 and the vio engine on gtsam. While a phone streams a
rendered walk to both, the ORB-SLAM3 process gets SIGSEGV (what a segfault inside it delivers). The orchestrator
must restart it; it must report INITIALIZING and then TRACKING again, under a map epoch of its new
generation; the other engine and the phone's stream must go on.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from arcoord.cli.accuracy import PoseCollector
from arcoord.common.bus import client_settings, open_session
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.pb import bus_pb2
from arcoord.device.simulator.streamer import stream_sequence
from arcoord.engines.runtime import EPOCHS_PER_GENERATION
from arcoord.orchestrator.stack import LocalStack

VICTIM, SURVIVOR = "orbslam3-mono", "vio"
KILL_AFTER_FRAME = 45  # the victim is killed once it tracked, from 1.5 s into the walk on


def _state(pose) -> str:
    return bus_pb2.TrackingState.Name(pose.state).removeprefix("TRACKING_STATE_")


def test_an_engine_that_segfaults_is_restarted_and_the_rest_goes_on(walk, orb_vocabulary, tmp_path):
    calibration = DeviceCalibration.of_sequence(walk)
    with LocalStack(vocabulary=orb_vocabulary, run_dir=tmp_path / "stack") as stack:
        # the restarts counter is this process's, which earlier tests' stacks (with lab/phone1 too) counted in
        metrics_before = httpx.get(f"http://127.0.0.1:{stack.api_port}/metrics", timeout=5).text
        reply = stack.register("lab", "phone1", calibration, engines=f"{VICTIM},{SURVIVOR}")
        pids = {s["name"]: s["pid"] for s in reply["services"]}
        victim_pid = pids[f"engine:{VICTIM}"]
        with open_session(client_settings(stack.router)) as session:
            collector = PoseCollector(session, "lab", "phone1", [VICTIM, SURVIVOR])
            killed = threading.Event()
            killed_at = []

            def after_frame(frame_seq: int) -> None:
                tracked = collector.valid_poses(VICTIM) > 0
                if not killed.is_set() and frame_seq >= KILL_AFTER_FRAME and tracked:
                    os.kill(victim_pid, signal.SIGSEGV)
                    killed_at.append(frame_seq)
                    killed.set()

            result = stream_sequence(reply, walk, after_frame=after_frame, pose_timeout_s=3.0)
            time.sleep(0.5)
            collector.close()
        with stack.client() as client:
            detail = client.get("/v1/devices/lab/phone1").json()
        metrics = httpx.get(f"http://127.0.0.1:{stack.api_port}/metrics", timeout=5).text
        stack.unregister("lab", "phone1")

    assert killed.is_set(), "the victim never tracked"
    (kill_frame,) = killed_at
    assert kill_frame < 150, "the victim tracked too late to see it restart within the walk"
    victim = collector.poses[VICTIM]
    survivor = collector.poses[SURVIVOR]
    before = sorted(s for s, p in victim.items() if p.map_epoch < EPOCHS_PER_GENERATION)
    after = sorted(s for s, p in victim.items() if p.map_epoch >= EPOCHS_PER_GENERATION)
    assert before and before[-1] <= kill_frame + 2  # the old process answered until it died
    assert any(victim[s].pose_valid for s in before)
    # the new process (generation 1): INITIALIZING first, then TRACKING, in epochs of its generation
    assert after, "the restarted engine published nothing"
    states = [_state(victim[s]) for s in after]
    assert states[0] == "INITIALIZING" and not victim[after[0]].pose_valid
    assert "TRACKING" in states, states
    first_tracking = after[states.index("TRACKING")]
    assert EPOCHS_PER_GENERATION <= victim[first_tracking].map_epoch < 2 * EPOCHS_PER_GENERATION
    # while the victim was down, the other engine went on: no gap of more than a second in the frames it answered
    # (two engines on two cores drop frames, latest-frame-wins); nor did the phone's stream of poses
    outage = (kill_frame, after[0])
    for who, frames in ((SURVIVOR, sorted(survivor)), ("the phone", [f.frame_seq for f in result.frames if f.pose])):
        inside = np.array([f for f in frames if outage[0] <= f <= outage[1]])
        assert inside.size, f"{who}: nothing during the outage {outage}"
        gaps = np.diff(np.concatenate([[outage[0]], inside, [outage[1]]]))
        assert gaps.max() <= 30, f"{who}: {gaps.max()} frames without a pose during the outage {outage}"
    # the orchestrator says so: one restart, serving again, counted
    (engine,) = [s for s in detail["services"] if s["name"] == f"engine:{VICTIM}"]
    assert engine["restarts"] == 1 and engine["state"] == "serving" and engine["pid"] != victim_pid

    def restarts_of(text: str) -> dict[str, float]:
        return {
            s.labels["service"]: s.value
            for family in text_string_to_metric_families(text)
            for s in family.samples
            if s.name == "arcoord_orchestrator_service_restarts_total" and s.labels.get("device") == "phone1"
        }

    before_run = restarts_of(metrics_before)
    restarts = {k: v - before_run.get(k, 0.0) for k, v in restarts_of(metrics).items() if v != before_run.get(k, 0.0)}
    assert restarts == {f"engine:{VICTIM}": 1.0}

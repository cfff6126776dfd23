"""A native crash inside one engine takes down only that engine's process; it comes back with a new epoch.

Everything is real: the local stack, the per-device services as processes the orchestrator starts,
H.264 through PyAV, ORB-SLAM3 through pyorbslam3. While a phone streams a rendered walk to two
engines, one engine process gets SIGSEGV (what a segfault inside ORB-SLAM3 delivers). The orchestrator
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

VICTIM, SURVIVOR = "orbslam3-mono", "orbslam3-mono-inertial"
KILL_AT_FRAME = 60  # 2 s into the walk


def _state(pose) -> str:
    return bus_pb2.TrackingState.Name(pose.state).removeprefix("TRACKING_STATE_")


def test_an_engine_that_segfaults_is_restarted_and_the_rest_goes_on(walk, orb_vocabulary, tmp_path):
    calibration = DeviceCalibration.of_sequence(walk)
    with LocalStack(vocabulary=orb_vocabulary, run_dir=tmp_path / "stack") as stack:
        reply = stack.register("lab", "phone1", calibration, engines=f"{VICTIM},{SURVIVOR}")
        pids = {s["name"]: s["pid"] for s in reply["services"]}
        victim_pid = pids[f"engine:{VICTIM}"]
        with open_session(client_settings(stack.router)) as session:
            collector = PoseCollector(session, "lab", "phone1", [VICTIM, SURVIVOR])
            killed = threading.Event()

            def after_frame(frame_seq: int) -> None:
                if frame_seq == KILL_AT_FRAME:
                    os.kill(victim_pid, signal.SIGSEGV)
                    killed.set()

            result = stream_sequence(reply, walk, after_frame=after_frame, pose_timeout_s=3.0)
            time.sleep(0.5)
            collector.close()
        with stack.client() as client:
            detail = client.get("/v1/devices/lab/phone1").json()
        metrics = httpx.get(f"http://127.0.0.1:{stack.api_port}/metrics", timeout=5).text
        stack.unregister("lab", "phone1")

    assert killed.is_set()
    victim = collector.poses[VICTIM]
    survivor = collector.poses[SURVIVOR]
    before = sorted(s for s, p in victim.items() if p.map_epoch < EPOCHS_PER_GENERATION)
    after = sorted(s for s, p in victim.items() if p.map_epoch >= EPOCHS_PER_GENERATION)
    assert before and before[-1] <= KILL_AT_FRAME + 2  # the old process answered until it died
    assert any(victim[s].pose_valid for s in before)
    # the new process (generation 1): INITIALIZING first, then TRACKING, in epochs of its generation
    assert after, "the restarted engine published nothing"
    states = [_state(victim[s]) for s in after]
    assert states[0] == "INITIALIZING" and not victim[after[0]].pose_valid
    assert "TRACKING" in states, states
    first_tracking = after[states.index("TRACKING")]
    assert EPOCHS_PER_GENERATION <= victim[first_tracking].map_epoch < 2 * EPOCHS_PER_GENERATION
    # the other engine never stopped: no gap of more than a second in the frames it answered
    answered = np.array(sorted(survivor))
    assert answered[0] < KILL_AT_FRAME and answered[-1] > after[0]
    assert np.max(np.diff(answered)) <= 30, np.diff(answered).max()
    # nor did the phone's stream: poses kept coming back, before, during and after the restart (two engines
    # on two cores drop frames, latest-frame-wins: the phone gets a pose for the frames its engine took)
    got = np.array([f.frame_seq for f in result.frames if f.pose is not None])
    assert got[0] < KILL_AT_FRAME and got[-1] > after[0] and np.max(np.diff(got)) <= 30, np.diff(got).max()
    # the orchestrator says so: one restart, serving again, counted
    (engine,) = [s for s in detail["services"] if s["name"] == f"engine:{VICTIM}"]
    assert engine["restarts"] == 1 and engine["state"] == "serving" and engine["pid"] != victim_pid
    restarts = {
        s.labels["service"]: s.value
        for family in text_string_to_metric_families(metrics)
        for s in family.samples
        if s.name == "arcoord_orchestrator_service_restarts_total" and s.labels.get("device") == "phone1"
    }
    assert restarts == {f"engine:{VICTIM}": 1.0}

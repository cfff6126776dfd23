"""Faults during a live stream, as two phones see them: every part of the path goes down and comes back.

Everything is real: the local stack (in-process Zenoh router, the gateway as its own process, the orchestrator
API), the per-device services as processes the orchestrator starts and restarts, H.264 through PyAV, the vio
engine on gtsam, UDP and WebSocket on loopback. Two phones stream a rendered walk (over and over) at 10 FPS:
two at 30 FPS saturate these two cores. One after another: the gateway restarts (SIGTERM: its devices are told
1012), crashes (SIGKILL; captured datagrams are replayed at its successor) and hangs (SIGSTOP: the phones hear
nothing and reconnect); the router closes and opens again; phone1's decoder, engine and selector and the space's
global map are SIGKILLed, and the orchestrator starts them again. Each fault is measured as the phones see it:
the longest gap between returned poses, and the time from the service's return to the first pose after it.
The module runs the scenario once; each test checks one part of what it recorded.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass, field

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from arcoord.common import wire
from arcoord.common.calibration import DeviceCalibration
from arcoord.device.sdk.client import DeviceClient, ReceivedPose
from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder
from arcoord.gateway.testing import UdpTap
from arcoord.orchestrator.stack import LocalStack

log = logging.getLogger(__name__)
pytestmark = pytest.mark.slow

RATE_HZ = 10.0
WARM_UP_S = 2.0  # poses flowing to both phones before the first fault
SETTLE_S = 1.0  # after a fault's first pose: the stream steady again before the next fault
RETURN_TIMEOUT_S = 30.0  # a service not back within this fails the scenario
HANG_S = 4.0  # the gateway stopped (SIGSTOP) this long: over the SDK's 3 s of silence
# Generous bounds for a loaded 2-core CI machine; the target is poses back within 2 s of the return.
FIRST_POSE_BOUND_S = 6.0
PHONES = ("phone1", "phone2")


class Phone:
    """A simulated phone streaming the walk in a loop at ``RATE_HZ``: frame k is the walk's frame 3k (mod its
    length), captured now, with the IMU of its span moved to now; an IDR every second and on request."""

    def __init__(self, name: str, reply: dict, walk):
        self.name, self.walk = name, walk
        self.poses: list[tuple[float, int, str, str]] = []  # (arrival, frame_seq, space, device)
        self.lock = threading.Lock()
        camera = walk.camera
        self.encoder = H264Encoder(EncoderSettings(width=camera.width, height=camera.height, rate_hz=RATE_HZ,
                                                   keyint=round(RATE_HZ)))  # fmt: skip
        stream = {"width": camera.width, "height": camera.height, "rate_hz": RATE_HZ}
        self.client = DeviceClient(reply, on_pose=self.on_pose, stream=stream,
                                   on_keyframe_request=lambda _reason: self.encoder.force_keyframe())  # fmt: skip

    def on_pose(self, received: ReceivedPose) -> None:
        header = received.selected_pose.header
        with self.lock:
            self.poses.append((time.monotonic(), received.frame_seq, header.space, header.device))

    def arrivals(self) -> np.ndarray:
        with self.lock:
            return np.array([p[0] for p in self.poses])

    def stream(self, stop: threading.Event) -> None:
        walk, stamps = self.walk, self.walk.frame_stamps_ns
        step = max(1, round(walk.camera.rate_hz / RATE_HZ))
        started, frame_seq = time.monotonic(), 0
        while not stop.is_set():
            index = (frame_seq * step) % len(walk)
            capture_ns = self.client.clock.now_ns()
            samples = None
            if index:
                imu = walk.imu_between(int(stamps[index - step]), int(stamps[index]))
                shift = capture_ns - int(stamps[index])
                samples = wire.imu_array(np.asarray(imu.stamps_ns, np.int64) + shift, imu.gyro_rad_s, imu.accel_m_s2)
            encoded = self.encoder.encode(walk.image(index))
            self.client.send_frame(frame_seq, capture_ns, encoded.access_unit, encoded.keyframe, samples,
                                   self.client.clock.now_ns())  # fmt: skip
            frame_seq += 1
            delay = started + frame_seq / RATE_HZ - time.monotonic()
            if delay > 0:
                stop.wait(delay)

    def close(self) -> None:
        self.client.close()
        self.encoder.close()


@dataclass
class Fault:
    name: str
    down_at: float  # when it was killed (monotonic)
    back_at: float = 0.0  # when the service answered again
    first_pose_s: dict = field(default_factory=dict)  # phone -> from back_at to its first pose after it
    longest_gap_s: dict = field(default_factory=dict)  # phone -> the longest gap between poses around the fault

    def figures(self) -> dict:
        return {"fault": self.name, "outage_s": round(self.back_at - self.down_at, 2),
                "first_pose_after_return_s": {k: round(v, 2) for k, v in self.first_pose_s.items()},
                "longest_pose_gap_s": {k: round(v, 2) for k, v in self.longest_gap_s.items()}}  # fmt: skip


def _counters(port: int) -> dict[tuple, float]:
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}  # fmt: skip


def _rejected(counters: dict, reason: str) -> float:
    return sum(v for (n, labels), v in counters.items()
               if n == "arcoord_gateway_datagrams_rejected_total" and ("reason", reason) in labels)  # fmt: skip


def _wait(condition, timeout_s: float, what: str) -> float:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not within {timeout_s:.0f} s")
        time.sleep(0.05)
    return time.monotonic()


def _service(stack: LocalStack, name: str) -> dict:
    """A service of phone1 (or the space's global map) as the orchestrator's API reports it."""
    with stack.client(timeout_s=5.0) as client:
        if name == "globalmap":
            return client.get("/v1/spaces/lab").json()["globalmap"]
        (service,) = [s for s in client.get("/v1/devices/lab/phone1").json()["services"] if s["name"] == name]
        return service


def _replay(datagrams: list[bytes], udp_port: int) -> tuple[int, int]:
    """Send captured datagrams from another address; (datagrams sent, datagrams that came back to it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        sock.settimeout(0.05)
        for data in datagrams:
            sock.sendto(data, ("127.0.0.1", udp_port))
        back, deadline = 0, time.monotonic() + 1.0
        while time.monotonic() < deadline:  # a pose for the replayer: the session's address moved to it
            try:
                sock.recv(2048)
                back += 1
            except TimeoutError:
                pass
    return len(datagrams), back


@pytest.fixture(scope="module")
def scenario(walk, tmp_path_factory):
    """Run every fault once, in order, during one live stream of two phones; what they saw."""
    calibration = DeviceCalibration.of_sequence(walk)
    run_dir = tmp_path_factory.mktemp("faults")
    faults: list[Fault] = []
    replay: dict = {}
    with LocalStack(run_dir=run_dir / "stack", gateway_metrics_port=0) as stack:
        replies = {name: stack.register("lab", name, calibration, engines="vio", rate_hz=RATE_HZ) for name in PHONES}
        tap = UdpTap(("127.0.0.1", stack.udp_port))
        phones = {name: Phone(name, tap.registration(replies[name]) if name == "phone1" else replies[name], walk)
                  for name in PHONES}  # fmt: skip
        for phone in phones.values():
            phone.client.connect()
        stop = threading.Event()
        streams = [threading.Thread(target=p.stream, args=(stop,), daemon=True) for p in phones.values()]
        for thread in streams:
            thread.start()

        def poses_after(t: float, name: str) -> bool:
            return bool((phones[name].arrivals() > t).any())

        def run(name: str, down, up) -> Fault:
            _wait(lambda: all(poses_after(time.monotonic() - 0.5, n) for n in PHONES), RETURN_TIMEOUT_S,
                  f"before {name}: poses to both phones")  # fmt: skip
            fault = Fault(name, time.monotonic())
            down()
            fault.back_at = up()
            for n in PHONES:
                _wait(lambda n=n: poses_after(fault.back_at, n), RETURN_TIMEOUT_S, f"{name}: a pose to {n}")
            time.sleep(SETTLE_S)
            for n in PHONES:
                arrivals = phones[n].arrivals()
                fault.first_pose_s[n] = float(arrivals[arrivals > fault.back_at].min() - fault.back_at)
                window = arrivals[(arrivals >= fault.down_at - 1.0) & (arrivals <= time.monotonic())]
                fault.longest_gap_s[n] = float(np.diff(window).max()) if len(window) > 1 else float("inf")
            faults.append(fault)
            log.warning("fault %s", json.dumps(fault.figures()))
            return fault

        def healthy() -> bool:
            try:
                return httpx.get(f"{stack.gateway_url}/healthz", timeout=0.5).status_code == 200
            except httpx.HTTPError:
                return False

        def gateway_back() -> float:
            stack.start_gateway()
            return time.monotonic()

        def hang() -> None:
            stack.gateway.send_signal(signal.SIGSTOP)
            time.sleep(HANG_S)

        def resume() -> float:
            stack.gateway.send_signal(signal.SIGCONT)
            return _wait(healthy, 10.0, "the gateway answering")

        def router_down() -> None:
            stack.stop_router()
            time.sleep(1.0)

        def router_up() -> float:
            stack.start_router()
            return time.monotonic()

        def restarted(name: str, pid: int) -> float:
            def serving() -> bool:
                s = _service(stack, name)
                return s["pid"] != pid and s["state"] == "serving"

            return _wait(serving, RETURN_TIMEOUT_S, f"{name} serving again")

        def kill(name: str):
            pid = _service(stack, name)["pid"]
            return (lambda: os.kill(pid, signal.SIGKILL)), (lambda: restarted(name, pid))

        try:
            time.sleep(WARM_UP_S)
            run("gateway restart (SIGTERM, 1012)", lambda: stack.stop_gateway(signal.SIGTERM), gateway_back)
            run("gateway crash (SIGKILL)", lambda: stack.stop_gateway(signal.SIGKILL), gateway_back)
            # a captured stream replayed at the restarted gateway: its newest datagrams, and its first
            captured = tap.uplink()
            before = _counters(stack.gateway_metrics_port)
            replay["sent"], replay["returned"] = _replay(captured[-400:] + captured[:50], stack.udp_port)
            replay["replayed_at"] = time.monotonic()
            time.sleep(1.0)
            after = _counters(stack.gateway_metrics_port)
            replay["rejected"] = {r: _rejected(after, r) - _rejected(before, r)
                                  for r in ("bad_mac", "replayed", "too_old", "unknown_session")}  # fmt: skip
            log.warning("replay %s", json.dumps({k: v for k, v in replay.items() if k != "replayed_at"}))
            run("gateway hang (SIGSTOP 4 s)", hang, resume)
            run("router", router_down, router_up)
            for name in ("decoder", "engine:vio", "selector", "globalmap"):
                run(name, *kill(name))
        finally:
            stop.set()
            for thread in streams:
                thread.join(5.0)
            stats = {n: p.client.stats for n, p in phones.items()}
            close_codes = {n: p.client.close_code for n, p in phones.items()}
            for phone in phones.values():
                phone.close()
            tap.close()
    yield {"faults": {f.name: f for f in faults}, "phones": phones, "replay": replay, "stats": stats,
           "close_codes": close_codes}  # fmt: skip


FAULTS = ("gateway restart (SIGTERM, 1012)", "gateway crash (SIGKILL)", "gateway hang (SIGSTOP 4 s)", "router",
          "decoder", "engine:vio", "selector", "globalmap")  # fmt: skip


@pytest.mark.parametrize("name", FAULTS)
def test_poses_come_back_after_the_fault(scenario, name):
    fault = scenario["faults"][name]
    outage_s = fault.back_at - fault.down_at
    for phone in PHONES:
        assert fault.first_pose_s[phone] < FIRST_POSE_BOUND_S, fault.figures()
        assert fault.longest_gap_s[phone] < outage_s + FIRST_POSE_BOUND_S, fault.figures()


def test_no_phone_ever_gets_another_phones_pose(scenario):
    for name, phone in scenario["phones"].items():
        assert phone.poses and {(space, device) for _, _, space, device in phone.poses} == {("lab", name)}


def test_the_session_survives_every_fault(scenario):
    assert scenario["close_codes"] == {name: None for name in PHONES}
    for name in PHONES:  # the gateway's restart, crash and hang: one reconnect each (the router's loss: maybe one)
        assert 3 <= scenario["stats"][name].reconnects <= 4, scenario["stats"][name]


def test_no_replayed_datagram_is_accepted_by_the_restarted_gateway(scenario):
    replay = scenario["replay"]
    assert replay["sent"] >= 400
    assert replay["returned"] == 0  # no pose went to the replayer: the session's address never moved to it
    assert sum(replay["rejected"].values()) >= replay["sent"], replay  # every one refused, and counted
    arrivals = scenario["phones"]["phone1"].arrivals()
    assert (arrivals > replay["replayed_at"] + 0.5).sum() >= 5  # and phone1's poses went on coming to phone1

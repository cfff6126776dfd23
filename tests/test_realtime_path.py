"""The real-time path end to end: simulated phone -> gateway -> decoder -> ORB-SLAM3 -> selector -> phone.

Everything is real: the local stack (in-process Zenoh router, the gateway as its own process, the
orchestrator API), the per-device services as processes the orchestrator starts, H.264 through PyAV,
ORB-SLAM3 through pyorbslam3, UDP and WebSocket on loopback. While one phone streams a rendered walk,
a second registered device and an unauthenticated sender throw bad input at the gateway (random
bytes, a wrong MAC, replays, a garbage access unit): the first phone's stream must not notice.
"""

from __future__ import annotations

import base64
import os
import socket
import threading
import time

import httpx
import numpy as np
import psutil
import pytest
from prometheus_client.parser import text_string_to_metric_families

from arcoord.common import wire
from arcoord.common.auth import connection_key
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.metrics import evaluate
from arcoord.common.stages import STAGES, stage_durations_ms
from arcoord.device.sdk.client import DeviceClient, DeviceClock
from arcoord.device.sdk.encoder import H264Encoder
from arcoord.device.simulator.streamer import stream_sequence
from arcoord.orchestrator.stack import LocalStack


def _gateway_counters(port: int) -> dict[tuple[str, tuple], float]:
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
    out = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def _counter(counters, name: str, **labels) -> float:
    want = set(labels.items())
    return sum(v for (n, lab), v in counters.items() if n == name and want <= set(lab))


def _service_value(device_detail: dict, service: str, metric: str) -> float:
    """A metric of one of a device's services, from its gRPC Stats as the orchestrator's API reports them."""
    (detail,) = [s for s in device_detail["services"] if s["name"] == service]
    return sum(v for k, v in detail["stats"]["values"].items() if k.split("{")[0] == metric)


def _attack(reply: dict, welcome: dict, udp_port: int, stop: threading.Event, sent: dict) -> None:
    """Bad datagrams at the gateway until ``stop``: random bytes, a wrong tag, a replayed valid one."""
    rng = np.random.default_rng(0)
    sid = int(reply["session_id"])
    key = connection_key(base64.b64decode(reply["session_key"]), base64.b64decode(welcome["connection_nonce"]))
    replayed = wire.seal(wire.HELLO, sid, 1, b"", key)  # the device's own first datagram (version 3), captured
    forged = wire.seal(wire.HELLO, sid, 5_000, b"", b"k" * 32)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while not stop.is_set():
            sock.sendto(rng.bytes(int(rng.integers(1, 1200))), ("127.0.0.1", udp_port))
            sock.sendto(forged, ("127.0.0.1", udp_port))
            sock.sendto(replayed, ("127.0.0.1", udp_port))
            sent["rounds"] += 1
            time.sleep(0.02)


@pytest.mark.slow
def test_phone_streams_and_gets_poses_back_while_another_device_misbehaves(walk, orb_vocabulary, tmp_path):
    calibration = DeviceCalibration.of_sequence(walk)
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    offset_ns, drift_ppm = 250_000_000, 40.0
    with LocalStack(vocabulary=orb_vocabulary, run_dir=tmp_path / "stack", gateway_metrics_port=0) as stack:
        reply = stack.register("lab", "phone1", calibration, engines="orbslam3-mono")
        other = stack.register("lab", "intruder", calibration, engines="none")
        assert {s["name"] for s in reply["services"]} == {"decoder", "engine:orbslam3-mono", "selector"}
        pids = [s["pid"] for s in reply["services"] + other["services"]]

        stop, sent = threading.Event(), {"rounds": 0}
        intruder_poses = []
        with DeviceClient(other, on_pose=intruder_poses.append) as intruder:
            attacker = threading.Thread(target=_attack, args=(other, intruder.welcome, stack.udp_port, stop, sent))
            attacker.start()
            # the other device's own (authenticated) stream: a real IDR, then garbage instead of H.264
            idr = H264Encoder().encode(walk.image(0))
            intruder.send_frame(0, intruder.clock.now_ns(), idr.access_unit, True, None)
            time.sleep(0.2)
            intruder.send_frame(1, intruder.clock.now_ns(), b"\x00\x00\x00\x01\x41" + os.urandom(3000), False, None)
            result = stream_sequence(reply, walk, clock=DeviceClock(offset_ns, drift_ppm))
            stop.set()
            attacker.join()
        counters = _gateway_counters(stack.gateway_metrics_port)
        with stack.client() as client:
            intruder_detail = client.get("/v1/devices/lab/intruder").json()
            phone_detail = client.get("/v1/devices/lab/phone1").json()
        stack.unregister("lab", "phone1")
        stack.unregister("lab", "intruder")
        assert not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != "zombie" for pid in pids)
    left = {p.pid for p in psutil.Process().children(recursive=True)} - before
    assert not [pid for pid in left if psutil.pid_exists(pid) and psutil.Process(pid).status() != "zombie"]

    # every frame's pose came back to its own device, none to the other, unless the engine skipped the frame
    # under load (latest-frame-wins, counted): nothing is lost silently
    assert result.frames_sent == len(walk)
    skipped = _service_value(phone_detail, "engine:orbslam3-mono", "arcoord_engine_frames_dropped_total")
    assert result.poses_received + skipped >= result.frames_sent - 1, (result.summary(), skipped)
    assert result.poses_received >= 0.5 * result.frames_sent, result.summary()
    assert not intruder_poses
    assert all(f.pose.header.device == "phone1" for f in result.frames if f.pose is not None)
    # ORB-SLAM3 tracked it: valid poses after its initialisation, accurate up to scale once its map has settled
    # (monocular ORB-SLAM3 may remake or jump its young map in the first seconds, which the selector's output
    # chains across: on a loaded CI machine a Sim3 over the whole 9 s once gave 17 cm, its median 8 cm)
    trajectory = result.trajectory()
    assert len(trajectory) >= 0.7 * result.poses_received, result.summary()
    settled = trajectory.select(trajectory.stamps_ns >= walk.frame_stamps_ns[len(walk) // 2])
    assert len(settled) >= 0.35 * len(walk), result.summary()
    sim3 = evaluate(walk.camera_trajectory(), settled, align="sim3")
    assert sim3["ate"]["translation_m"]["rmse"] < 0.05, sim3["ate"]
    # every stage of the path is in the trace, and adds up to the end-to-end latency
    record = next(f for f in result.frames[len(walk) // 2:] if f.pose is not None)
    stages = stage_durations_ms(record.pose.header)
    assert set(stages) == {name for name, _, _ in STAGES}
    parts = ("encode", "device_send", "uplink", "gateway", "bus_gateway_decoder", "decode", "bus_decoder_engine",
             "engine", "bus_engine_selector", "selector", "bus_selector_gateway", "gateway_downlink", "downlink")
    assert sum(stages[p] for p in parts) == pytest.approx(stages["end_to_end"], abs=0.01)
    assert stages["end_to_end"] == pytest.approx(record.latency_ns / 1e6, abs=0.01)
    # the gateway's clock model found the phone's 250 ms offset: capture stamps map within 1 ms
    clock = DeviceClock(offset_ns, drift_ppm)
    errors_ms = [abs(f.pose.header.capture_server_ns - clock.to_monotonic(f.capture_ns)) / 1e6
                 for f in result.frames[60:] if f.pose is not None]
    assert np.median(errors_ms) < 1.0, np.percentile(errors_ms, [50, 95])
    # the bad input was counted, by reason
    assert sent["rounds"] > 10
    rejected = "arcoord_gateway_datagrams_rejected_total"
    assert _counter(counters, rejected, reason="malformed") >= sent["rounds"] * 0.5
    assert _counter(counters, rejected, reason="bad_mac") >= sent["rounds"]
    assert _counter(counters, rejected, reason="replayed") >= sent["rounds"]
    assert _service_value(intruder_detail, "decoder", "arcoord_decoder_corrupt_total") >= 1  # counted, skipped

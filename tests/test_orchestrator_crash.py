"""The orchestrator SIGKILLed while a phone streams: the phone keeps getting poses with no orchestrator at all,
a new connection meanwhile is told to try again (1013) without disturbing the live one, and the next
orchestrator on the same data_dir takes the device over (its processes, its session), answers the gateway's
admission again, and manages and deletes it.

Real parts throughout: the Zenoh router in this test process, the gateway and the orchestrator as processes
(``python -m``), the device's decoder, vio engine and selector as the orchestrator's children, a rendered walk
sent as H.264 over UDP with its WebSocket session.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import threading

import httpx
import pytest

from arcoord.common.bus import open_router
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.datasets.euroc import read_euroc
from arcoord.common.net import free_port
from arcoord.device.sdk.client import ConnectionFailed, DeviceClient
from arcoord.device.simulator.streamer import stream_sequence
from arcoord.orchestrator.testing import ADMIN_TOKEN, wait_for
from arcoord.orchestrator.testing import pid_alive as alive

pytestmark = pytest.mark.slow

KILL_AT_FRAME = 60  # 2 s into the 14 s walk
SUCCESSOR_AT_FRAME = 120  # the next orchestrator starts 2 s later
# Long enough that the successor is serving well before the walk ends: under a loaded CI its start took 5 s.
WALK_S = 14.0


def longest_run(values: list[bool], value: bool) -> int:
    longest = current = 0
    for v in values:
        current = current + 1 if v == value else 0
        longest = max(longest, current)
    return longest



def spawn(module: str, env: dict[str, str], log_path) -> subprocess.Popen:
    with open(log_path, "ab") as log:
        return subprocess.Popen([sys.executable, "-m", module], env={**os.environ, **env},
                                stdout=log, stderr=subprocess.STDOUT)  # fmt: skip


def healthy(process: subprocess.Popen, url: str) -> bool:
    assert process.poll() is None, f"{process.args} exited with {process.returncode}"
    try:
        return httpx.get(url, timeout=1.0).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture
def stack(tmp_path):
    """A router, a gateway and the environment of the orchestrators that follow one another on one data_dir."""
    router = f"tcp/127.0.0.1:{free_port()}"
    secret = secrets.token_hex(32)
    udp_port, ws_port = free_port("udp"), free_port()
    with open_router(router):
        gateway = spawn("arcoord.gateway", {
            "ARCOORD_HOST": "127.0.0.1", "ARCOORD_UDP_PORT": str(udp_port), "ARCOORD_HTTP_PORT": str(ws_port),
            "ARCOORD_TOKEN_SECRET": secret, "ARCOORD_PUBLIC_HOST": "127.0.0.1", "ARCOORD_METRICS_PORT": "0",
            "ARCOORD_BUS__MODE": "peer", "ARCOORD_BUS__LISTEN": "tcp/127.0.0.1:0", "ARCOORD_BUS__CONNECT": router,
        }, tmp_path / "gateway.log")  # fmt: skip
        try:
            wait_for(lambda: healthy(gateway, f"http://127.0.0.1:{ws_port}/healthz"), 30, "the gateway healthy")
            yield {
                "ARCOORD_TOKEN_SECRET": secret, "ARCOORD_ADMIN_TOKEN": ADMIN_TOKEN,
                "ARCOORD_API_PORT": str(free_port()), "ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": router,
                "ARCOORD_RUN_DIR": str(tmp_path / "run"), "ARCOORD_DATA_DIR": str(tmp_path / "data"),
                "ARCOORD_ADOPT_WINDOW_S": "30", "ARCOORD_START_TIMEOUT_S": "60",
                "ARCOORD_GATEWAY_UDP_HOST": "127.0.0.1", "ARCOORD_GATEWAY_UDP_PORT": str(udp_port),
                "ARCOORD_GATEWAY_WS_URL": f"ws://127.0.0.1:{ws_port}/v1/ws",
            }  # fmt: skip
        finally:
            gateway.send_signal(signal.SIGTERM)
            gateway.wait(30)


def start_orchestrator(env: dict[str, str], log_path) -> tuple[subprocess.Popen, httpx.Client]:
    process = spawn("arcoord.orchestrator", env, log_path)
    http = httpx.Client(base_url=f"http://127.0.0.1:{env['ARCOORD_API_PORT']}", timeout=90,
                        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})  # fmt: skip
    wait_for(lambda: healthy(process, f"{http.base_url}/healthz"), 60, "the orchestrator healthy")
    return process, http


@pytest.fixture(scope="module")
def walk(render_walk):
    return read_euroc(render_walk(WALK_S, seed=5))


def test_a_phone_streaming_through_an_orchestrator_crash_keeps_its_poses(stack, walk, tmp_path):
    log = tmp_path / "orchestrator.log"
    first, http = start_orchestrator(stack, log)
    calibration = DeviceCalibration.of_sequence(walk).to_dict()
    camera = calibration["camera"]
    body = {"space": "lab", "device": "phone1", "engines": "vio", "calibration": calibration,
            "video": {"width": int(camera["width"]), "height": int(camera["height"]), "rate_hz": 30.0}}  # fmt: skip
    reply = http.post("/v1/devices?wait=true", json=body)
    assert reply.status_code == 201, reply.text
    registration = reply.json()
    pids = [s["pid"] for s in registration["services"]]
    successor: dict = {}
    refused: dict = {}

    def take_over() -> None:
        try:
            successor["process"], successor["http"] = start_orchestrator(stack, log)
        except BaseException as exc:  # reported by the test's thread below
            successor["error"] = exc
        successor["at_frame"] = last_frame[0]

    def connect_meanwhile() -> None:
        try:
            DeviceClient(registration).connect(timeout_s=5.0).close()
        except ConnectionFailed as exc:
            refused["code"] = exc.code

    last_frame = [0]
    helper = threading.Thread(target=take_over, name="successor")
    meanwhile = threading.Thread(target=connect_meanwhile, name="meanwhile")

    def after_frame(frame_seq: int) -> None:
        last_frame[0] = frame_seq
        if frame_seq == KILL_AT_FRAME:
            first.send_signal(signal.SIGKILL)  # no clean-up at all
            first.wait()
        elif frame_seq == KILL_AT_FRAME + 15:  # no orchestrator: a second connection cannot be admitted
            meanwhile.start()
        elif frame_seq == SUCCESSOR_AT_FRAME:
            helper.start()

    try:
        result = stream_sequence(registration, walk, after_frame=after_frame)
        helper.join(90)
        meanwhile.join(30)
        assert "error" not in successor, successor.get("error")
        second, http = successor["process"], successor["http"]
        try:
            assert refused.get("code") == 1013, refused  # try again, and the live connection went on
            assert result.reconnects == 0
            by_seq = {f.frame_seq: f for f in result.frames}
            gap = [by_seq[s] for s in range(KILL_AT_FRAME + 1, successor["at_frame"] + 1) if s in by_seq]
            after = [f for s, f in by_seq.items() if s > successor["at_frame"]]
            assert len(gap) >= 60 and after, (len(gap), len(after))  # 2 s and more with no orchestrator
            # The device is served all along: poses for at least half the frames (a stopped pipeline gives none),
            # and never a stretch without one as long as a stopped pipeline would leave (the whole gap). How many
            # exactly depends on the machine's load: the successor starts on the same two cores.
            posed = [f.pose is not None for f in gap]
            assert sum(posed) >= 0.5 * len(gap), (sum(posed), len(gap))
            assert longest_run(posed, False) <= 45, posed  # 1.5 s at 30 FPS
            assert sum(f.pose is not None and f.pose.pose_valid for f in gap) >= 0.5 * len(gap)
            assert sum(f.pose is not None for f in after) >= 0.8 * len(after)

            device = http.get("/v1/devices/lab/phone1").json()
            assert device["state"] == "running" and device["session_id"] == registration["session_id"], device
            assert sorted(s["pid"] for s in device["services"]) == sorted(pids)  # the same processes
            with DeviceClient(registration) as phone:  # admitted again
                assert phone.welcome["session_id"] == registration["session_id"]
            configured = http.post(
                "/v1/devices/lab/phone1/configure",
                json={"service": "decoder", "params": {"keyframe_request_interval_s": "0.5"}},
            )
            assert configured.status_code == 200 and configured.json()["applied"], configured.text  # fmt: skip
            assert http.delete("/v1/devices/lab/phone1").status_code == 204
            assert not any(alive(pid) for pid in pids)
        finally:
            second.send_signal(signal.SIGTERM)
            second.wait(30)
    finally:
        if first.poll() is None:
            first.kill()
        for pid in pids:
            if alive(pid):
                os.killpg(pid, signal.SIGKILL)

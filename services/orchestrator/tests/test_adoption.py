"""An orchestrator on the local backend SIGKILLed while it serves a device: its services keep serving (their lease
keeps them), and the next orchestrator on the same data_dir takes them over, the device's session and its
management included; without a successor they end once their lease is stale. Real processes throughout: the
orchestrator (``python -m arcoord.orchestrator``), the device's decoder and selector, gRPC control."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time

import httpx
import pytest

from arcoord.common.control import ControlError, stats, wait_healthy
from arcoord.common.net import free_port
from arcoord.orchestrator.testing import ADMIN_TOKEN, wait_for
from arcoord.orchestrator.testing import pid_alive as alive

pytestmark = pytest.mark.slow


def orchestrator_env(router_endpoint: str, tmp_path, window_s: float) -> dict[str, str]:
    return {
        "ARCOORD_TOKEN_SECRET": secrets.token_hex(32), "ARCOORD_ADMIN_TOKEN": ADMIN_TOKEN,
        "ARCOORD_API_PORT": str(free_port()), "ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": router_endpoint,
        "ARCOORD_RUN_DIR": str(tmp_path / "run"), "ARCOORD_DATA_DIR": str(tmp_path / "data"),
        "ARCOORD_ADOPT_WINDOW_S": repr(window_s), "ARCOORD_START_TIMEOUT_S": "45",
    }  # fmt: skip


def start(env: dict[str, str], log) -> tuple[subprocess.Popen, httpx.Client]:
    process = subprocess.Popen([sys.executable, "-m", "arcoord.orchestrator"], env={**os.environ, **env},
                               stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
    http = httpx.Client(base_url=f"http://127.0.0.1:{env['ARCOORD_API_PORT']}", timeout=60,
                        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})  # fmt: skip

    def healthy():
        assert process.poll() is None, f"the orchestrator exited with {process.returncode}"
        try:
            return http.get("/healthz").status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(healthy, 30, "the orchestrator healthy")
    return process, http



def test_a_successor_takes_over_the_devices_of_a_killed_orchestrator(router_endpoint, registration, tmp_path):
    env = orchestrator_env(router_endpoint, tmp_path, 20.0)
    log = open(tmp_path / "orchestrator.log", "ab")
    first, http = start(env, log)
    pids: list[int] = []
    try:
        reply = http.post("/v1/devices?wait=true", json=registration("phone1"))
        assert reply.status_code == 201, reply.text
        session_id = reply.json()["session_id"]
        services = {s["name"]: s for s in reply.json()["services"]}
        pids = [s["pid"] for s in services.values()]
        uptime_s = stats(services["decoder"]["grpc"], timeout_s=5).uptime_s

        first.send_signal(signal.SIGKILL)  # no clean-up at all
        first.wait()
        time.sleep(2.0)  # served meanwhile: still running and serving, with no orchestrator
        for service in services.values():
            wait_healthy(service["grpc"], timeout_s=5)
        assert all(alive(pid) for pid in pids)

        second, http = start(env, log)
        try:
            device = http.get("/v1/devices/lab/phone1").json()
            assert device["state"] == "running" and device["session_id"] == session_id, device
            assert sorted(s["pid"] for s in device["services"]) == sorted(pids)  # the same processes
            assert stats(services["decoder"]["grpc"], timeout_s=5).uptime_s > uptime_s
            # Managed as its own: configured over gRPC, and a service that dies is started again.
            configured = http.post("/v1/devices/lab/phone1/configure",
                                   json={"service": "decoder", "params": {"keyframe_request_interval_s": "0.5"}})
            assert configured.status_code == 200 and configured.json()["applied"], configured.text  # fmt: skip
            os.kill(services["selector"]["pid"], signal.SIGKILL)

            def selector_again():
                selector = {s["name"]: s for s in http.get("/v1/devices/lab/phone1").json()["services"]}["selector"]
                return selector if selector["state"] == "serving" and selector["restarts"] == 1 else None

            selector = wait_for(selector_again, 45, "the selector started again")
            assert selector["pid"] != services["selector"]["pid"] and selector["grpc"] == services["selector"]["grpc"]
            pids.append(selector["pid"])
            assert http.delete("/v1/devices/lab/phone1").status_code == 204
            assert not any(alive(pid) for pid in pids)
        finally:
            second.send_signal(signal.SIGTERM)
            second.wait(30)
        assert not (tmp_path / "data" / "local-backend.lease").exists()  # a clean stop removes the lease
    finally:
        for pid in pids:
            if alive(pid):
                os.killpg(pid, signal.SIGKILL)


def test_without_a_successor_the_services_end_once_their_lease_is_stale(router_endpoint, registration, tmp_path):
    env = orchestrator_env(router_endpoint, tmp_path, 3.0)
    orchestrator, http = start(env, open(tmp_path / "orchestrator.log", "ab"))
    reply = http.post("/v1/devices?wait=true", json=registration("phone1"))
    assert reply.status_code == 201, reply.text
    pids = [s["pid"] for s in reply.json()["services"]]
    orchestrator.send_signal(signal.SIGKILL)
    orchestrator.wait()
    time.sleep(1.0)
    assert all(alive(pid) for pid in pids)  # within the window
    try:
        wait_for(lambda: not any(alive(pid) for pid in pids), 20, "the services ended")
    finally:
        for pid in pids:
            if alive(pid):
                os.killpg(pid, signal.SIGKILL)
    with pytest.raises(ControlError):
        wait_healthy(reply.json()["services"][0]["grpc"], timeout_s=1)

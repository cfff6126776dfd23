"""``python -m arcoord.gateway`` as the orchestrator runs it: settings from the environment, SIGTERM stops it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import httpx

from arcoord.common.admission import AdmissionBoard
from arcoord.common.net import free_port
from arcoord.device.sdk import DeviceClient
from arcoord.gateway import testing
from arcoord.gateway.testing import wait_until


def gateway_env(bus_endpoint: str, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCOORD_")}
    env.update({"ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": bus_endpoint, **extra})
    return env


def test_the_process_serves_until_sigterm(bus_endpoint):
    http_port, udp_port, metrics_port = free_port(), free_port("udp"), free_port()
    env = gateway_env(bus_endpoint, ARCOORD_TOKEN_SECRET=testing.TEST_SECRET, ARCOORD_HTTP_PORT=str(http_port),
                      ARCOORD_UDP_PORT=str(udp_port), ARCOORD_METRICS_PORT=str(metrics_port))
    process = subprocess.Popen([sys.executable, "-m", "arcoord.gateway"], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        def healthy() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{http_port}/healthz", timeout=0.5).json()["udp_port"] == udp_port
            except httpx.HTTPError:
                return False

        assert wait_until(healthy, 10.0), process.stdout.read() if process.poll() is not None else "no answer"
        with testing.bus_client(bus_endpoint) as bus:
            board = AdmissionBoard(bus)  # the orchestrator's part: the gateway admits only what it announces
            reply = testing.registration_reply(None, "proc", "phone", udp_port=udp_port,
                                               ws_url=f"ws://127.0.0.1:{http_port}/v1/ws", admissions=board)
            with DeviceClient(reply) as client:
                assert client.welcome["udp"]["port"] == udp_port
                # Metrics on the metrics port only, not on the device-facing HTTP port.
                metrics = httpx.get(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).text
                assert "arcoord_gateway_sessions 1.0" in metrics and "arcoord_gateway_pose_latency_seconds" in metrics
                assert httpx.get(f"http://127.0.0.1:{http_port}/metrics", timeout=5).status_code == 404
            board.close()
        process.send_signal(signal.SIGTERM)
        assert process.wait(10) == 0, process.stdout.read()[-3000:]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_missing_secret_fails_in_one_line(bus_endpoint):
    result = subprocess.run([sys.executable, "-m", "arcoord.gateway"], env=gateway_env(bus_endpoint),
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 1
    assert result.stderr.strip().count("\n") == 0 and "ARCOORD_TOKEN_SECRET" in result.stderr

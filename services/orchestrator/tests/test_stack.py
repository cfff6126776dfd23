"""The whole local stack (router + gateway + orchestrator), embedded and as ``arcoord up``."""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import signal
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx
import psutil
import pytest

from arcoord.common import busacl
from arcoord.common.errors import BusError
from arcoord.device.sdk.client import DeviceClient
from arcoord.orchestrator.stack import LocalStack
from arcoord.orchestrator.tests.conftest import children_of_this_process


def test_local_stack_registers_a_device_the_gateway_accepts(calibration, tmp_path, alive, no_children_left):
    with LocalStack(run_dir=tmp_path / "stack") as stack:
        assert alive(stack.gateway.pid)
        health = httpx.get(f"{stack.gateway_url}/healthz", timeout=5).json()
        assert health["status"] == "ok" and health["udp_port"] == stack.udp_port
        assert httpx.get(f"{stack.api_url}/healthz", timeout=5).json()["status"] == "ok"

        reply = stack.register("lab", "phone1", calibration, engines="none")
        assert reply["udp"] == {"host": "127.0.0.1", "port": stack.udp_port}
        assert reply["ws_url"] == stack.ws_url
        pids = [s["pid"] for s in reply["services"]]
        assert all(alive(pid) for pid in pids)
        # The real gateway verifies the token and welcomes the session.
        with DeviceClient(reply) as client:
            assert client.welcome["session_id"] == reply["session_id"]
            assert client.welcome["device"] == "phone1"
        stack.unregister("lab", "phone1")
        assert not any(alive(pid) for pid in pids)

        reply = stack.register("lab", "phone2", calibration, engines="none")
        pids = [s["pid"] for s in reply["services"]] + [stack.gateway.pid]
    # Closing the stack stops the devices still registered and the gateway.
    assert not any(alive(pid) for pid in pids)
    assert (tmp_path / "stack" / "gateway.log").is_file()
    assert (tmp_path / "stack" / "devices" / "lab" / "phone2" / "decoder.log").is_file()


def routers_running() -> list[psutil.Process]:
    """The tenants' router processes among this process's children (not the ended ones not yet reaped)."""
    out = []
    for process in children_of_this_process():
        try:
            if process.status() != psutil.STATUS_ZOMBIE and "arcoord.common.busrouter" in process.cmdline():
                process.environ()  # readable: the test names a router by its file
                out.append(process)
        except psutil.Error:
            continue
    return out


def frame_metas_while_streaming(client: DeviceClient, run_dir, folder, frames: int = 20, first_seq: int = 0) -> int:
    """How many frame_meta samples of the device a selector-role client of its router hears while the device
    streams ``frames`` H.264 frames (numbered from ``first_seq``: the gateway drops numbers it has seen)."""
    import numpy as np

    from arcoord.common import keys
    from arcoord.common.bus import client_settings, open_session
    from arcoord.common.buspki import BusCA
    from arcoord.device.sdk.encoder import EncoderSettings, H264Encoder

    identity = BusCA.load(run_dir / "pki" / "ca").issue(folder / "probe", busacl.selector_cn("lab", "phone1"))
    router = json.loads((folder / "router.json").read_text())["listen"]["endpoints"][0]
    heard = []
    with open_session(client_settings(router, **identity.bus_fields())) as probe:
        probe.declare_subscriber(keys.frame_meta("lab", "phone1"), heard.append)
        time.sleep(0.5)
        encoder, rng = H264Encoder(EncoderSettings(width=640, height=480)), np.random.default_rng(0)
        client.send_stream(640, 480, 30.0)
        for seq in range(first_seq, first_seq + frames):
            encoded = encoder.encode(rng.integers(0, 255, (480, 640), dtype=np.uint8))
            client.send_frame(seq, client.clock.now_ns(), encoded.access_unit, encoded.keyframe)
            time.sleep(1 / 30)
        time.sleep(1.0)
    return len(heard)


@pytest.mark.parametrize("tenant_routers", [False, True], ids=["mtls-peers", "mtls-router-per-tenant"])
def test_local_stack_on_mutual_tls(tenant_routers, calibration, tmp_path, alive, no_children_left):
    """Opt-in: every link TLS with a certificate per service; with tenant routers, each device's pipeline and
    each space's global map behind a router ruled for that tenant only. The gateway's hello is admitted over it
    (its admission query crosses the shared router's rules to the orchestrator)."""
    with LocalStack(run_dir=tmp_path / "stack", bus_tls=True, bus_tenant_routers=tenant_routers) as stack:
        assert stack.router.startswith("tls/127.0.0.1:")
        reply = stack.register("lab", "phone1", calibration, engines="none")
        folder = tmp_path / "stack" / "devices" / "lab" / "phone1"
        with DeviceClient(reply) as client:
            assert client.welcome["session_id"] == reply["session_id"]
            # gateway -> shared router -> the space's router -> its global map, and the answer back
            assert client.list_anchors(timeout_s=10.0) == []
            if tenant_routers:  # video: gateway -> shared router -> the device's router -> decoder -> frame_meta
                assert frame_metas_while_streaming(client, tmp_path / "stack", folder) > 0
        assert (folder / "pki" / f"{busacl.decoder_cn('lab', 'phone1')}.pem").is_file()
        routers = {p.environ()["ARCOORD_ROUTER_CONFIG"]: p for p in routers_running()}
        if tenant_routers:
            rules = json.loads((folder / "router.json").read_text())["access_control"]
            assert {s["id"] for s in rules["subjects"]} == {
                busacl.decoder_cn("lab", "phone1"), busacl.selector_cn("lab", "phone1"), busacl.SHARED_ROUTER
            }
            device_file = str(folder / "router.json")
            device_router = routers[device_file]
            space_router = routers[str(tmp_path / "stack" / "devices" / "lab" / "router.json")]
            assert alive(device_router.pid) and alive(space_router.pid)
            # a device's router killed is started again on its port; the pipeline and the gateway link again
            device_router.kill()
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                again = [p for p in routers_running() if p.environ()["ARCOORD_ROUTER_CONFIG"] == device_file]
                if again and again[0].pid != device_router.pid:
                    break
                time.sleep(0.1)
            assert again and again[0].pid != device_router.pid
            device_router = again[0]
            started, first_seq, heard = time.monotonic(), 0, 0
            with DeviceClient(reply) as client:
                while not heard:  # its clients retry their link every second
                    assert time.monotonic() - started < 20.0, "no frame_meta after the device's router restarted"
                    try:
                        heard = frame_metas_while_streaming(client, tmp_path / "stack", folder, 10, first_seq)
                    except BusError:  # the probe came before the router listened again
                        time.sleep(0.2)
                    first_seq += 10
        else:
            assert routers == {}
        stack.unregister("lab", "phone1")
        if tenant_routers:
            assert not alive(device_router.pid) and alive(space_router.pid)  # the device's ended, the space's stays


def test_local_stack_admin_token(calibration, no_children_left):
    with LocalStack(gateway=False, admin_token=secrets.token_hex(32)) as stack:
        assert httpx.get(f"{stack.api_url}/v1/devices", timeout=5).status_code == 401
        with stack.client() as client:
            assert client.get("/v1/devices").json() == []
        assert stack.register("lab", "phone1", calibration, engines="none")["device"] == "phone1"


@contextlib.contextmanager
def running_up(tmp_path, *extra: str) -> Iterator[tuple[subprocess.Popen, str, list[str]]]:
    """``arcoord up`` on free ports: (its process, the API URL it printed, its output so far); killed on exit if
    the test did not stop it (``_stop_up``)."""
    command = [
        sys.executable, "-m", "arcoord.cli", "up", "--api-port", "0", "--udp-port", "0", "--ws-port", "0",
        "--router", "tcp/127.0.0.1:0", "--run-dir", str(tmp_path / "up"), *extra,
    ]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARCOORD_")} | {"PYTHONUNBUFFERED": "1"}
    up = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    output: list[str] = []
    try:
        api_url = None
        deadline = time.monotonic() + 60.0
        while api_url is None and time.monotonic() < deadline:
            line = up.stdout.readline()
            if not line:
                break
            output.append(line)
            match = re.search(r"orchestrator API\s+(https?://\S+)", line)
            api_url = match.group(1) if match else None
        assert api_url, "".join(output)
        while "Ctrl-C stops everything" not in output[-1]:
            output.append(up.stdout.readline())
        yield up, api_url, output
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()


def _stop_up(up: subprocess.Popen, stop_signal, output: list[str]) -> None:
    up.send_signal(stop_signal)
    rest, _ = up.communicate(timeout=30)
    output.append(rest)


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_arcoord_up_runs_and_stops_everything(stop_signal, registration, tmp_path):
    with running_up(tmp_path) as (up, api_url, output):
        assert api_url.startswith("http://"), api_url
        reply = httpx.post(f"{api_url}/v1/devices?wait=true", json=registration("phone1"), timeout=60)
        assert reply.status_code == 201, reply.text
        descendants = psutil.Process(up.pid).children(recursive=True)
        assert len(descendants) == 4  # gateway, the space's global map, decoder, selector
        _stop_up(up, stop_signal, output)
    assert up.returncode == 0, "".join(output)
    assert "stopped" in output[-1]
    gone, alive = psutil.wait_procs(descendants, timeout=5)
    assert not alive, f"left running: {alive}"


def test_arcoord_up_serves_tls_at_the_edges(registration, tmp_path):
    """``--tls-cert/--tls-key``: the API answers HTTPS only, registration hands out a wss:// URL, and a device
    trusting the CA connects through it."""
    from arcoord.common.testpki import make_pki

    pki = make_pki(tmp_path / "pki")
    tls = ("--tls-cert", str(pki.cert_file), "--tls-key", str(pki.key_file), "--tls-ca", str(pki.ca_file))
    with running_up(tmp_path, *tls) as (up, api_url, output):
        assert api_url.startswith("https://") and any("wss://" in line for line in output), "".join(output)
        with pytest.raises(httpx.HTTPError):
            httpx.get(api_url.replace("https://", "http://") + "/healthz", timeout=5)
        with pytest.raises(httpx.ConnectError):  # not trusted without the CA
            httpx.get(f"{api_url}/healthz", timeout=5)
        trusted = ssl.create_default_context(cafile=str(pki.ca_file))
        reply = httpx.post(f"{api_url}/v1/devices?wait=true", json=registration("phone1"), timeout=60, verify=trusted)
        assert reply.status_code == 201, reply.text
        body = reply.json()
        assert body["ws_url"].startswith("wss://")
        with DeviceClient(body, ca_file=pki.ca_file) as client:
            assert client.welcome["device"] == "phone1"
        _stop_up(up, signal.SIGTERM, output)
    assert up.returncode == 0, "".join(output)


def test_arcoord_up_starts_a_gateway_that_died_again_on_its_ports(tmp_path):
    with running_up(tmp_path) as (up, _, output):
        ws_url = next(re.search(r"WebSocket (ws://\S+)", line).group(1) for line in output if "WebSocket" in line)
        health = ws_url.replace("ws://", "http://").replace("/v1/ws", "/healthz")
        assert httpx.get(health, timeout=5).status_code == 200
        (gateway,) = [p for p in psutil.Process(up.pid).children() if "arcoord.gateway" in " ".join(p.cmdline())]
        gateway.kill()
        while "started again" not in output[-1]:
            line = up.stdout.readline()
            assert line, "".join(output)
            output.append(line)
        assert "exited with code -9" in "".join(output[-8:])
        assert httpx.get(health, timeout=5).status_code == 200
        (again,) = [p for p in psutil.Process(up.pid).children() if "arcoord.gateway" in " ".join(p.cmdline())]
        assert again.pid != gateway.pid
        _stop_up(up, signal.SIGTERM, output)
    assert up.returncode == 0, "".join(output)

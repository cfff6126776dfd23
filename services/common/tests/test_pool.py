"""A warm pool's idle process (``ARCOORD_POOL=1``, ``serve_pooled``): warm with no identity and no bus session until
``Control.Assign`` hands it the variables it would have been started with, then the service itself on the same
control server. Real parts: ``python -m arcoord.decoder`` / ``arcoord.selector`` processes, a Zenoh router on
loopback, gRPC control (mutual TLS with certificates of a bus CA in the TLS case)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import psutil
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from arcoord.common import keys
from arcoord.common.bus import client_settings, open_router, open_session
from arcoord.common.buspki import BusCA
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import (
    CONTROL_SERVICE,
    POOL_SERVICE,
    ControlServer,
    assign,
    channel,
    configure,
    stats,
    wait_healthy,
)
from arcoord.common.net import free_port
from arcoord.common.pb import bus_pb2
from arcoord.common.settings import BusSettings
from arcoord.decoder.testing import Inbox, panning_frames, play_stream, record_stream

SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING
WARM_TIMEOUT_S = 60.0  # a selector imports torch while it warms: several seconds on two busy cores

CALIBRATION = DeviceCalibration.from_dict({
    "camera": {
        "width": 640, "height": 480, "fu": 458.0, "fv": 457.0, "cu": 320.0, "cv": 240.0,
        "distortion_model": "radial-tangential", "distortion_coefficients": [0.0, 0.0, 0.0, 0.0],
        "T_body_cam": [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0], "rate_hz": 30.0,
    },
    "imu": {"rate_hz": 200.0},
}).to_json()  # fmt: skip


def decoder_env(space: str = "lab", device: str = "phone1", **extra: str) -> dict[str, str]:
    """The device variables the orchestrator assigns a decoder."""
    return {"ARCOORD_SPACE": space, "ARCOORD_DEVICE": device, "ARCOORD_CALIBRATION": CALIBRATION,
            "ARCOORD_WIDTH": "640", "ARCOORD_HEIGHT": "480", **extra}  # fmt: skip


def port_of(endpoint: str) -> int:
    return int(endpoint.rsplit(":", 1)[1])


class Pooled:
    """One ``python -m <module>`` started idle (``ARCOORD_POOL=1``) on free ports, its output in a log file."""

    def __init__(self, module: str, folder: Path, env: dict[str, str]):
        self.grpc_port = free_port()
        self.metrics_port = free_port()
        while self.metrics_port == self.grpc_port:
            self.metrics_port = free_port()
        self.env = {"ARCOORD_POOL": "1", "ARCOORD_HOST": "127.0.0.1", "ARCOORD_GRPC_PORT": str(self.grpc_port),
                    "ARCOORD_METRICS_PORT": str(self.metrics_port), "ARCOORD_LOG_LEVEL": "INFO", **env}  # fmt: skip
        self.address = f"127.0.0.1:{self.grpc_port}"
        folder.mkdir(parents=True, exist_ok=True)
        self.log_path = folder / f"{module}-{self.grpc_port}.log"
        base = {k: v for k, v in os.environ.items() if not k.startswith("ARCOORD_")}
        with open(self.log_path, "ab") as log:
            self.process = subprocess.Popen([sys.executable, "-m", module], env={**base, "PYTHONUNBUFFERED": "1",
                                            **self.env}, stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
        self.pid = self.process.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_warm(self, tls: BusSettings | None = None) -> None:
        """Until it reports ``POOL_SERVICE`` SERVING (fails at once if it exits)."""
        deadline = time.monotonic() + WARM_TIMEOUT_S
        while time.monotonic() < deadline:
            assert self.process.poll() is None, f"exited with {self.process.returncode}:\n{self.log()}"
            if health(self.address, POOL_SERVICE, tls) == SERVING:
                return
            time.sleep(0.1)
        raise AssertionError(f"not warm after {WARM_TIMEOUT_S:.0f} s:\n{self.log()}")

    def connected_to(self, port: int) -> bool:
        """Whether it has a TCP connection to ``port`` (a bus session with the router there)."""
        return any(c.raddr and c.raddr.port == port for c in psutil.Process(self.pid).net_connections("tcp"))

    def terminate(self, timeout_s: float = 20.0) -> int:
        self.process.send_signal(signal.SIGTERM)
        return self.process.wait(timeout_s)


def health(address: str, service: str, tls: BusSettings | None = None):
    """The health status ``address`` reports for ``service``, or None when it does not answer."""
    try:
        with channel(address, tls) as open_channel:
            stub = health_pb2_grpc.HealthStub(open_channel)
            return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=2.0).status
    except grpc.RpcError:
        return None


def wait_until(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def assert_idle(pooled: Pooled, tls: BusSettings | None = None) -> None:
    """Warm for the pool, not serving as a service, no identity."""
    assert health(pooled.address, POOL_SERVICE, tls) == SERVING
    assert health(pooled.address, "", tls) == NOT_SERVING
    assert health(pooled.address, CONTROL_SERVICE, tls) == NOT_SERVING


@pytest.fixture
def pooled(tmp_path) -> Iterator:
    """``pooled(module, **env)`` starts an idle process; every one is killed after the test if still running."""
    started: list[Pooled] = []

    def start(module: str, **env: str) -> Pooled:
        started.append(Pooled(module, tmp_path, env))
        return started[-1]

    try:
        yield start
    finally:
        for p in started:
            if p.process.poll() is None:
                p.process.kill()
                p.process.wait(10)


def test_an_idle_decoder_is_warm_with_no_identity_and_no_bus_session(pooled, router_endpoint):
    """Warm (POOL SERVING) yet not serving, its Stats name no space or device, /metrics answers, and although its
    bus settings name a live router it has no connection to it."""
    import httpx

    idle = pooled("arcoord.decoder", ARCOORD_BUS__MODE="client", ARCOORD_BUS__CONNECT=router_endpoint)
    idle.wait_warm()
    assert_idle(idle)
    reply = stats(idle.address)
    assert (reply.service, reply.space, reply.device) == ("arcoord.decoder", "", "")
    assert "arcoord_" in httpx.get(f"http://127.0.0.1:{idle.metrics_port}/metrics", timeout=5).text
    time.sleep(0.5)  # a session, had it opened one, would have linked by now
    assert not idle.connected_to(port_of(router_endpoint))
    assert "idle in the pool" in idle.log()


def test_sigterm_while_idle_exits_0(pooled, router_endpoint):
    """An idle process stopped before any assignment ends cleanly, with exit code 0, saying so."""
    idle = pooled("arcoord.decoder", ARCOORD_BUS__MODE="client", ARCOORD_BUS__CONNECT=router_endpoint)
    idle.wait_warm()
    assert idle.terminate() == 0
    assert "arcoord.decoder stopped while idle" in idle.log()
    assert health(idle.address, POOL_SERVICE) is None  # its control server is gone with it


def test_assign_refuses_foreign_fixed_and_invalid_variables_and_stays_idle(pooled, router_endpoint):
    """Refused: names outside ARCOORD_*, a change of a variable the idle process is bound to, settings that do not
    validate; after each it is still idle (POOL SERVING, no identity, no bus session), a refused assignment leaves
    nothing behind for the next one, and a valid assignment still succeeds."""
    idle = pooled("arcoord.decoder", ARCOORD_BUS__MODE="client", ARCOORD_BUS__CONNECT=router_endpoint)
    idle.wait_warm()
    other_port = str(free_port())
    refusals = [
        ({**decoder_env(), "PATH": "/tmp"}, "ARCOORD_* variables only, not PATH"),
        ({**decoder_env(), "LD_PRELOAD": "x.so", "HOME": "/"}, "not HOME, LD_PRELOAD"),
        ({**decoder_env(), "ARCOORD_HOST": "0.0.0.0"}, "cannot change ARCOORD_HOST"),
        ({**decoder_env(), "ARCOORD_GRPC_PORT": other_port}, "cannot change ARCOORD_GRPC_PORT"),
        ({**decoder_env(), "ARCOORD_METRICS_PORT": other_port}, "cannot change ARCOORD_METRICS_PORT"),
        ({**decoder_env(), "ARCOORD_POOL": "0"}, "cannot change ARCOORD_POOL"),
        ({"ARCOORD_SPACE": "lab"}, "ARCOORD_DEVICE: Field required"),
        (decoder_env(device="bad/id"), "ARCOORD_DEVICE: Value error"),
        (decoder_env(ARCOORD_CALIBRATION="{not json"), "ARCOORD_CALIBRATION"),
        (decoder_env(ARCOORD_WIDTH="wide"), "ARCOORD_WIDTH"),
        # the ARCOORD_SPACE of the refused assignment above did not stay in its environment
        ({"ARCOORD_DEVICE": "phone1"}, "ARCOORD_SPACE: Field required"),
    ]
    for env, message in refusals:
        reply = assign(idle.address, env)
        assert not reply.assigned and message in reply.message, (env, reply.message)
        assert idle.process.poll() is None
        assert_idle(idle)
    reply = stats(idle.address)
    assert (reply.service, reply.space, reply.device) == ("arcoord.decoder", "", "")
    assert not idle.connected_to(port_of(router_endpoint))

    # the same value of a fixed variable is no change
    reply = assign(idle.address, decoder_env(ARCOORD_GRPC_PORT=str(idle.grpc_port), ARCOORD_POOL="1"))
    assert reply.assigned, reply.message
    wait_healthy(idle.address, timeout_s=30)
    assert stats(idle.address).device == "phone1"


def test_an_assigned_decoder_serves_its_device_on_the_same_control_server(pooled, router_endpoint):
    """After Assign: SERVING on the health check the orchestrator waits for, POOL no longer SERVING, Stats and
    Configure those of the decoder of lab/phone1 (with the assigned settings), a bus session that decodes the
    device's video, a second Assign refused, and SIGTERM a clean stop."""
    idle = pooled("arcoord.decoder", ARCOORD_BUS__MODE="client", ARCOORD_BUS__CONNECT=router_endpoint)
    stream = record_stream(panning_frames(12), keyint=6)  # meanwhile it warms
    idle.wait_warm()
    assert not idle.connected_to(port_of(router_endpoint))

    reply = assign(idle.address, decoder_env(ARCOORD_KEYFRAME_REQUEST_INTERVAL_S="0.25"))
    assert reply.assigned and reply.message == "ok"
    wait_healthy(idle.address, timeout_s=30)
    assert health(idle.address, "") == SERVING
    assert health(idle.address, POOL_SERVICE) == NOT_SERVING
    reply = stats(idle.address)
    assert (reply.service, reply.space, reply.device) == ("decoder", "lab", "phone1")
    configured = configure(idle.address, {})
    assert configured.applied and configured.params["keyframe_request_interval_s"] == "0.25"
    assert idle.connected_to(port_of(router_endpoint))

    with open_session(client_settings(router_endpoint)) as session:
        metas = Inbox(session, keys.frame_meta("lab", "phone1"), bus_pb2.FrameMeta)
        time.sleep(0.5)  # the subscriber reaches the router
        play_stream(session, "lab", "phone1", stream, period_s=0.02)
        got = metas.wait(len(stream.frames), timeout_s=15)
        metas.close()
    assert [m.header.frame_seq for m in got] == list(range(len(stream.frames)))
    assert all((m.header.space, m.header.device) == ("lab", "phone1") for m in got)

    again = assign(idle.address, decoder_env(device="phone2"))
    assert not again.assigned and "is not idle" in again.message and "lab/phone1" in again.message
    assert stats(idle.address).device == "phone1"
    assert idle.terminate() == 0
    log = idle.log()
    assert "arcoord.decoder assigned to lab/phone1" in log and "stopped while idle" not in log


def test_a_pooled_selector_is_assigned_its_device_and_engines(pooled, router_endpoint):
    """The selector warms (its learned policy's imports) idle and, once assigned, serves the device's engines."""
    idle = pooled("arcoord.selector", ARCOORD_SELECTOR_MODEL="shipped")
    idle.wait_warm()
    assert_idle(idle)
    assert stats(idle.address).service == "arcoord.selector"
    env = {"ARCOORD_SPACE": "lab", "ARCOORD_DEVICE": "phone3", "ARCOORD_ENGINES": "vio",
           "ARCOORD_CALIBRATION": CALIBRATION, "ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": router_endpoint}
    bad = assign(idle.address, {**env, "ARCOORD_ENGINES": "vio,bad engine"})  # fmt: skip
    assert not bad.assigned and "ARCOORD_ENGINES" in bad.message
    assert_idle(idle)
    reply = assign(idle.address, env)
    assert reply.assigned, reply.message
    wait_healthy(idle.address, timeout_s=30)
    reply = stats(idle.address)
    assert (reply.service, reply.space, reply.device) == ("selector", "lab", "phone3")
    assert configure(idle.address, {}).params["engines"] == "vio"
    assert idle.connected_to(port_of(router_endpoint))
    assert idle.terminate() == 0


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict:
    """A bus CA's certificates: the router's, the orchestrator's, a pooled process's, a decoder's, an engine's."""
    folder = tmp_path_factory.mktemp("pki")
    ca = BusCA.create()
    names = ("router", "orchestrator", "pool", "decoder.lab.phone1", "engine.lab.phone1.vio")
    return {cn: ca.issue(folder, cn) for cn in names}


def test_on_a_tls_bus_only_the_orchestrator_may_assign(pooled, pki):
    """With a bus certificate (the pool's) its control server is mutual TLS: any certificate of the bus CA may ask
    the health check, only the orchestrator's may call Assign or Stats (others get PERMISSION_DENIED, and it stays
    idle); assigned by the orchestrator with its role's certificate, it joins the TLS bus and serves."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    as_bus = {cn: client_settings(endpoint, **identity.bus_fields()) for cn, identity in pki.items()}
    with open_router(endpoint, **pki["router"].bus_fields()):
        idle = pooled("arcoord.decoder", ARCOORD_BUS__MODE="client", ARCOORD_BUS__CONNECT=endpoint,
                      **pki["pool"].env())  # fmt: skip
        idle.wait_warm(tls=as_bus["engine.lab.phone1.vio"])  # the health check: any certificate of the CA
        env = {**decoder_env(), **pki["decoder.lab.phone1"].env()}
        for caller in ("engine.lab.phone1.vio", "pool", "decoder.lab.phone1"):
            with pytest.raises(grpc.RpcError) as refused:
                assign(idle.address, env, tls=as_bus[caller])
            assert refused.value.code() is grpc.StatusCode.PERMISSION_DENIED, caller
            with pytest.raises(grpc.RpcError) as refused:
                stats(idle.address, tls=as_bus[caller])
            assert refused.value.code() is grpc.StatusCode.PERMISSION_DENIED, caller
        with pytest.raises(grpc.RpcError):  # no certificate: no TLS session at all
            assign(idle.address, env, timeout_s=2)
        assert_idle(idle, tls=as_bus["engine.lab.phone1.vio"])
        assert stats(idle.address, tls=as_bus["orchestrator"]).device == ""

        reply = assign(idle.address, env, tls=as_bus["orchestrator"])
        assert reply.assigned, reply.message
        wait_healthy(idle.address, timeout_s=30, tls=as_bus["orchestrator"])
        assert stats(idle.address, tls=as_bus["orchestrator"]).device == "phone1"
        assert idle.connected_to(port_of(endpoint))
        with pytest.raises(grpc.RpcError) as refused:
            stats(idle.address, tls=as_bus["decoder.lab.phone1"])
        assert refused.value.code() is grpc.StatusCode.PERMISSION_DENIED
        assert idle.terminate() == 0


def test_a_control_server_built_without_assign_refuses_assign():
    """In process: a server started for its service (no ``assign=``) refuses Assign saying what it serves and
    reports no pool health; one with ``assign=`` takes one assignment, refuses the callback's errors, then is no
    longer idle."""
    service = ControlServer("decoder", "lab", "phone1", {"keyframe_request_interval_s": "1.0"})
    globalmap = ControlServer("globalmap", "lab")
    taken: list[dict] = []

    def take(env: dict[str, str]) -> None:
        if "ARCOORD_DEVICE" not in env:
            raise ValueError("no device")
        taken.append(env)

    idle = ControlServer("arcoord.decoder", assign=take)
    try:
        reply = assign(service.address, decoder_env())
        assert not reply.assigned and reply.message == "decoder is not idle: it serves lab/phone1"
        reply = assign(globalmap.address, {"ARCOORD_SPACE": "lab"})
        assert not reply.assigned and reply.message == "globalmap is not idle: it serves lab"
        assert stats(service.address).device == "phone1"  # its identity is untouched
        assert health(service.address, POOL_SERVICE) is None  # NOT_FOUND: it never was a pooled one

        idle.set_warm()
        assert health(idle.address, POOL_SERVICE) == SERVING
        reply = assign(idle.address, {"ARCOORD_SPACE": "lab"})
        assert not reply.assigned and reply.message == "no device"
        assert health(idle.address, POOL_SERVICE) == SERVING
        assert assign(idle.address, decoder_env()).assigned
        assert health(idle.address, POOL_SERVICE) == NOT_SERVING
        assert not assign(idle.address, decoder_env(device="phone2")).assigned
        assert taken == [decoder_env()]
    finally:
        for server in (service, globalmap, idle):
            server.stop(0)

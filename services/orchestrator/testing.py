"""Test helpers: a stand-in for one device's pipeline containers and for its space's global map container (real
gRPC ControlServers), and an orchestrator over the static backend that finds them, for tests of what talks to the
orchestrator's API (SDK, simulator).

    with static_orchestrator("demo", "phone1", token_secret=secret) as (runner, pipeline):
        reply = register(runner.url, "demo", "phone1", calibration, engines="none", admin_token=ADMIN_TOKEN)
"""

from __future__ import annotations

import contextlib
import secrets
import time
from collections.abc import Iterator

import psutil

from arcoord.common.bus import client_settings, open_router
from arcoord.common.control import ControlServer
from arcoord.common.net import free_port
from arcoord.orchestrator.backends.base import ENGINE_PRESETS
from arcoord.orchestrator.service import OrchestratorRunner
from arcoord.orchestrator.settings import OrchestratorSettings

ADMIN_TOKEN = secrets.token_hex(32)  # random per test run: the orchestrator refuses weak or published tokens


def pid_alive(pid: int) -> bool:
    """Whether ``pid`` is a running process (a zombie, ended but not reaped, is not)."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def wait_for(predicate, timeout_s: float = 20.0, what: str = "condition"):
    """``predicate()``'s first truthy value, polled every 0.1 s (AssertionError after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


class StandInPipeline:
    """One real ControlServer (Control + grpc.health.v1) per service of a device, as its containers run them.

    They start NOT_SERVING, like the services; ``serve()`` makes them report SERVING.
    """

    def __init__(self, space: str, device: str, preset: str = "none", tls: dict | None = None):
        """``tls``: service name -> the ``BusSettings`` whose certificate its server presents (mutual TLS)."""
        engines = ENGINE_PRESETS[preset]
        self.preset = preset
        tls = tls or {}
        self.servers = {"decoder": ControlServer("decoder", space, device, {"keyframe_request_interval_s": "1.0"},
                                                 tls=tls.get("decoder"))}  # fmt: skip
        for engine in engines:
            name = f"engine:{engine}"
            self.servers[name] = ControlServer(name, space, device, {"engine": engine}, tls=tls.get(name))
        self.servers["selector"] = ControlServer("selector", space, device, {"engines": ",".join(engines)},
                                                 tls=tls.get("selector"))  # fmt: skip

    @property
    def setting(self) -> str:
        """ARCOORD_STATIC_SERVICES naming these servers."""
        return ",".join(f"{name}={server.address}" for name, server in self.servers.items())

    def serve(self, serving: bool = True) -> StandInPipeline:
        for server in self.servers.values():
            server.set_serving(serving)
        return self

    def stop(self) -> None:
        for server in self.servers.values():
            server.stop(0)

    def __enter__(self) -> StandInPipeline:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class StandInGlobalMap:
    """A real ControlServer (Control + grpc.health.v1) where compose runs a space's global map, SERVING from the
    start (its container runs whether a device is registered or not). It serves no GlobalMap service."""

    def __init__(self, space: str, tls=None):
        self.space = space
        self.server = ControlServer("globalmap", space, "", {"max_keyframes_per_map": "2000"}, tls=tls)
        self.server.set_serving(True)

    @property
    def setting(self) -> str:
        """ARCOORD_STATIC_GLOBALMAPS naming this server."""
        return f"{self.space}={self.server.address}"

    def stop(self) -> None:
        self.server.stop(0)

    def __enter__(self) -> StandInGlobalMap:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def static_orchestrator(
    space: str, device: str, preset: str = "none", admin_token: str = ADMIN_TOKEN, **settings
) -> Iterator[tuple[OrchestratorRunner, StandInPipeline]]:
    """A served orchestrator (ephemeral port) whose static backend admits ``space/device`` with the engines of
    ``preset``, at a serving ``StandInPipeline`` (and the space's ``StandInGlobalMap``); ``settings``
    (``token_secret`` at least) go to its settings. It announces admissions on ``settings["bus"]`` (the bus of the
    gateway the device connects to), else on a loopback router of its own."""
    with contextlib.ExitStack() as stack:
        pipeline = stack.enter_context(StandInPipeline(space, device, preset))
        globalmap = stack.enter_context(StandInGlobalMap(space))
        if "bus" not in settings:
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            stack.enter_context(open_router(endpoint))
            settings["bus"] = client_settings(endpoint)
        pipeline.serve()
        values = dict(
            api_port=0, backend="static", admin_token=admin_token, default_engines=preset,
            static_device=f"{space}/{device}", static_services=pipeline.setting,
            static_globalmaps=globalmap.setting, start_timeout_s=5.0,
        )
        runner = stack.enter_context(OrchestratorRunner(OrchestratorSettings(**(values | settings))))
        yield runner, pipeline

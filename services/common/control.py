"""gRPC control of a per-device service: Configure, Stats, and the standard grpc.health.v1 health check.

The service side (``ControlServer``) is the same for every service; what a service lets be changed
at run time is its ``params`` dict and an ``apply`` callback. The client side is what the
orchestrator calls (``wait_healthy``, ``configure``, ``stats``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from arcoord.common.errors import ArcoordError
from arcoord.common.pb import control_pb2, control_pb2_grpc
from arcoord.common.telemetry import metric_values

log = logging.getLogger(__name__)

CONTROL_SERVICE = "arcoord.v1.Control"


class ControlError(ArcoordError):
    """A control call failed or a service did not become healthy."""


class _Servicer(control_pb2_grpc.ControlServicer):
    def __init__(self, server: ControlServer):
        self._server = server

    def Configure(self, request, context):
        return self._server.configure(dict(request.params))

    def Stats(self, request, context):
        s = self._server
        return control_pb2.StatsReply(
            service=s.service, space=s.space, device=s.device, uptime_s=time.monotonic() - s.started,
            values=metric_values(),
        )


class ControlServer:
    """A running gRPC server with Control and Health for one service; ``stop()`` ends it."""

    def __init__(
        self,
        service: str,
        space: str = "",
        device: str = "",
        params: dict[str, str] | None = None,
        apply: Callable[[dict[str, str]], None] | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        servicers: Sequence[Callable[[grpc.Server], None]] = (),
    ):
        """``servicers``: more gRPC services beside Control and Health, each added by its ``add_*_to_server``."""
        self.service, self.space, self.device = service, space, device
        self.params = dict(params or {})
        self._apply = apply
        self._lock = threading.Lock()
        self.started = time.monotonic()
        self._grpc = grpc.server(futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix=f"{service}-grpc"))
        control_pb2_grpc.add_ControlServicer_to_server(_Servicer(self), self._grpc)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._grpc)
        for add in servicers:
            add(self._grpc)
        self.port = self._grpc.add_insecure_port(f"{host}:{port}")
        if self.port == 0:
            raise ControlError(f"{service}: cannot bind gRPC control to {host}:{port}")
        self.address = f"{host}:{self.port}"
        self._grpc.start()
        self.set_serving(False)

    def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", CONTROL_SERVICE):
            self.health.set(name, status)

    def configure(self, changes: dict[str, str]) -> control_pb2.ConfigureReply:
        unknown = sorted(set(changes) - set(self.params))
        if unknown:
            return control_pb2.ConfigureReply(
                applied=False, message=f"unknown parameters: {', '.join(unknown)}", params=self.params
            )
        with self._lock:
            candidate = {**self.params, **changes}
            try:
                if self._apply is not None:
                    self._apply(dict(changes))
            except (ValueError, ArcoordError) as exc:
                return control_pb2.ConfigureReply(applied=False, message=str(exc), params=self.params)
            self.params = candidate
        log.info("%s configured: %s", self.service, changes)
        return control_pb2.ConfigureReply(applied=True, message="ok", params=self.params)

    def stop(self, grace_s: float = 1.0) -> None:
        self.set_serving(False)
        self._grpc.stop(grace_s).wait()


def wait_healthy(address: str, timeout_s: float = 30.0, service: str = CONTROL_SERVICE) -> None:
    """Block until ``address`` reports SERVING for ``service``; ``ControlError`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with grpc.insecure_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=1.0)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
                last = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
            except grpc.RpcError as exc:
                last = exc.code().name
            time.sleep(0.1)
    raise ControlError(f"{address} not healthy after {timeout_s:.0f} s (last: {last})")


def configure(address: str, params: dict[str, str], timeout_s: float = 5.0) -> control_pb2.ConfigureReply:
    with grpc.insecure_channel(address) as channel:
        return control_pb2_grpc.ControlStub(channel).Configure(
            control_pb2.ConfigureRequest(params=params), timeout=timeout_s
        )


def stats(address: str, timeout_s: float = 5.0) -> control_pb2.StatsReply:
    with grpc.insecure_channel(address) as channel:
        return control_pb2_grpc.ControlStub(channel).Stats(control_pb2.StatsRequest(), timeout=timeout_s)

"""gRPC control of a per-device service: Configure, Stats, Assign, and the standard grpc.health.v1 health check.

The service side (``ControlServer``) is the same for every service; what a service lets be changed
at run time is its ``params`` dict and an ``apply`` callback. The client side is what the
orchestrator calls (``wait_healthy``, ``configure``, ``stats``, ``assign``).

A service started idle for a warm pool (``arcoord.common.service.serve_pooled``) has a control server with no
identity and an ``assign`` callback: ``Assign`` hands it the variables it would have been started with, once.

On a bus with certificates (``BusSettings.tls``) control is mutual TLS with the same certificates: a caller
needs one of the bus's CA, and every method but the health check needs the orchestrator's
(``CONTROL_CALLER``), so a compromised engine cannot reconfigure another device's services.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent import futures
from pathlib import Path
from typing import TYPE_CHECKING

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from arcoord.common.errors import ArcoordError
from arcoord.common.pb import control_pb2, control_pb2_grpc
from arcoord.common.telemetry import metric_values

if TYPE_CHECKING:
    from arcoord.common.settings import BusSettings

log = logging.getLogger(__name__)

CONTROL_SERVICE = "arcoord.v1.Control"
POOL_SERVICE = "arcoord.v1.Pool"  # SERVING while an idle pooled service is warm and has no identity yet
CONTROL_CALLER = "orchestrator"  # busacl.ORCHESTRATOR: the common name that may call more than the health check
_HEALTH_METHODS = "/grpc.health.v1.Health/"


def _pem(path: str) -> bytes:
    return Path(path).read_bytes()


def channel(address: str, tls: BusSettings | None = None, tls_name: str = "") -> grpc.Channel:
    """A channel to a control server: mutual TLS with ``tls``'s certificate when it has one, else plain.
    ``tls_name``: the name the server's certificate must hold, where it is not ``address``'s host (a pod's
    certificate is issued before the pod has an address)."""
    if tls is None or not tls.tls:
        return grpc.insecure_channel(address)
    credentials = grpc.ssl_channel_credentials(_pem(tls.tls_ca), _pem(tls.tls_key), _pem(tls.tls_cert))
    options = [("grpc.ssl_target_name_override", tls_name)] if tls_name else None
    return grpc.secure_channel(address, credentials, options=options)


class _Callers(grpc.ServerInterceptor):
    """Lets only ``CONTROL_CALLER`` call methods other than the health check (the TLS layer checked the CA)."""

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None or handler_call_details.method.startswith(_HEALTH_METHODS):
            return handler
        kind = next(k for k in ("unary_unary", "unary_stream", "stream_unary", "stream_stream")
                    if getattr(handler, k) is not None)  # fmt: skip
        behaviour = getattr(handler, kind)

        def checked(request, context):
            names = context.auth_context().get("x509_common_name", [])
            if CONTROL_CALLER.encode() not in names:
                context.abort(grpc.StatusCode.PERMISSION_DENIED, f"only the {CONTROL_CALLER} may call this")
            return behaviour(request, context)

        return getattr(grpc, f"{kind}_rpc_method_handler")(
            checked, request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )  # fmt: skip


class ControlError(ArcoordError):
    """A control call failed or a service did not become healthy."""


class _Servicer(control_pb2_grpc.ControlServicer):
    def __init__(self, server: ControlServer):
        self._server = server

    def Configure(self, request, context):
        return self._server.configure(dict(request.params))

    def Assign(self, request, context):
        return self._server.assign(dict(request.env))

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
        tls: BusSettings | None = None,
        assign: Callable[[dict[str, str]], None] | None = None,
    ):
        """``servicers``: more gRPC services beside Control and Health, each added by its ``add_*_to_server``;
        ``tls``: bus settings whose certificate (if any) the server presents and whose CA its callers need;
        ``assign``: an idle pooled service's taking of its identity (raises ``ValueError`` or ``ArcoordError`` to
        refuse it); without it, Assign is refused."""
        self.service, self.space, self.device = service, space, device
        self.params = dict(params or {})
        self._apply = apply
        self._assign = assign
        self._lock = threading.Lock()
        self.started = time.monotonic()
        secure = tls is not None and tls.tls
        self._grpc = grpc.server(
            futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix=f"{service}-grpc"),
            interceptors=[_Callers()] if secure else None,
        )
        control_pb2_grpc.add_ControlServicer_to_server(_Servicer(self), self._grpc)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._grpc)
        for add in servicers:
            add(self._grpc)
        if secure:
            credentials = grpc.ssl_server_credentials(
                [(_pem(tls.tls_key), _pem(tls.tls_cert))], root_certificates=_pem(tls.tls_ca),
                require_client_auth=True,
            )  # fmt: skip
            self.port = self._grpc.add_secure_port(f"{host}:{port}", credentials)
        else:
            self.port = self._grpc.add_insecure_port(f"{host}:{port}")
        if self.port == 0:
            raise ControlError(f"{service}: cannot bind gRPC control to {host}:{port}")
        self.address = f"{host}:{self.port}"
        self._grpc.start()
        self.set_serving(False)

    def assume(
        self, service: str, space: str, device: str, params: dict[str, str] | None,
        apply: Callable[[dict[str, str]], None] | None,
    ) -> None:  # fmt: skip
        """Take the identity and parameters of the service an idle server now serves (after ``assign``)."""
        with self._lock:
            self.service, self.space, self.device = service, space, device
            self.params, self._apply = dict(params or {}), apply

    def assign(self, env: dict[str, str]) -> control_pb2.AssignReply:
        with self._lock:
            if self._assign is None:
                served = f"{self.space}/{self.device}" if self.device else self.space
                return control_pb2.AssignReply(assigned=False, message=f"{self.service} is not idle: it serves "
                                               f"{served or 'what it was started for'}")  # fmt: skip
            try:
                self._assign(env)
            except (ValueError, ArcoordError) as exc:
                return control_pb2.AssignReply(assigned=False, message=str(exc))
            self._assign = None
        self.health.set(POOL_SERVICE, health_pb2.HealthCheckResponse.NOT_SERVING)
        return control_pb2.AssignReply(assigned=True, message="ok")

    def set_warm(self) -> None:
        """Report an idle pooled server ready for Assign (``POOL_SERVICE`` SERVING)."""
        self.health.set(POOL_SERVICE, health_pb2.HealthCheckResponse.SERVING)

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


def wait_healthy(
    address: str, timeout_s: float = 30.0, service: str = CONTROL_SERVICE, tls: BusSettings | None = None
) -> None:
    """Block until ``address`` reports SERVING for ``service``; ``ControlError`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with channel(address, tls) as open_channel:
        stub = health_pb2_grpc.HealthStub(open_channel)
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


def configure(
    address: str, params: dict[str, str], timeout_s: float = 5.0, tls: BusSettings | None = None, tls_name: str = ""
) -> control_pb2.ConfigureReply:
    with channel(address, tls, tls_name) as open_channel:
        return control_pb2_grpc.ControlStub(open_channel).Configure(
            control_pb2.ConfigureRequest(params=params), timeout=timeout_s
        )


def assign(
    address: str, env: dict[str, str], timeout_s: float = 5.0, tls: BusSettings | None = None
) -> control_pb2.AssignReply:
    with channel(address, tls) as open_channel:
        return control_pb2_grpc.ControlStub(open_channel).Assign(control_pb2.AssignRequest(env=env), timeout=timeout_s)


def stats(
    address: str, timeout_s: float = 5.0, tls: BusSettings | None = None, tls_name: str = ""
) -> control_pb2.StatsReply:
    with channel(address, tls, tls_name) as open_channel:
        return control_pb2_grpc.ControlStub(open_channel).Stats(control_pb2.StatsRequest(), timeout=timeout_s)

"""Admission of devices: the registrations the orchestrator holds, in front of a backend.

A registration reserves the device id, starts its services on the backend, and issues the session
(id, token, key) the device presents to the gateway. The token is a JWT the gateway verifies with the
shared secret; the session key is derived from the secret and the session id, never stored.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import grpc
from prometheus_client import Counter, Gauge

from arcoord.common import auth
from arcoord.common.control import ControlError, configure, stats
from arcoord.common.pb import control_pb2
from arcoord.orchestrator.backends.base import (
    Backend,
    CapacityError,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    ServiceNotServingError,
    ServiceState,
    UnknownDeviceError,
)
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)

REGISTRATIONS = Counter(
    "arcoord_orchestrator_registrations_total",
    "Device registrations by result (admitted, conflict, full, failed)",
    ["result"],
)
DEVICES = Gauge("arcoord_orchestrator_devices", "Devices registered now")
UNREGISTRATIONS = Counter("arcoord_orchestrator_unregistrations_total", "Devices stopped through the API")


@dataclass(frozen=True)
class Registration:
    spec: DeviceSpec
    session_id: int
    registered_at: float  # Unix seconds
    expires_at: float  # Unix seconds: the token's exp


@dataclass(frozen=True)
class Admission:
    """What a successful registration hands back to the device (once: the token is not kept)."""

    registration: Registration
    handle: DeviceHandle
    token: str
    session_key: bytes


class DeviceRegistry:
    """Registrations by device id; thread-safe. ``close()`` stops every device."""

    def __init__(self, backend: Backend, settings: OrchestratorSettings):
        self.backend = backend
        self._settings = settings
        self._registrations: dict[DeviceId, Registration] = {}
        self._reserved: set[DeviceId] = set()
        self._lock = threading.Lock()
        DEVICES.set_function(lambda: len(self._registrations))

    def register(self, spec: DeviceSpec) -> Admission:
        device_id = spec.id
        with self._lock:
            if device_id in self._registrations or device_id in self._reserved:
                REGISTRATIONS.labels("conflict").inc()
                raise DeviceExistsError(f"device {device_id} is already registered")
            if len(self._registrations) + len(self._reserved) >= self._settings.max_devices:
                REGISTRATIONS.labels("full").inc()
                raise CapacityError(f"this orchestrator serves at most {self._settings.max_devices} devices")
            self._reserved.add(device_id)
        try:
            grant = auth.issue_session(
                self._settings.token_secret, spec.space, spec.device, ttl_s=self._settings.token_ttl_s
            )
            try:
                handle = self.backend.start_device(spec)
            except Exception:
                REGISTRATIONS.labels("failed").inc()
                raise
            registration = Registration(spec, grant.session_id, time.time(), float(grant.expires_at))
            with self._lock:
                self._registrations[device_id] = registration
            REGISTRATIONS.labels("admitted").inc()
            log.info("registered %s (preset %s, session %d)", device_id, spec.preset, grant.session_id)
            return Admission(registration, handle, grant.token, grant.session_key)
        finally:
            with self._lock:
                self._reserved.discard(device_id)

    def unregister(self, device_id: DeviceId) -> None:
        with self._lock:
            registration = self._registrations.pop(device_id, None)
        if registration is None:
            raise UnknownDeviceError(f"no device {device_id}")
        self.backend.stop_device(device_id)
        UNREGISTRATIONS.inc()
        log.info("unregistered %s", device_id)

    def get(self, device_id: DeviceId) -> tuple[Registration, DeviceHandle]:
        with self._lock:
            registration = self._registrations.get(device_id)
        if registration is None:
            raise UnknownDeviceError(f"no device {device_id}")
        return registration, self.backend.status(device_id)

    def list(self) -> list[tuple[Registration, DeviceHandle]]:
        with self._lock:
            registrations = dict(self._registrations)
        handles = {handle.id: handle for handle in self.backend.list()}
        return [(r, handles[i]) for i, r in registrations.items() if i in handles]

    def stats(self, handle: DeviceHandle) -> dict[str, control_pb2.StatsReply | str]:
        """Each serving service's Stats over gRPC (or why there are none)."""
        out: dict[str, control_pb2.StatsReply | str] = {}
        for service in handle.services:
            if service.state is not ServiceState.SERVING:
                out[service.name] = f"not serving ({service.state.value})"
                continue
            try:
                out[service.name] = stats(service.grpc, timeout_s=2.0)
            except grpc.RpcError as exc:  # one unreachable service must not hide the others
                out[service.name] = f"stats failed: {exc.code().name}"
        return out

    def configure(self, device_id: DeviceId, service: str, params: dict[str, str]) -> control_pb2.ConfigureReply:
        """Forward ``params`` to ``service`` of the device over gRPC Configure."""
        _, handle = self.get(device_id)
        target = handle.service(service)
        if target.state is not ServiceState.SERVING:
            raise ServiceNotServingError(f"{device_id}: {service} is {target.state.value}, not serving")
        try:
            return configure(target.grpc, params)
        except grpc.RpcError as exc:
            raise ControlError(f"{device_id}: {service} ({target.grpc}) Configure failed: {exc.code().name}") from None

    def close(self) -> None:
        with self._lock:
            self._registrations.clear()
        self.backend.close()

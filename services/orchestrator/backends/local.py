"""The local backend: each per-device service is an OS process on this host.

For a device it starts the decoder, one engine process per engine of the preset, and the selector,
each in its own process group with its output in ``<run_dir>/<space>/<device>/<service>.log``, on free
ports it allocates; it returns once every one reports SERVING on its gRPC health check. A watcher
notices a service that ends on its own (a crash of a native library, say): it is logged once, counted,
and started again with the same ports and settings and the next ``ARCOORD_GENERATION`` (an engine
starts a new map epoch from it), at most ``restart_limit`` times within ``restart_window_s``; beyond
that it stays ``exited`` and the device ``degraded``. Stopping a device sends SIGTERM, and SIGKILL
after ``stop_grace_s``.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client import Counter, Histogram

from arcoord.common.control import ControlError, wait_healthy
from arcoord.common.errors import OrchestratorError
from arcoord.orchestrator.backends.base import (
    Backend,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    ServiceState,
    ServiceStatus,
    StartError,
    UnknownDeviceError,
    device_plan,
)
from arcoord.orchestrator.processes import ChildProcess, PortAllocator, stop_all
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)

SERVICE_EXITS = Counter(
    "arcoord_orchestrator_service_exits_total",
    "Per-device services that ended on their own (not stopped by the orchestrator)",
    ["space", "device", "service"],
)
DEVICE_START_SECONDS = Histogram(
    "arcoord_orchestrator_device_start_seconds",
    "Time from starting a device's services until all report SERVING",
    ["backend"],
    buckets=(0.5, 1, 2, 3, 5, 8, 13, 20, 30, 60),
)

SERVICE_RESTARTS = Counter(
    "arcoord_orchestrator_service_restarts_total",
    "Per-device services started again after they ended on their own",
    ["space", "device", "service"],
)

WATCH_INTERVAL_S = 0.25


@dataclass
class _Service:
    name: str
    process: ChildProcess
    grpc_port: int
    metrics_port: int
    host: str
    module: str = ""
    env: dict[str, str] = field(default_factory=dict)
    state: ServiceState = ServiceState.STARTING
    exit_code: int | None = None
    generation: int = 0  # how many times it was started again
    restarted_at: list[float] = field(default_factory=list)  # monotonic times of its restarts
    serving_deadline: float = 0.0  # while restarting: when it must be SERVING again

    @property
    def grpc(self) -> str:
        return f"{self.host}:{self.grpc_port}"

    def snapshot(self) -> ServiceStatus:
        return ServiceStatus(
            name=self.name,
            grpc=self.grpc,
            metrics_port=self.metrics_port,
            state=self.state,
            pid=self.process.pid,
            exit_code=self.exit_code,
            log_path=str(self.process.log_path),
            restarts=self.generation,
        )


@dataclass
class _Device:
    spec: DeviceSpec
    services: list[_Service]
    started_at: float = field(default_factory=time.time)

    def snapshot(self) -> DeviceHandle:
        return DeviceHandle(self.spec.id, self.spec, [s.snapshot() for s in self.services], self.started_at)


_PORT_CLASH = "Address already in use"  # what a child's log ends with when its port was taken meanwhile


class LocalBackend(Backend):
    name = "local"

    def __init__(self, settings: OrchestratorSettings):
        self._settings = settings
        self.run_dir = Path(settings.run_dir or tempfile.mkdtemp(prefix="arcoord-run-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._ports = PortAllocator(settings.host)
        self._devices: dict[DeviceId, _Device] = {}
        self._starting: set[DeviceId] = set()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._watcher = threading.Thread(target=self._watch, name="arcoord-local-watcher", daemon=True)
        self._watcher.start()

    # -- Backend -------------------------------------------------------------------------------------

    def start_device(self, spec: DeviceSpec) -> DeviceHandle:
        device_id = spec.id
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the local backend is closed")
            if device_id in self._devices or device_id in self._starting:
                raise DeviceExistsError(f"device {device_id} is already running")
            self._starting.add(device_id)
        try:
            started = time.monotonic()
            for attempt in (1, 2):
                device = _Device(spec, self._spawn(spec))
                try:
                    self._wait_serving(device, started + self._settings.start_timeout_s)
                    break
                except StartError as exc:
                    self._stop(device)
                    # A port handed out free can be taken before the child binds it (another process's
                    # ephemeral port, a Zenoh peer's listener): once, start again on fresh ports.
                    if attempt == 2 or _PORT_CLASH not in str(exc):
                        raise
                    log.warning("%s: a port was taken before its service bound it; starting again", device_id)
            DEVICE_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            with self._lock:
                self._devices[device_id] = device
            log.info(
                "%s started in %.1f s: %s",
                device_id,
                time.monotonic() - started,
                ", ".join(f"{s.name} (pid {s.process.pid}, grpc {s.grpc})" for s in device.services),
            )
            return device.snapshot()
        finally:
            with self._lock:
                self._starting.discard(device_id)

    def stop_device(self, device_id: DeviceId) -> None:
        with self._lock:
            device = self._devices.pop(device_id, None)
        if device is None:
            raise UnknownDeviceError(f"no device {device_id}")
        self._stop(device)
        log.info("%s stopped", device_id)

    def status(self, device_id: DeviceId) -> DeviceHandle:
        with self._lock:
            device = self._devices.get(device_id)
            if device is None:
                raise UnknownDeviceError(f"no device {device_id}")
            return device.snapshot()

    def list(self) -> list[DeviceHandle]:
        with self._lock:
            return [device.snapshot() for device in self._devices.values()]

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            devices = list(self._devices.values())
            self._devices.clear()
        for device in devices:
            self._stop(device)
        self._watcher.join(timeout=2.0)

    # -- processes -----------------------------------------------------------------------------------

    def _spawn(self, spec: DeviceSpec) -> list[_Service]:
        s = self._settings
        folder = self.run_dir / spec.space / spec.device
        services: list[_Service] = []
        try:
            for plan in device_plan(spec, s):
                grpc_port, metrics_port = self._ports.allocate(), self._ports.allocate()
                env = {
                    "ARCOORD_SPACE": spec.space,
                    "ARCOORD_DEVICE": spec.device,
                    "ARCOORD_HOST": s.host,
                    "ARCOORD_GRPC_PORT": str(grpc_port),
                    "ARCOORD_METRICS_PORT": str(metrics_port),
                    "ARCOORD_LOG_LEVEL": s.child_log_level,
                    # Peers that find each other through the router and then talk directly: one TCP hop
                    # less than clients routed through it (bus hop p50 0.3-0.9 ms instead of 0.5-1.1 ms
                    # in `arcoord bench latency`, 2 cores).
                    "ARCOORD_BUS__MODE": "peer",
                    "ARCOORD_BUS__LISTEN": f"tcp/{s.host}:0",
                    "ARCOORD_BUS__CONNECT": s.bus.connect,
                    "ARCOORD_BUS__SHARED_MEMORY": str(s.bus.shared_memory).lower(),
                    "ARCOORD_GENERATION": "0",
                    **plan.env,
                }
                log_path = folder / f"{plan.name.replace(':', '-')}.log"
                try:
                    process = ChildProcess(plan.name, s.python, plan.module, env, log_path)
                except OrchestratorError as exc:
                    self._ports.release(grpc_port)
                    self._ports.release(metrics_port)
                    raise StartError(f"{spec.id}: {exc}") from None
                services.append(_Service(plan.name, process, grpc_port, metrics_port, s.host, plan.module, env))
        except StartError:
            self._stop(_Device(spec, services))
            raise
        return services

    def _wait_serving(self, device: _Device, deadline: float) -> None:
        """Every service SERVING before ``deadline``, else ``StartError`` naming the first one that is not."""
        for service in device.services:
            while True:
                code = service.process.poll()
                if code is not None:
                    service.state, service.exit_code = ServiceState.EXITED, code
                    raise StartError(
                        f"{device.spec.id}: {service.name} exited with code {code} before serving; "
                        f"its log ({service.process.log_path}) ends:\n{service.process.log_tail()}"
                    )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StartError(
                        f"{device.spec.id}: {service.name} not SERVING after {self._settings.start_timeout_s:.0f} s; "
                        f"its log ({service.process.log_path}) ends:\n{service.process.log_tail()}"
                    )
                try:
                    wait_healthy(service.grpc, timeout_s=min(1.0, remaining))
                except ControlError:
                    continue
                service.state = ServiceState.SERVING
                break

    def _stop(self, device: _Device) -> None:
        for service in device.services:
            if service.state in (ServiceState.STARTING, ServiceState.SERVING):
                service.state = ServiceState.STOPPED
        stop_all([s.process for s in device.services], self._settings.stop_grace_s)
        for service in device.services:
            if service.exit_code is None:
                service.exit_code = service.process.poll()
            self._ports.release(service.grpc_port)
            self._ports.release(service.metrics_port)

    def _watch(self) -> None:
        while not self._closed.wait(WATCH_INTERVAL_S):
            with self._lock:
                devices = list(self._devices.values())
            for device in devices:
                for service in device.services:
                    if service.state is ServiceState.SERVING:
                        self._check_exit(device, service)
                    elif service.state is ServiceState.RESTARTING:
                        self._check_restarted(device, service)

    def _check_exit(self, device: _Device, service: _Service) -> None:
        code = service.process.poll()
        if code is None:
            return
        with self._lock:
            if self._devices.get(device.spec.id) is not device or service.state is not ServiceState.SERVING:
                return  # being stopped on purpose
            service.state, service.exit_code = ServiceState.EXITED, code
        SERVICE_EXITS.labels(device.spec.space, device.spec.device, service.name).inc()
        now = time.monotonic()
        recent = [t for t in service.restarted_at if now - t < self._settings.restart_window_s]
        restart = len(recent) < self._settings.restart_limit
        window_s = self._settings.restart_window_s
        log.warning(
            "%s: %s (pid %d) exited with code %d (%s); its log (%s) ends:\n%s",
            device.spec.id,
            service.name,
            service.process.pid,
            code,
            "starting it again" if restart else f"{len(recent)} restarts within {window_s:.0f} s: left exited",
            service.process.log_path,
            service.process.log_tail(),
        )
        if restart:
            self._restart(device, service, now)

    def _restart(self, device: _Device, service: _Service, now: float) -> None:
        service.generation += 1
        service.restarted_at.append(now)
        service.env["ARCOORD_GENERATION"] = str(service.generation)
        try:
            process = ChildProcess(
                service.name, self._settings.python, service.module, service.env, service.process.log_path
            )
        except OrchestratorError as exc:
            log.warning("%s: %s not started again: %s", device.spec.id, service.name, exc)
            return
        with self._lock:
            if self._devices.get(device.spec.id) is not device:  # stopped meanwhile
                process.stop(self._settings.stop_grace_s)
                return
            service.process, service.exit_code = process, None
            service.state = ServiceState.RESTARTING
            service.serving_deadline = now + self._settings.start_timeout_s
        SERVICE_RESTARTS.labels(device.spec.space, device.spec.device, service.name).inc()

    def _check_restarted(self, device: _Device, service: _Service) -> None:
        code = service.process.poll()
        serving = False
        if code is None:
            try:
                wait_healthy(service.grpc, timeout_s=0.2)
                serving = True
            except ControlError:
                if time.monotonic() < service.serving_deadline:
                    return
        with self._lock:
            if self._devices.get(device.spec.id) is not device or service.state is not ServiceState.RESTARTING:
                return
            if serving:
                service.state = ServiceState.SERVING
                log.info(
                    "%s: %s serving again (pid %d, generation %d)",
                    device.spec.id,
                    service.name,
                    service.process.pid,
                    service.generation,
                )
                return
            service.state = ServiceState.SERVING  # let _check_exit count it and decide on another restart
        if code is None:  # alive but not serving in time: end it, the next check restarts it
            service.process.stop(self._settings.stop_grace_s)

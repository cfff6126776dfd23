"""The static backend: one device whose services already run elsewhere (docker compose's pipeline containers).

Nothing is started or stopped here. The backend admits only ``ARCOORD_STATIC_DEVICE`` (``space/device``),
with the engines its pipeline runs; any other registration is refused (``NotServedError``, HTTP 403).
Admitting it waits until every service of ``ARCOORD_STATIC_SERVICES`` (``name=host:port,...``, the names
``device_plan`` uses: ``decoder``, ``engine:<preset>``, ``selector``) reports SERVING on its gRPC health
check, and checks through ``Stats`` that each is the service it is said to be, of that device. While the
device is registered a watcher polls their health: one that stops SERVING is shown ``unhealthy`` (the
device ``degraded``) until it serves again. Unregistering forgets the registration; the containers keep
running, ready for the device's next registration.

What a registration carries that only a service's start-up environment sets (its calibration, the video
size) is not applied: the containers use their own ``ARCOORD_CALIBRATION``. Run-time parameters still pass
through ``configure`` (gRPC Configure), as with any backend.

Spaces: compose runs one global map per space, found at ``ARCOORD_STATIC_GLOBALMAPS`` (``space=host:port,...``;
it must name the static device's space). Starting a space waits until its global map reports SERVING and its
``Stats`` say it is the global map of that space; other spaces are refused (``NotServedError``). Its health is
watched as the device's services are. A space's quotas of anchors are the container's own settings
(``ARCOORD_MAX_ANCHORS``, ``ARCOORD_ANCHOR_TTL_S``), and erasing a space leaves the container's store alone.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from arcoord.common import control
from arcoord.common.control import CONTROL_SERVICE, ControlError, stats, wait_healthy
from arcoord.common.errors import ArcoordError, OrchestratorError
from arcoord.common.keys import check_id
from arcoord.engines import registry as engine_registry
from arcoord.orchestrator.backends.base import (
    GLOBALMAP,
    Backend,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    NotServedError,
    ServiceState,
    ServiceStatus,
    SessionRecord,
    SpaceExistsError,
    SpaceHandle,
    SpaceSpec,
    StartError,
    UnknownDeviceError,
    UnknownSpaceError,
    engines_of,
)
from arcoord.orchestrator.backends.local import DEVICE_START_SECONDS, GLOBALMAP_START_SECONDS
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)

WATCH_INTERVAL_S = 2.0  # health of a registered device's services polled this often
CHECK_TIMEOUT_S = 1.0
ENGINE_PREFIX = "engine:"


@dataclass(frozen=True)
class StaticService:
    name: str  # "decoder", "engine:<preset>", "selector"
    address: str  # host:port of its gRPC Control + health server


def parse_device(text: str) -> DeviceId:
    """``space/device`` of ARCOORD_STATIC_DEVICE."""
    if not text.strip():
        raise OrchestratorError(
            "ARCOORD_STATIC_DEVICE (space/device, e.g. demo/phone1) is required by the static backend"
        )
    space, slash, device = text.strip().partition("/")
    if not slash:
        raise OrchestratorError(f"ARCOORD_STATIC_DEVICE={text!r} is not space/device (e.g. demo/phone1)")
    try:
        check_id(space, "space")
        check_id(device, "device")
    except ArcoordError as exc:
        raise OrchestratorError(f"ARCOORD_STATIC_DEVICE={text!r}: {exc}") from None
    return DeviceId(space, device)


def _address(text: str) -> str | None:
    """``host:port`` if ``text`` is one, else None."""
    host, colon, port = text.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return text


def parse_services(text: str) -> list[StaticService]:
    """``name=host:port,...`` of ARCOORD_STATIC_SERVICES: a decoder, a selector and any engines, each once."""
    if not text.strip():
        raise OrchestratorError(
            "ARCOORD_STATIC_SERVICES (name=host:port,..., e.g. decoder=decoder:7801,selector=selector:7802) is "
            "required by the static backend"
        )
    services: list[StaticService] = []
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        name, equals, address = (s.strip() for s in item.partition("="))
        if not equals or not name or _address(address) is None:
            raise OrchestratorError(
                f"ARCOORD_STATIC_SERVICES: {item!r} is not name=host:port (e.g. decoder=decoder:7801)"
            )
        if name not in ("decoder", "selector"):
            engine = name.removeprefix(ENGINE_PREFIX)
            if not name.startswith(ENGINE_PREFIX) or engine not in engine_registry.presets():
                raise OrchestratorError(
                    f"ARCOORD_STATIC_SERVICES: {name!r} is not a service (decoder, selector, or engine:<preset> "
                    f"of {', '.join(engine_registry.presets())})"
                )
        if any(s.name == name for s in services):
            raise OrchestratorError(f"ARCOORD_STATIC_SERVICES names {name!r} twice")
        services.append(StaticService(name, address))
    missing = [n for n in ("decoder", "selector") if not any(s.name == n for s in services)]
    if missing:
        raise OrchestratorError(f"ARCOORD_STATIC_SERVICES lacks {' and '.join(missing)} (every device needs both)")
    return services


def parse_globalmaps(text: str, device_id: DeviceId) -> dict[str, str]:
    """``space=host:port,...`` of ARCOORD_STATIC_GLOBALMAPS: the global map of each space compose runs, the static
    device's space among them."""
    example = f"{device_id.space}=globalmap:7803"
    maps: dict[str, str] = {}
    for item in (part.strip() for part in text.split(",")):
        if not item:
            continue
        space, equals, address = (s.strip() for s in item.partition("="))
        if not equals or _address(address) is None:
            raise OrchestratorError(f"ARCOORD_STATIC_GLOBALMAPS: {item!r} is not space=host:port (e.g. {example})")
        try:
            check_id(space, "space")
        except ArcoordError as exc:
            raise OrchestratorError(f"ARCOORD_STATIC_GLOBALMAPS: {exc}") from None
        if space in maps:
            raise OrchestratorError(f"ARCOORD_STATIC_GLOBALMAPS names space {space!r} twice")
        maps[space] = address
    if device_id.space not in maps:
        raise OrchestratorError(
            f"ARCOORD_STATIC_GLOBALMAPS (space=host:port,..., e.g. {example}) must name the global map of "
            f"{device_id.space}, the space of ARCOORD_STATIC_DEVICE"
        )
    return maps


class _Space:
    def __init__(self, spec: SpaceSpec, address: str):
        self.spec = spec
        self.address = address
        self.state = ServiceState.SERVING
        self.started_at = time.time()

    def snapshot(self) -> SpaceHandle:
        return SpaceHandle(self.spec, ServiceStatus(GLOBALMAP, self.address, 0, self.state), None, self.started_at)


class _Device:
    def __init__(self, spec: DeviceSpec, services: list[StaticService]):
        self.spec = spec
        self.states = {s.name: ServiceState.SERVING for s in services}
        self.started_at = time.time()


class StaticBackend(Backend):
    name = "static"

    def __init__(self, settings: OrchestratorSettings):
        self._settings = settings
        self.device_id = parse_device(settings.static_device)
        self.services = parse_services(settings.static_services)
        self.engines = tuple(
            s.name.removeprefix(ENGINE_PREFIX) for s in self.services if s.name.startswith(ENGINE_PREFIX)
        )
        self.globalmaps = parse_globalmaps(settings.static_globalmaps, self.device_id)
        self.data_dir = settings.data_dir
        default = engines_of(settings.default_engines)  # checked by the settings
        if sorted(default) != sorted(self.engines):
            log.warning(
                "ARCOORD_DEFAULT_ENGINES=%s starts %s, but the static pipeline runs %s: registrations that name "
                "no engines will be refused", settings.default_engines, ", ".join(default) or "no engine",
                ", ".join(self.engines) or "no engine",
            )
        self._device: _Device | None = None
        self._starting = False
        self._spaces: dict[str, _Space] = {}
        self._spaces_starting: set[str] = set()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        # mutual TLS with the orchestrator's bus certificate when the bus has one (the services' servers follow it)
        tls = settings.bus
        self._channels = {s.name: control.channel(s.address, tls) for s in self.services}
        self._map_channels = {space: control.channel(address, tls) for space, address in self.globalmaps.items()}
        self._watcher = threading.Thread(target=self._watch, name="arcoord-static-watcher", daemon=True)
        self._watcher.start()
        log.info(
            "static backend: serves only %s, at %s; global maps: %s", self.device_id,
            ", ".join(f"{s.name} {s.address}" for s in self.services),
            ", ".join(f"{space} {address}" for space, address in self.globalmaps.items()),
        )

    # -- Backend -------------------------------------------------------------------------------------

    def check_device(self, spec: DeviceSpec) -> None:
        self._check_served(spec)

    def start_device(self, spec: DeviceSpec, session: SessionRecord | None = None) -> DeviceHandle:
        self._check_served(spec)
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the static backend is closed")
            if self._device is not None or self._starting:
                raise DeviceExistsError(f"device {spec.id} is already running")
            self._starting = True
        try:
            started = time.monotonic()
            self._wait_serving(started + self._settings.start_timeout_s)
            device = _Device(spec, self.services)
            DEVICE_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            with self._lock:
                self._device = device
                handle = self._snapshot(device)
            log.info(
                "%s admitted: its services serve at %s (the registration's calibration and video are not applied: "
                "the containers use their own settings)", spec.id, ", ".join(s.address for s in self.services),
            )
            return handle
        finally:
            with self._lock:
                self._starting = False

    def stop_device(self, device_id: DeviceId) -> None:
        with self._lock:
            if self._device is None or self._device.spec.id != device_id:
                raise UnknownDeviceError(f"no device {device_id}")
            self._device = None
        log.info("%s unregistered (its services keep running)", device_id)

    def status(self, device_id: DeviceId) -> DeviceHandle:
        with self._lock:
            if self._device is None or self._device.spec.id != device_id:
                raise UnknownDeviceError(f"no device {device_id}")
            return self._snapshot(self._device)

    def list(self) -> list[DeviceHandle]:
        with self._lock:
            return [] if self._device is None else [self._snapshot(self._device)]

    def start_space(self, spec: SpaceSpec) -> SpaceHandle:
        space = spec.space
        address = self.globalmaps.get(space)
        if address is None:
            raise NotServedError(
                f"this orchestrator (static backend) runs no global map for space {space} (ARCOORD_STATIC_GLOBALMAPS "
                f"names {', '.join(self.globalmaps)}): add a globalmap block for it to the compose file"
            )
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the static backend is closed")
            if space in self._spaces or space in self._spaces_starting:
                raise SpaceExistsError(f"space {space} is already served")
            self._spaces_starting.add(space)
        try:
            started = time.monotonic()
            self._wait_identified(
                f"space {space}", GLOBALMAP, address, (GLOBALMAP, space, ""), started + self._settings.start_timeout_s
            )
            GLOBALMAP_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            entry = _Space(spec, address)
            with self._lock:
                self._spaces[space] = entry
                handle = entry.snapshot()
            log.info(
                "space %s: its global map serves at %s (its quotas of anchors are the container's settings)",
                space, address,
            )  # fmt: skip
            return handle
        finally:
            with self._lock:
                self._spaces_starting.discard(space)

    def stop_space(self, space: str) -> None:
        with self._lock:
            if self._spaces.pop(space, None) is None:
                raise UnknownSpaceError(f"no space {space} is served")
        log.info("space %s forgotten (its global map keeps running)", space)

    def erase_space(self, space: str) -> None:
        log.info("space %s: its global map's store belongs to its container (not erased)", space)

    def space_status(self, space: str) -> SpaceHandle:
        with self._lock:
            entry = self._spaces.get(space)
            if entry is None:
                raise UnknownSpaceError(f"no space {space} is served")
            return entry.snapshot()

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            self._device = None
            self._spaces.clear()
        self._watcher.join(timeout=CHECK_TIMEOUT_S * (len(self.services) + len(self.globalmaps)) + 2.0)
        for channel in (*self._channels.values(), *self._map_channels.values()):
            channel.close()

    # -- checks --------------------------------------------------------------------------------------

    def _check_served(self, spec: DeviceSpec) -> None:
        if spec.id != self.device_id:
            raise NotServedError(
                f"this orchestrator (static backend) serves only the device {self.device_id}, not {spec.id}"
            )
        if sorted(spec.engines) != sorted(self.engines):
            raise NotServedError(
                f"{spec.id}: engine preset {spec.preset!r} runs {', '.join(spec.engines) or 'no engine'}, but the "
                f"static pipeline runs {', '.join(self.engines) or 'no engine'} (register with that preset)"
            )

    def _wait_serving(self, deadline: float) -> None:
        """Every service SERVING and being what it is said to be before ``deadline``, else ``StartError``."""
        for service in self.services:
            self._wait_identified(str(self.device_id), service.name, service.address, (service.name, *self.device_id),
                                  deadline)  # fmt: skip

    def _wait_identified(self, label: str, name: str, address: str, expected: tuple[str, str, str],
                         deadline: float) -> None:  # fmt: skip
        """``address`` SERVING before ``deadline`` and its Stats naming ``expected`` (service, space, device), else
        ``StartError``."""
        remaining = deadline - time.monotonic()
        try:
            wait_healthy(address, timeout_s=max(remaining, 0.1), tls=self._settings.bus)
            reply = stats(address, timeout_s=max(min(deadline - time.monotonic(), 5.0), 1.0), tls=self._settings.bus)
        except ControlError as exc:
            raise StartError(f"{label}: {name} at {address}: {exc}") from None
        except grpc.RpcError as exc:
            raise StartError(f"{label}: {name} at {address}: Stats failed: {exc.code().name}") from None
        found = (reply.service, reply.space, reply.device)
        if found != expected:
            def who(service: str, space: str, device: str) -> str:
                return f"{service or '?'} of {space or '?'}" + (f"/{device or '?'}" if device or expected[2] else "")

            setting = "ARCOORD_STATIC_SERVICES" if expected[2] else "ARCOORD_STATIC_GLOBALMAPS"
            raise StartError(
                f"{label}: {address} is {who(*found)}, not {who(*expected)} ({setting} or the containers' "
                f"ARCOORD_SPACE{'/ARCOORD_DEVICE' if expected[2] else ''} are wrong)"
            )

    def _snapshot(self, device: _Device) -> DeviceHandle:
        services = [ServiceStatus(s.name, s.address, 0, device.states[s.name]) for s in self.services]
        return DeviceHandle(device.spec.id, device.spec, services, device.started_at)

    @staticmethod
    def _check(channel: grpc.Channel) -> tuple[bool, str]:
        """Whether the server on ``channel`` reports SERVING now, and what it reported."""
        stub = health_pb2_grpc.HealthStub(channel)
        try:
            reply = stub.Check(health_pb2.HealthCheckRequest(service=CONTROL_SERVICE), timeout=CHECK_TIMEOUT_S)
        except grpc.RpcError as exc:
            return False, exc.code().name
        except ValueError:  # the channel was closed under us (close())
            return False, "closed"
        serving = reply.status == health_pb2.HealthCheckResponse.SERVING
        return serving, health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)

    def _watch(self) -> None:
        while not self._closed.wait(WATCH_INTERVAL_S):
            self._watch_spaces()
            with self._lock:
                device = self._device
            if device is None:
                continue
            for service in self.services:
                serving, reported = self._check(self._channels[service.name])
                state = ServiceState.SERVING if serving else ServiceState.UNHEALTHY
                with self._lock:
                    if self._device is not device or device.states[service.name] is state:
                        continue
                    device.states[service.name] = state
                if serving:
                    log.info("%s: %s at %s serves again", device.spec.id, service.name, service.address)
                else:
                    log.warning(
                        "%s: %s at %s is not serving (%s): the device is degraded", device.spec.id, service.name,
                        service.address, reported,
                    )

    def _watch_spaces(self) -> None:
        with self._lock:
            spaces = list(self._spaces.values())
        for entry in spaces:
            serving, reported = self._check(self._map_channels[entry.spec.space])
            state = ServiceState.SERVING if serving else ServiceState.UNHEALTHY
            with self._lock:
                if self._spaces.get(entry.spec.space) is not entry or entry.state is state:
                    continue
                entry.state = state
            if serving:
                log.info("space %s: its global map at %s serves again", entry.spec.space, entry.address)
            else:
                log.warning(
                    "space %s: its global map at %s is not serving (%s): the space is degraded", entry.spec.space,
                    entry.address, reported,
                )

"""Admission of devices into spaces: the spaces and registrations the orchestrator holds, in front of a backend.

A space has quotas (devices, live anchors, the anchors' lifetime) and a global map the backend runs. Spaces are
kept in the orchestrator's SQLite store (``<data_dir>/orchestrator.sqlite``): ``restore_spaces()`` starts the
global maps of the recorded ones again after a restart. A device's registration creates its space with the
default quotas when it does not exist, and is refused (``QuotaError``) when the space holds its quota of devices.

A registration reserves the device id, issues the session (id, token, key) the device presents to the gateway, and
starts its services on the backend: in the background (``register(spec, wait=False)``: the API's 202, the device's
status ``starting`` until they serve, ``failed`` with the reason if they do not), or before it returns. The token is
a JWT the gateway verifies with the shared secret; the session key is derived from the secret and the session id,
never stored. The session id of each device's current registration is announced on the bus (``AdmissionBoard``):
gateways admit no other token of the device, so a token stops working when its device is unregistered or registered
again. A backend that keeps its devices beyond the orchestrator (Kubernetes: the cluster holds each registration and its
session; local: its store, for a crashed orchestrator's successor) hands them back to a restarted orchestrator
(``restore_devices``), which admits their sessions again; otherwise a device registers again after a restart.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import grpc
from prometheus_client import Counter, Gauge

from arcoord.common import auth
from arcoord.common.admission import AdmissionBoard
from arcoord.common.control import ControlError, configure, stats
from arcoord.common.errors import OrchestratorError
from arcoord.common.pb import bus_pb2, control_pb2
from arcoord.orchestrator import appkeys, mapclient
from arcoord.orchestrator.appkeys import AppKey
from arcoord.orchestrator.backends.base import (
    Backend,
    CapacityError,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    QuotaError,
    ServiceNotServingError,
    ServiceState,
    ServiceStatus,
    SessionRecord,
    SpaceExistsError,
    SpaceHandle,
    UnknownDeviceError,
    UnknownSpaceError,
    device_plan,
)
from arcoord.orchestrator.mapclient import AnchorRefusedError, GlobalMapUnavailableError
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.spaces import STORE_FILE, Space, SpaceRecords

log = logging.getLogger(__name__)

REGISTRATIONS = Counter(
    "arcoord_orchestrator_registrations_total",
    "Device registrations by result (admitted, conflict, full, quota, failed)",
    ["result"],
)
DEVICES = Gauge("arcoord_orchestrator_devices", "Devices registered now")
UNREGISTRATIONS = Counter("arcoord_orchestrator_unregistrations_total", "Devices stopped through the API")
SPACES = Gauge("arcoord_orchestrator_spaces", "Spaces served now")
FORGET_FAILURES = Counter(
    "arcoord_orchestrator_forget_device_failures_total",
    "Unregistered devices their space's global map could not be asked to forget",
)
RESTORE_WORKERS = 4  # global maps started side by side when the orchestrator starts again
FAILURE_TTL_S = 600.0  # a failed registration's reason is shown this long (or until the device registers again)


@dataclass(frozen=True)
class Registration:
    spec: DeviceSpec
    session_id: int
    registered_at: float  # Unix seconds
    expires_at: float  # Unix seconds: the token's exp


@dataclass(frozen=True)
class Failure:
    """Why a registration started in the background did not become a device (kept ``FAILURE_TTL_S``)."""

    registration: Registration
    error: OrchestratorError
    at: float  # monotonic seconds


@dataclass(frozen=True)
class Admission:
    """What a successful registration hands back to the device (once: the token is not kept)."""

    registration: Registration
    handle: DeviceHandle
    token: str
    session_key: bytes


@dataclass(frozen=True)
class SpaceView:
    """A space as the API shows it: its quotas, its global map (None: not running, ``error`` says why) and its
    devices."""

    space: Space
    handle: SpaceHandle | None
    error: str | None
    devices: list[tuple[Registration, DeviceHandle]]


class UnknownAppKeyError(OrchestratorError):
    """No such application key of that space."""


@dataclass(frozen=True)
class Forgotten:
    """Whether the space's global map forgot an unregistered device, and what it said (or why not)."""

    ok: bool
    detail: str


class DeviceRegistry:
    """Spaces and registrations; thread-safe. ``close()`` stops every device and global map."""

    def __init__(self, backend: Backend, settings: OrchestratorSettings, admissions: AdmissionBoard | None = None):
        self.backend = backend
        self._settings = settings
        self._admissions = admissions  # None: nothing announced (tests of the registry alone)
        data_dir = backend.data_dir
        self._records = SpaceRecords(data_dir / STORE_FILE if data_dir is not None else None, settings.store_key)
        self._registrations: dict[DeviceId, Registration] = {}
        self._starting: dict[DeviceId, Registration] = {}  # started in the background, not serving yet
        self._cancelled: set[DeviceId] = set()  # unregistered while starting: stopped once started
        self._failed: dict[DeviceId, Failure] = {}
        self._reserved: set[DeviceId] = set()
        self._admitting: set[DeviceId] = set()  # reserved and within their space's quota, being started
        self._spaces: dict[str, Space] = {}
        self._space_errors: dict[str, str] = {}  # why a recorded space's global map is not running
        self._app_keys: dict[str, AppKey] = {k.key_id: k for k in self._records.app_keys()}
        self._lock = threading.Lock()
        # Held while a space is created or deleted (its global map started or stopped): a registration into that
        # space waits for it rather than finding it half made.
        self._space_lock = threading.Lock()
        DEVICES.set_function(lambda: len(self._registrations))
        SPACES.set_function(lambda: len(self._spaces))

    # -- spaces --------------------------------------------------------------------------------------

    def restore_spaces(self) -> None:
        """Serve the spaces of the store again (their global maps reopen their stores); one whose global map does
        not start is kept, shown with the error, and started again by the next registration into it. Spaces the
        backend still serves (Kubernetes) are taken over as they are."""
        spaces = self._records.load()
        recorded = {s.space for s in spaces}
        for handle in self.backend.recorded_spaces():
            if handle.space not in recorded:
                spec = handle.spec
                space = Space(spec.space, spec.max_devices or self._settings.space_max_devices, spec.max_anchors,
                              spec.anchor_ttl_s, handle.started_at)  # fmt: skip
                self._records.add(space)
                spaces.append(space)
        with self._lock:
            self._spaces.update({s.space: s for s in spaces})
        if not spaces:
            return
        with ThreadPoolExecutor(min(RESTORE_WORKERS, len(spaces)), thread_name_prefix="arcoord-restore") as pool:
            for space, error in zip(spaces, pool.map(self._start_globalmap, spaces)):
                if error is not None:
                    log.error("space %s: its global map did not start again: %s", space.space, error)
        log.info("restored %d spaces from %s", len(spaces), self._records.path or "memory")

    def restore_devices(self) -> int:
        """Take over the devices the backend still serves with their sessions (their tokens keep working); how
        many. Called after ``restore_spaces``, which takes over their spaces."""
        restored = 0
        for handle in self.backend.list():
            if handle.session is None:
                continue
            session = handle.session
            registration = Registration(handle.spec, session.session_id, session.registered_at, session.expires_at)
            with self._lock:
                if handle.id in self._registrations:
                    continue
                self._registrations[handle.id] = registration
                self._admit(registration)
            restored += 1
        if restored:
            log.info("took over %d devices the backend still serves", restored)
        return restored

    def _start_globalmap(self, space: Space) -> str | None:
        """Start the space's global map; the error, if it did not start (also kept for the API)."""
        try:
            self.backend.start_space(space.spec)
        except SpaceExistsError:
            pass
        except OrchestratorError as exc:
            with self._lock:
                self._space_errors[space.space] = str(exc)
            return str(exc)
        with self._lock:
            self._space_errors.pop(space.space, None)
        return None

    def create_space(self, space: Space) -> SpaceView:
        """Record ``space`` and start its global map (nothing is kept if it does not start)."""
        with self._space_lock:
            self._create_space(space)
        return self.get_space(space.space)

    def _create_space(self, space: Space) -> None:
        with self._lock:
            if space.space in self._spaces:
                raise SpaceExistsError(f"space {space.space} exists")
        self.backend.start_space(space.spec)
        try:
            self._records.add(space)
        except BaseException:
            self.backend.stop_space(space.space)
            raise
        with self._lock:
            self._spaces[space.space] = space
        log.info(
            "space %s created (at most %d devices, %d anchors; anchors live %.0f s)",
            space.space, space.max_devices, space.max_anchors, space.anchor_ttl_s,
        )  # fmt: skip

    def _ensure_space(self, name: str) -> Space:
        """The space of a registration: created with the default quotas if missing, its global map started again
        if it is not running."""
        with self._space_lock:
            with self._lock:
                space = self._spaces.get(name)
            if space is None:
                s = self._settings
                space = Space.new(name, s.space_max_devices, s.space_max_anchors, s.anchor_ttl_s)
                self._create_space(space)
                return space
            try:
                self.backend.space_status(name)
            except UnknownSpaceError:
                error = self._start_globalmap(space)
                if error is not None:
                    raise GlobalMapUnavailableError(f"space {name}: its global map does not start: {error}") from None
            return space

    def delete_space(self, name: str) -> None:
        """Stop and forget every device of the space, stop its global map and delete what it stored."""
        with self._space_lock:
            with self._lock:
                space = self._spaces.pop(name, None)
                if space is None:
                    raise UnknownSpaceError(f"no space {name}")
                devices = [d for d in self._registrations if d.space == name]
                for device_id in devices:
                    del self._registrations[device_id]
                    self._revoke(device_id)
            for device_id in devices:
                try:
                    self.backend.stop_device(device_id)
                except UnknownDeviceError:
                    pass
                UNREGISTRATIONS.inc()
                log.info("unregistered %s (its space is deleted)", device_id)
            try:
                self.backend.stop_space(name)
            except UnknownSpaceError:
                pass
            # Erased before the record goes: an orchestrator that dies in between serves an empty space again
            # rather than leaving a deleted space's map behind.
            self.backend.erase_space(name)
            self._records.remove(name)  # and its application keys
            with self._lock:
                self._space_errors.pop(name, None)
                self._app_keys = {k: v for k, v in self._app_keys.items() if v.space != name}
        log.info("space %s deleted (%d devices stopped)", name, len(devices))

    # -- application keys ---------------------------------------------------------------------------

    def issue_app_key(self, space: str, name: str) -> tuple[AppKey, str]:
        """A new application key of ``space`` (which must exist): (what is kept, the key's text, shown once)."""
        with self._lock:
            if space not in self._spaces:
                raise UnknownSpaceError(f"no space {space}")
        key, text = appkeys.new_app_key(space, name)
        self._records.add_app_key(key)
        with self._lock:
            self._app_keys[key.key_id] = key
        log.info("space %s: application key %s (%s) issued", space, key.key_id, name)
        return key, text

    def app_keys(self, space: str) -> list[AppKey]:
        with self._lock:
            if space not in self._spaces:
                raise UnknownSpaceError(f"no space {space}")
            return sorted((k for k in self._app_keys.values() if k.space == space), key=lambda k: k.created_at)

    def revoke_app_key(self, space: str, key_id: str) -> None:
        """Forget a key: it registers nothing more (the devices it registered stay)."""
        with self._lock:
            key = self._app_keys.get(key_id)
            if key is None or key.space != space:
                raise UnknownAppKeyError(f"space {space} has no application key {key_id}")
        self._records.remove_app_keys(space, key_id)
        with self._lock:
            self._app_keys.pop(key_id, None)
        log.info("space %s: application key %s (%s) revoked", space, key_id, key.name)

    def app_key(self, text: str) -> AppKey | None:
        """The live key ``text`` is, or None (malformed, unknown, revoked, or its secret wrong)."""
        try:
            key_id, secret = appkeys.parse(text)
        except appkeys.AppKeyError:
            return None
        with self._lock:
            key = self._app_keys.get(key_id)
        return key if key is not None and appkeys.matches(key, secret) else None

    def get_space(self, name: str) -> SpaceView:
        with self._lock:
            space = self._spaces.get(name)
        if space is None:
            raise UnknownSpaceError(f"no space {name}")
        return self._view(space)

    def list_spaces(self) -> list[SpaceView]:
        with self._lock:
            spaces = sorted(self._spaces.values(), key=lambda s: s.space)
        return [self._view(space) for space in spaces]

    def _view(self, space: Space) -> SpaceView:
        try:
            handle, error = self.backend.space_status(space.space), None
        except UnknownSpaceError:
            with self._lock:
                handle, error = None, self._space_errors.get(space.space, "its global map is not running")
        devices = [(r, h) for r, h in self.list() if r.spec.space == space.space]
        return SpaceView(space, handle, error, devices)

    def space_status(self, handle: SpaceHandle) -> control_pb2.SpaceStatus | str:
        """The global map's ``GlobalMap.Status`` over gRPC (or why there is none)."""
        if handle.globalmap.state is not ServiceState.SERVING:
            return f"not serving ({handle.globalmap.state.value})"
        try:
            return mapclient.space_status(handle.globalmap.grpc, tls=self._settings.bus,
                                            tls_name=handle.globalmap.tls_name)
        except grpc.RpcError as exc:
            return f"status failed: {mapclient.rpc_failure(exc)}"

    def anchors(self, space: str, request: bus_pb2.AnchorRequest) -> bus_pb2.AnchorReply:
        """``request`` (from the admin API: no device) answered by the space's global map; a refusal raises
        ``AnchorRefusedError``, a global map that does not serve or answer ``GlobalMapUnavailableError``."""
        with self._lock:
            if space not in self._spaces:
                raise UnknownSpaceError(f"no space {space}")
        globalmap = self._serving_globalmap(space)
        address = globalmap.grpc
        request.space, request.device = space, ""
        try:
            reply = mapclient.anchors(address, request, tls=self._settings.bus, tls_name=globalmap.tls_name)
        except grpc.RpcError as exc:
            raise GlobalMapUnavailableError(
                f"space {space}: its global map ({address}) did not answer Anchors: {mapclient.rpc_failure(exc)}"
            ) from None
        if reply.status != bus_pb2.ANCHOR_STATUS_OK:
            name = bus_pb2.AnchorStatus.Name(reply.status).removeprefix("ANCHOR_STATUS_")
            raise AnchorRefusedError(reply.status, request.op, f"space {space}: {reply.message or name.lower()}")
        return reply

    def _serving_globalmap(self, space: str) -> ServiceStatus:
        try:
            globalmap: ServiceStatus = self.backend.space_status(space).globalmap
        except UnknownSpaceError:
            raise GlobalMapUnavailableError(f"space {space}: its global map is not running") from None
        if globalmap.state is not ServiceState.SERVING:
            raise GlobalMapUnavailableError(f"space {space}: its global map is {globalmap.state.value}, not serving")
        return globalmap

    # -- devices -------------------------------------------------------------------------------------

    def register(self, spec: DeviceSpec, wait: bool = True) -> Admission:
        """Admit ``spec``: refuse at once what can be refused at once (a conflict, no room, the space's quota, a
        device the backend does not serve), issue its session, and start its space (if needed) and its services;
        with ``wait`` before returning (raising what stopped them), else in the background (the handle says
        ``starting``; ``get`` shows how it went)."""
        device_id = spec.id
        with self._lock:
            if device_id in self._registrations or device_id in self._reserved:
                REGISTRATIONS.labels("conflict").inc()
                raise DeviceExistsError(f"device {device_id} is already registered")
            if len(self._registrations) + len(self._reserved) >= self._settings.max_devices:
                REGISTRATIONS.labels("full").inc()
                raise CapacityError(f"this orchestrator serves at most {self._settings.max_devices} devices")
            self._reserved.add(device_id)
            self._failed.pop(device_id, None)
        try:
            try:
                self.backend.check_device(spec)
            except Exception:
                REGISTRATIONS.labels("failed").inc()
                raise
            with self._lock:
                self._check_quota(spec, self._spaces.get(spec.space))
                self._admitting.add(device_id)
            grant = auth.issue_session(
                self._settings.token_secret, spec.space, spec.device, ttl_s=self._settings.token_ttl_s
            )
            session = SessionRecord(grant.session_id, time.time(), float(grant.expires_at))
            registration = Registration(spec, session.session_id, session.registered_at, session.expires_at)
        except BaseException:
            self._release(device_id)
            raise
        if wait:
            try:
                handle = self._start(registration)
            finally:
                self._release(device_id)
            return Admission(registration, handle, grant.token, grant.session_key)
        with self._lock:
            self._starting[device_id] = registration
        threading.Thread(target=self._start_in_background, args=(registration,), name=f"arcoord-start-{device_id}",
                         daemon=True).start()  # fmt: skip
        return Admission(registration, self._starting_handle(registration), grant.token, grant.session_key)

    def _check_quota(self, spec: DeviceSpec, space: Space | None) -> None:
        """Under the lock: ``QuotaError`` when the space (None: one to be created, with the default quota) is full."""
        limit = space.max_devices if space is not None else self._settings.space_max_devices
        held = [d for d in (*self._registrations, *self._admitting) if d.space == spec.space and d != spec.id]
        if len(held) >= limit:
            REGISTRATIONS.labels("quota").inc()
            raise QuotaError(
                f"space {spec.space} holds its quota of {limit} devices ({', '.join(sorted(d.device for d in held))}): "
                "unregister one first"
            )

    def _start(self, registration: Registration) -> DeviceHandle:
        """Start the registration's space (if needed) and services, and keep it; raises what stopped them."""
        spec = registration.spec
        device_id = spec.id
        try:
            space = self._ensure_space(spec.space)
            with self._lock:
                self._check_quota(spec, space)
            session = SessionRecord(registration.session_id, registration.registered_at, registration.expires_at)
            handle = self.backend.start_device(spec, session)
        except Exception:
            REGISTRATIONS.labels("failed").inc()
            raise
        with self._lock:
            deleted = self._spaces.get(spec.space) is not space
            cancelled = device_id in self._cancelled
            if not deleted and not cancelled:
                self._registrations[device_id] = registration
                self._admit(registration)  # under the lock: an unregistration cannot announce in between
        if deleted or cancelled:
            self.backend.stop_device(device_id)
            REGISTRATIONS.labels("failed").inc()
            if deleted:
                raise UnknownSpaceError(f"space {spec.space} was deleted while {device_id} started")
            raise UnknownDeviceError(f"{device_id} was unregistered while it started")
        REGISTRATIONS.labels("admitted").inc()
        log.info("registered %s (preset %s, session %d)", device_id, spec.preset, registration.session_id)
        return handle

    def _start_in_background(self, registration: Registration) -> None:
        device_id = registration.spec.id
        try:
            self._start(registration)
        except OrchestratorError as exc:
            with self._lock:
                if device_id not in self._cancelled:
                    self._failed[device_id] = Failure(registration, exc, time.monotonic())
            log.error("%s did not start: %s", device_id, exc)
        except Exception as exc:  # a bug: kept as the device's failure too, with its traceback logged
            with self._lock:
                self._failed[device_id] = Failure(registration, OrchestratorError(f"internal error: {exc!r}"),
                                                  time.monotonic())  # fmt: skip
            log.exception("%s did not start", device_id)
        finally:
            self._release(device_id)

    def _release(self, device_id: DeviceId) -> None:
        with self._lock:
            self._reserved.discard(device_id)
            self._admitting.discard(device_id)
            self._starting.pop(device_id, None)
            self._cancelled.discard(device_id)

    def _starting_handle(self, registration: Registration) -> DeviceHandle:
        spec = registration.spec
        plans = device_plan(spec, self._settings, image_vocabulary=True)  # its services' names, nothing checked
        return DeviceHandle(spec.id, spec, [ServiceStatus(p.name, "", 0, ServiceState.STARTING) for p in plans],
                            registration.registered_at)  # fmt: skip

    def unregister(self, device_id: DeviceId) -> Forgotten:
        """Stop the device's services, then ask its space's global map to forget it (a failure of that is logged
        and returned, not raised). A device still starting is stopped once started; a failed one is forgotten."""
        with self._lock:
            registration = self._registrations.pop(device_id, None)
            if registration is not None:
                self._revoke(device_id)  # first: the gateways close its session while its services stop
            elif device_id in self._starting:
                self._cancelled.add(device_id)
                UNREGISTRATIONS.inc()
                return Forgotten(False, "it was still starting: its services are stopped once started")
            elif self._failed.pop(device_id, None) is not None:
                return Forgotten(False, "it had failed to start: nothing ran")
        if registration is None:
            raise UnknownDeviceError(f"no device {device_id}")
        self.backend.stop_device(device_id)
        UNREGISTRATIONS.inc()
        log.info("unregistered %s", device_id)
        return self._forget(device_id)

    def _forget(self, device_id: DeviceId) -> Forgotten:
        try:
            globalmap = self._serving_globalmap(device_id.space)
            reply = mapclient.forget_device(globalmap.grpc, device_id.device, tls=self._settings.bus,
                                            tls_name=globalmap.tls_name)  # fmt: skip
        except GlobalMapUnavailableError as exc:
            failure = str(exc)
        except grpc.RpcError as exc:
            failure = f"space {device_id.space}: ForgetDevice failed: {mapclient.rpc_failure(exc)}"
        else:
            return Forgotten(
                True,
                f"{reply.keyframes_removed} keyframes and {reply.constraints_removed} constraints removed, "
                f"{reply.maps_unaligned} maps unaligned",
            )
        FORGET_FAILURES.inc()
        log.warning("%s: its global map was not asked to forget it: %s", device_id, failure)
        return Forgotten(False, failure)

    def get(self, device_id: DeviceId) -> tuple[Registration, DeviceHandle]:
        """The device's registration and state: serving (or degraded), still ``starting``, or ``failed`` (its
        handle's ``error`` says why) for a while after a start in the background failed."""
        with self._lock:
            registration = self._registrations.get(device_id)
            starting = self._starting.get(device_id)
            failed = self._failed_now(device_id)
        if registration is not None:
            return registration, self.backend.status(device_id)
        if starting is not None:
            return starting, self._starting_handle(starting)
        if failed is not None:
            handle = self._starting_handle(failed.registration)
            handle.error = str(failed.error)
            for service in handle.services:
                service.state = ServiceState.STOPPED
            return failed.registration, handle
        raise UnknownDeviceError(f"no device {device_id}")

    def is_current_session(self, token: str, space: str, device: str) -> bool:
        """Whether ``token`` is the current session of ``space/device`` (registered, starting or failed)."""
        try:
            claims = auth.verify_token(self._settings.token_secret, token)
        except auth.TokenRejected:
            return False
        if (claims.space, claims.device) != (space, device):
            return False
        device_id = DeviceId(space, device)
        with self._lock:
            registration = self._registrations.get(device_id) or self._starting.get(device_id)
            failed = self._failed.get(device_id)
        current = registration or (failed.registration if failed is not None else None)
        return current is not None and current.session_id == claims.sid

    def _failed_now(self, device_id: DeviceId) -> Failure | None:
        """Under the lock: the device's failure, unless it is too old to show."""
        failed = self._failed.get(device_id)
        if failed is not None and time.monotonic() - failed.at > FAILURE_TTL_S:
            del self._failed[device_id]
            return None
        return failed

    def list(self) -> list[tuple[Registration, DeviceHandle]]:
        """The devices registered and serving (or degraded), then those still starting."""
        with self._lock:
            registrations = dict(self._registrations)
            starting = list(self._starting.values())
        handles = {handle.id: handle for handle in self.backend.list()}
        return [(r, handles[i]) for i, r in registrations.items() if i in handles] + [
            (r, self._starting_handle(r)) for r in starting
        ]

    def stats(self, services: list[ServiceStatus]) -> dict[str, control_pb2.StatsReply | str]:
        """Each serving service's Stats over gRPC (or why there are none)."""
        out: dict[str, control_pb2.StatsReply | str] = {}
        for service in services:
            if service.state is not ServiceState.SERVING:
                out[service.name] = f"not serving ({service.state.value})"
                continue
            try:
                out[service.name] = stats(service.grpc, timeout_s=2.0, tls=self._settings.bus,
                                          tls_name=service.tls_name)  # fmt: skip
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
            return configure(target.grpc, params, tls=self._settings.bus, tls_name=target.tls_name)
        except grpc.RpcError as exc:
            raise ControlError(f"{device_id}: {service} ({target.grpc}) Configure failed: {exc.code().name}") from None

    def _admit(self, registration: Registration) -> None:
        if self._admissions is not None:
            spec = registration.spec
            self._admissions.admit(spec.space, spec.device, registration.session_id, int(registration.expires_at))

    def _revoke(self, device_id: DeviceId) -> None:
        if self._admissions is not None:
            self._admissions.revoke(device_id.space, device_id.device)

    def close(self) -> None:
        with self._lock:
            for device_id in self._registrations:
                self._revoke(device_id)
            self._registrations.clear()
        self.backend.close()
        self._records.close()

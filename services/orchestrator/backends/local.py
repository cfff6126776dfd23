"""The local backend: each per-device service, and each space's global map, is an OS process on this host.

For a device it starts the decoder, one engine process per engine of the preset, and the selector,
each in its own process group with its output in ``<run_dir>/<space>/<device>/<service>.log`` (a service assigned
from the warm pool keeps its idle log, ``<run_dir>/pool/<service>-<pid>-<n>/service.log``: the status names it), on free
ports it allocates; it returns once every one reports SERVING on its gRPC health check. A space's global
map is one more such process (``<run_dir>/<space>/globalmap.log``), keeping its map in
``<data_dir>/spaces/<space>/globalmap.sqlite``. A watcher notices a process that ends on its own (a crash of
a native library, say): it is logged once, counted, and started again with the same ports and settings and
the next ``ARCOORD_GENERATION`` (an engine starts a new map epoch from it; a global map reopens its store),
at most ``restart_limit`` times within ``restart_window_s``; beyond that it stays ``exited`` and the device
(or space) ``degraded``. Stopping sends SIGTERM, and SIGKILL after ``stop_grace_s``.

What runs is recorded (``localrecords``), and the children live by a lease the backend touches: a crashed
orchestrator's children keep serving for ``adopt_window_s``, and its successor on the same data_dir takes them over
(``_adopt``), sessions included. With ``adopt_window_s`` 0, or behind tenant routers, they die with it instead.

With ``warm_pool``, a device's services (and a new space's global map) are idle processes of the default pipeline
started ahead (``warmpool``), assigned their device or space over gRPC (``Control.Assign``) when it registers; a
service the pool has none of, or whose assignment fails, starts cold as before. Either way its recorded environment
is the one a cold start gets, so a restart or a successor's take-over does not depend on the pool.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import grpc
from prometheus_client import Counter, Histogram

from arcoord.common.control import ControlError, assign, wait_healthy
from arcoord.common.errors import ArcoordError, OrchestratorError
from arcoord.engines import registry as engine_registry
from arcoord.orchestrator.backends.base import (
    Backend,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    ServicePlan,
    ServiceState,
    ServiceStatus,
    SessionRecord,
    SpaceExistsError,
    SpaceHandle,
    SpaceSpec,
    StartError,
    UnknownDeviceError,
    UnknownSpaceError,
    device_plan,
    engines_of,
    globalmap_plan,
    pipeline_plans,
    space_plan,
)
from arcoord.orchestrator.backends.localrecords import STORE_FILE as RECORDS_FILE
from arcoord.orchestrator.backends.localrecords import LocalRecords
from arcoord.orchestrator.backends.tenantbus import TenantBus, TenantRouter
from arcoord.orchestrator.backends.warmpool import Idle, WarmPool, assignment
from arcoord.orchestrator.processes import (
    LEASE_ENV,
    LEASE_S_ENV,
    AdoptedProcess,
    ChildProcess,
    PortAllocator,
    stop_all,
)
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)

SERVICE_EXITS = Counter(
    "arcoord_orchestrator_service_exits_total",
    "Per-device services and global maps that ended on their own (not stopped by the orchestrator)",
    ["space", "device", "service"],
)
DEVICE_START_SECONDS = Histogram(
    "arcoord_orchestrator_device_start_seconds",
    "Time from starting a device's services until all report SERVING",
    ["backend"],
    buckets=(0.5, 1, 2, 3, 5, 8, 13, 20, 30, 60),
)
GLOBALMAP_START_SECONDS = Histogram(
    "arcoord_orchestrator_globalmap_start_seconds",
    "Time from starting a space's global map until it reports SERVING",
    ["backend"],
    buckets=(0.5, 1, 2, 3, 5, 8, 13, 20, 30, 60),
)

SERVICE_RESTARTS = Counter(
    "arcoord_orchestrator_service_restarts_total",
    "Per-device services and global maps started again after they ended on their own",
    ["space", "device", "service"],
)

WATCH_INTERVAL_S = 0.25
# Under run_dir when ARCOORD_DATA_DIR is unset: a name no space id can take (ids have no dot), so the state
# never mixes with the logs' <run_dir>/<space>/ folders.
DEFAULT_DATA_DIR = "orchestrator.data"
SPACES_DIR = "spaces"
GLOBALMAP_STORE = "globalmap.sqlite"
LEASE_FILE = "local-backend.lease"  # touched every LEASE_TOUCH_S while this backend runs: its children live by it
LEASE_TOUCH_S = 1.0
LOCK_FILE = "local-backend.lock"  # held (flock) while this backend runs: one orchestrator per data_dir
POOL_DIR = "pool"  # <run_dir>/pool/<service>-<n>/: an idle process's log (and, on a TLS bus, its certificate)
ASSIGN_TIMEOUT_S = 5.0


@dataclass
class _Service:
    name: str
    process: ChildProcess | AdoptedProcess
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

    def record(self) -> dict:
        """What a successor takes the service over by (``LocalBackend._adopt``)."""
        p = self.process
        return {"name": self.name, "module": self.module, "pid": p.pid, "create_time": p.create_time,
                "grpc_port": self.grpc_port, "metrics_port": self.metrics_port, "generation": self.generation,
                "env": self.env, "log_path": str(p.log_path)}  # fmt: skip


class _Group:
    """Processes started, watched and stopped together: the services of a device, or the global map of a space."""

    key: DeviceId | str
    space: str
    device: str = ""  # the metrics' device label ("" for a space's global map)
    router: TenantRouter | None = None  # the tenant's own router (settings.bus_tenant_routers), stopped last

    def __init__(self, services: list[_Service]):
        self.services = services
        self.started_at = time.time()

    def __str__(self) -> str:
        return str(self.key)


class _Device(_Group):
    def __init__(self, spec: DeviceSpec, services: list[_Service], session: SessionRecord | None = None):
        super().__init__(services)
        self.spec, self.session = spec, session
        self.key, self.space, self.device = spec.id, spec.space, spec.device

    def snapshot(self) -> DeviceHandle:
        return DeviceHandle(self.spec.id, self.spec, [s.snapshot() for s in self.services], self.started_at,
                            self.session)  # fmt: skip

    def record(self) -> dict:
        return {"spec": self.spec.to_dict(), "session": self.session.to_dict() if self.session else None,
                "started_at": self.started_at, "services": [s.record() for s in self.services]}  # fmt: skip


class _Space(_Group):
    def __init__(self, spec: SpaceSpec, store_path: Path, services: list[_Service]):
        super().__init__(services)
        self.spec, self.store_path = spec, store_path
        self.key = self.space = spec.space

    def __str__(self) -> str:
        return f"space {self.space}"

    def snapshot(self) -> SpaceHandle:
        return SpaceHandle(self.spec, self.services[0].snapshot(), str(self.store_path), self.started_at)

    def record(self) -> dict:
        spec = self.spec
        return {"spec": {"space": spec.space, "max_anchors": spec.max_anchors, "anchor_ttl_s": spec.anchor_ttl_s,
                         "max_devices": spec.max_devices}, "store_path": str(self.store_path),
                "started_at": self.started_at, "services": [s.record() for s in self.services]}  # fmt: skip


G = TypeVar("G", bound=_Group)

_PORT_CLASH = "Address already in use"  # what a child's log ends with when its port was taken meanwhile


def _hold_data_dir(data_dir: Path):
    """The open lock file of ``data_dir``, locked for this process (``OrchestratorError`` when another holds it): two
    orchestrators on one data_dir would each take the other's processes over and write the same stores. The kernel
    drops the lock when the process ends, however it ends, so a crashed orchestrator's successor is not kept out."""
    path = data_dir / LOCK_FILE
    try:
        f = open(path, "a+")
    except OSError as exc:
        raise OrchestratorError(f"cannot open {path}: {exc}") from None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "unknown"
        f.close()
        raise OrchestratorError(f"{data_dir} is in use by another orchestrator (pid {holder}): give this one its own "
                                "ARCOORD_DATA_DIR, or stop that one first") from None  # fmt: skip
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


class LocalBackend(Backend):
    name = "local"

    def __init__(self, settings: OrchestratorSettings):
        self._settings = settings
        self.run_dir = Path(settings.run_dir or tempfile.mkdtemp(prefix="arcoord-run-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.data_dir = Path(settings.data_dir or self.run_dir / DEFAULT_DATA_DIR)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._lock_file = _hold_data_dir(self.data_dir)
        self._ports = PortAllocator(settings.host)
        self._bus = TenantBus(settings, self._ports)
        self._devices: dict[DeviceId, _Device] = {}
        self._spaces: dict[str, _Space] = {}
        self._starting: set[DeviceId | str] = set()
        self._lock = threading.Lock()
        self._closed = threading.Event()
        # Children outlive a crash of this orchestrator by adopt_window_s, for its successor on this data_dir to take
        # them over; not behind tenant routers, whose processes the successor would have to take over too.
        self._adopt_s = 0.0 if self._bus.tenant_routers else settings.adopt_window_s
        self._lease = self.data_dir / LEASE_FILE
        self._records = LocalRecords(self.data_dir / RECORDS_FILE, settings.store_key) if self._adopt_s else None
        if self._records is not None:
            self._lease.touch()
            self._adopt()
        self._pool = self._start_pool() if settings.warm_pool else None
        self._watcher = threading.Thread(target=self._watch, name="arcoord-local-watcher", daemon=True)
        self._watcher.start()

    # -- Backend: devices ----------------------------------------------------------------------------

    def check_device(self, spec: DeviceSpec) -> None:
        device_plan(spec, self._settings)

    def start_device(self, spec: DeviceSpec, session: SessionRecord | None = None) -> DeviceHandle:
        device_id = spec.id
        self._reserve(device_id, self._devices, DeviceExistsError(f"device {device_id} is already running"))
        try:
            started = time.monotonic()
            env = {"ARCOORD_SPACE": spec.space, "ARCOORD_DEVICE": spec.device}
            folder = self.run_dir / spec.space / spec.device
            plans = device_plan(spec, self._settings)
            device = self._start_tenant(
                str(device_id), plans, env, folder, lambda services: _Device(spec, services, session), spec.space,
                spec.device,
            )  # fmt: skip
            DEVICE_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            with self._lock:
                self._devices[device_id] = device
            self._record(device)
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
        self._forget(device)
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

    # -- Backend: spaces -----------------------------------------------------------------------------

    def _store_path(self, space: str) -> Path:
        """The SQLite file of the space's global map."""
        return self.data_dir / SPACES_DIR / space / GLOBALMAP_STORE

    def start_space(self, spec: SpaceSpec) -> SpaceHandle:
        space = spec.space
        self._reserve(space, self._spaces, SpaceExistsError(f"the global map of space {space} is already running"))
        try:
            started = time.monotonic()
            store_path = self._store_path(space)
            try:
                store_path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StartError(f"space {space}: cannot create the folder of its store: {exc}") from None
            plan = space_plan(spec, self._settings, store_path)
            group = self._start_tenant(
                f"space {space}", [plan], {"ARCOORD_SPACE": space}, self.run_dir / space,
                lambda services: _Space(spec, store_path, services), space, "",
            )  # fmt: skip
            GLOBALMAP_START_SECONDS.labels(self.name).observe(time.monotonic() - started)
            with self._lock:
                self._spaces[space] = group
            self._record(group)
            service = group.services[0]
            log.info(
                "space %s: global map started in %.1f s (pid %d, grpc %s, store %s)",
                space, time.monotonic() - started, service.process.pid, service.grpc, store_path,
            )  # fmt: skip
            return group.snapshot()
        finally:
            with self._lock:
                self._starting.discard(space)

    def stop_space(self, space: str) -> None:
        with self._lock:
            group = self._spaces.pop(space, None)
        if group is None:
            raise UnknownSpaceError(f"no global map of space {space} runs here")
        self._stop(group)
        self._forget(group)
        log.info("space %s: global map stopped", space)

    def erase_space(self, space: str) -> None:
        with self._lock:
            if space in self._spaces or space in self._starting:
                raise OrchestratorError(f"space {space}: its global map runs; stop it before erasing its store")
        folder = self._store_path(space).parent
        try:
            if folder.exists():
                shutil.rmtree(folder)
        except OSError as exc:
            raise OrchestratorError(f"space {space}: cannot delete its store folder {folder}: {exc}") from None
        log.info("space %s: store folder %s deleted", space, folder)

    def space_status(self, space: str) -> SpaceHandle:
        with self._lock:
            group = self._spaces.get(space)
            if group is None:
                raise UnknownSpaceError(f"no global map of space {space} runs here")
            return group.snapshot()

    def close(self) -> None:
        with self._lock:
            self._closed.set()
            groups: list[_Group] = [*self._devices.values(), *self._spaces.values()]
            self._devices.clear()
            self._spaces.clear()
        if self._pool is not None:
            self._pool.close()
        for group in groups:  # devices first: they stop publishing to their space's global map
            self._stop(group)
            self._forget(group)
        self._watcher.join(timeout=2.0)
        if self._records is not None:
            self._lease.unlink(missing_ok=True)
            self._records.close()
        self._lock_file.close()  # the lock goes with it

    def recorded_spaces(self) -> list[SpaceHandle]:
        with self._lock:
            return [group.snapshot() for group in self._spaces.values()]

    # -- a successor's take-over ---------------------------------------------------------------------

    def _record(self, group: _Group) -> None:
        if self._records is not None:
            self._records.put(str(group.key), "device" if isinstance(group, _Device) else "space", group.record())

    def _forget(self, group: _Group) -> None:
        if self._records is not None:
            self._records.remove(str(group.key))

    def _adopt(self) -> None:
        """Take over the devices and spaces a crashed predecessor recorded: the processes still running are watched
        as this backend's own; those that ended meanwhile are seen exited by the watcher and started again."""
        for kind, record in self._records.load():
            if kind == "pool":
                self._stop_left_idle(record)
                continue
            try:
                services = [self._adopted(s) for s in record["services"]]
                if kind == "device":
                    spec = DeviceSpec.from_dict(record["spec"])
                    session = SessionRecord.from_dict(record["session"]) if record.get("session") else None
                    group: _Group = _Device(spec, services, session)
                else:
                    group = _Space(SpaceSpec(**record["spec"]), Path(record["store_path"]), services)
                group.started_at = float(record["started_at"])
            except (KeyError, TypeError, ValueError, ArcoordError) as exc:
                log.error("a recorded %s could not be taken over (forgotten): %r", kind, exc)
                continue
            for service in services:
                self._ports.claim(service.grpc_port)
                self._ports.claim(service.metrics_port)
            (self._devices if isinstance(group, _Device) else self._spaces)[group.key] = group
            running = sum(s.process.alive for s in services)
            log.info("%s taken over: %d of %d services still running (%s)", group, running, len(services),
                     ", ".join(f"{s.name} pid {s.process.pid}" for s in services))  # fmt: skip

    def _stop_left_idle(self, record: dict) -> None:
        """An idle pooled process a crashed predecessor left: it serves nobody, so it is stopped, not taken over."""
        try:
            process = AdoptedProcess(record["name"], int(record["pid"]), float(record["create_time"]),
                                     record["module"], Path(record["log_path"]))  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            log.error("a recorded idle process could not be read (forgotten): %r", exc)
        else:
            if process.alive:
                log.info("stopping idle %s (pid %d), left by the orchestrator before", process.name, process.pid)
                process.stop(self._settings.stop_grace_s)
        self._records.remove(f"pool:{record.get('pid')}")

    # -- the warm pool -------------------------------------------------------------------------------

    def _start_pool(self) -> WarmPool:
        s = self._settings
        vocabulary = s.vocabulary is not None and s.vocabulary.is_file()
        # an engine that cannot start here (no vocabulary) is not pooled: its registration fails with the reason
        plans = [p for p in pipeline_plans(engines_of(s.default_engines), s)
                 if vocabulary or not p.name.startswith("engine:")
                 or not engine_registry.preset(p.name.partition(":")[2]).needs_vocabulary]  # fmt: skip
        plans.append(globalmap_plan(s))
        records = self._records

        def common_env(grpc_port: int, metrics_port: int, folder: Path) -> dict[str, str]:
            return {**self._lease_env(), "ARCOORD_HOST": s.host, "ARCOORD_GRPC_PORT": str(grpc_port),
                    "ARCOORD_METRICS_PORT": str(metrics_port), "ARCOORD_LOG_LEVEL": s.child_log_level,
                    **self._bus.pool_env(folder)}  # fmt: skip

        pool = WarmPool(
            plans, s.warm_pool, python=s.python, host=s.host, folder=self.run_dir / POOL_DIR, ports=self._ports,
            common_env=common_env, bus=s.bus, stop_grace_s=s.stop_grace_s,
            record=(lambda idle: records.put(f"pool:{idle.process.pid}", "pool", idle.record())) if records else
            (lambda idle: None),
            forget=(lambda idle: records.remove(f"pool:{idle.process.pid}")) if records else (lambda idle: None),
        )  # fmt: skip
        log.info("warm pool: %d idle of each of %s", s.warm_pool, ", ".join(pool.services))
        return pool

    @property
    def pool(self) -> WarmPool | None:
        """The warm pool (``warm_pool`` > 0), else None."""
        return self._pool

    def _lease_env(self) -> dict[str, str]:
        return {LEASE_ENV: str(self._lease), LEASE_S_ENV: repr(self._adopt_s)} if self._adopt_s else {}

    def _assigned(self, label: str, plan: ServicePlan, env: dict[str, str]) -> _Service | None:
        """``plan``'s service as a pooled process assigned ``env`` (its own ports in place of the ones given), or
        None when the pool has none warm or the assignment fails (that process is then stopped)."""
        idle: Idle | None = self._pool.take(plan.name) if self._pool is not None else None
        if idle is None:
            return None
        env = {**env, "ARCOORD_GRPC_PORT": str(idle.grpc_port), "ARCOORD_METRICS_PORT": str(idle.metrics_port)}
        try:
            reply = assign(idle.grpc, assignment(idle.env, env), timeout_s=ASSIGN_TIMEOUT_S, tls=self._settings.bus)
            refused = None if reply.assigned else reply.message
        except grpc.RpcError as exc:
            refused = f"{exc.code().name}: {exc.details()}"
        self._pool.assigned(idle, refused is None)
        if refused is not None:
            log.warning("%s: pooled %s (pid %d) refused its assignment (%s); starting one cold", label, plan.name,
                        idle.process.pid, refused)  # fmt: skip
            idle.process.stop(self._settings.stop_grace_s)
            self._ports.release(idle.grpc_port)
            self._ports.release(idle.metrics_port)
            return None
        return _Service(plan.name, idle.process, idle.grpc_port, idle.metrics_port, self._settings.host, plan.module,
                        env)  # fmt: skip

    def _adopted(self, record: dict) -> _Service:
        process = AdoptedProcess(record["name"], int(record["pid"]), float(record["create_time"]), record["module"],
                                 Path(record["log_path"]))  # fmt: skip
        return _Service(record["name"], process, int(record["grpc_port"]), int(record["metrics_port"]),
                        self._settings.host, record["module"], dict(record["env"]), ServiceState.SERVING,
                        generation=int(record["generation"]))  # fmt: skip

    # -- processes -----------------------------------------------------------------------------------

    def _reserve(self, key: DeviceId | str, running: dict, exists: OrchestratorError) -> None:
        with self._lock:
            if self._closed.is_set():
                raise OrchestratorError("the local backend is closed")
            if key in running or key in self._starting:
                raise exists
            self._starting.add(key)

    def _current(self, group: _Group) -> bool:
        """Whether ``group`` is still the one running under its key (not stopped meanwhile)."""
        running = self._devices if isinstance(group, _Device) else self._spaces
        return running.get(group.key) is group

    def _start_tenant(
        self, label: str, plans: list[ServicePlan], env: dict[str, str], folder: Path,
        make: Callable[[list[_Service]], G], space: str, device: str,
    ) -> G:  # fmt: skip
        """``_start_group`` behind the tenant's own router when the bus has them (started first, stopped last)."""
        if not self._bus.tenant_routers:
            return self._start_group(label, plans, env, folder, make)
        router = self._bus.start_router(space, device, [p.name for p in plans], folder)
        try:
            group = self._start_group(label, plans, env, folder, make, router.endpoint)
        except BaseException:
            router.stop(self._settings.stop_grace_s)
            raise
        group.router = router
        return group

    def _start_group(
        self, label: str, plans: list[ServicePlan], env: dict[str, str], folder: Path,
        make: Callable[[list[_Service]], G], router: str = "",
    ) -> G:  # fmt: skip
        """The processes of ``plans`` started and SERVING (``make`` wraps them), else ``StartError`` with none left."""
        deadline = time.monotonic() + self._settings.start_timeout_s
        retried = False
        while True:
            group = make(self._spawn(label, plans, env, folder, router))
            try:
                self._wait_serving(group, deadline)
                return group
            except StartError as exc:
                self._stop(group)
                # A port handed out free can be taken before the child binds it (another process's
                # ephemeral port, a Zenoh peer's listener): once, start again on fresh ports.
                if retried or _PORT_CLASH not in str(exc):
                    raise
                retried = True
                log.warning("%s: a port was taken before its service bound it; starting again", label)

    def _spawn(
        self, label: str, plans: list[ServicePlan], common: dict[str, str], folder: Path, router: str = ""
    ) -> list[_Service]:
        s = self._settings
        space, device = common["ARCOORD_SPACE"], common.get("ARCOORD_DEVICE", "")
        services: list[_Service] = []
        try:
            for plan in plans:
                env = {
                    **common,
                    **self._lease_env(),
                    "ARCOORD_HOST": s.host,
                    "ARCOORD_LOG_LEVEL": s.child_log_level,
                    **self._bus.service_env(space, device, plan.name, folder, router),
                    "ARCOORD_GENERATION": "0",
                    **plan.env,
                }
                if (pooled := self._assigned(label, plan, env)) is not None:
                    services.append(pooled)
                    continue
                grpc_port, metrics_port = self._ports.allocate(), self._ports.allocate()
                env.update({"ARCOORD_GRPC_PORT": str(grpc_port), "ARCOORD_METRICS_PORT": str(metrics_port)})
                log_path = folder / f"{plan.name.replace(':', '-')}.log"
                try:
                    process = ChildProcess(plan.name, s.python, plan.module, env, log_path)
                except OrchestratorError as exc:
                    self._ports.release(grpc_port)
                    self._ports.release(metrics_port)
                    raise StartError(f"{label}: {exc}") from None
                services.append(_Service(plan.name, process, grpc_port, metrics_port, s.host, plan.module, env))
        except StartError:
            self._stop_services(services)
            raise
        return services

    def _wait_serving(self, group: _Group, deadline: float) -> None:
        """Every service SERVING before ``deadline``, else ``StartError`` naming the first one that is not."""
        for service in group.services:
            while True:
                code = service.process.poll()
                if code is not None:
                    service.state, service.exit_code = ServiceState.EXITED, code
                    raise StartError(
                        f"{group}: {service.name} exited with code {code} before serving; "
                        f"its log ({service.process.log_path}) ends:\n{service.process.log_tail()}"
                    )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise StartError(
                        f"{group}: {service.name} not SERVING after {self._settings.start_timeout_s:.0f} s; "
                        f"its log ({service.process.log_path}) ends:\n{service.process.log_tail()}"
                    )
                try:
                    wait_healthy(service.grpc, timeout_s=min(1.0, remaining), tls=self._settings.bus)
                except ControlError:
                    continue
                service.state = ServiceState.SERVING
                break

    def _stop(self, group: _Group) -> None:
        self._stop_services(group.services)
        if group.router is not None:
            group.router.stop(self._settings.stop_grace_s)

    def _stop_services(self, services: list[_Service]) -> None:
        for service in services:
            if service.state in (ServiceState.STARTING, ServiceState.SERVING):
                service.state = ServiceState.STOPPED
        stop_all([s.process for s in services], self._settings.stop_grace_s)
        for service in services:
            if service.exit_code is None:
                service.exit_code = service.process.poll()
            self._ports.release(service.grpc_port)
            self._ports.release(service.metrics_port)

    def _watch(self) -> None:
        touched = 0.0
        while not self._closed.wait(WATCH_INTERVAL_S):
            if self._records is not None and time.monotonic() - touched >= LEASE_TOUCH_S:
                touched = time.monotonic()
                self._lease.touch()
            with self._lock:
                groups: list[_Group] = [*self._devices.values(), *self._spaces.values()]
            for group in groups:
                if group.router is not None:
                    self._check_router(group)
                for service in group.services:
                    if service.state is ServiceState.SERVING:
                        self._check_exit(group, service)
                    elif service.state is ServiceState.RESTARTING:
                        self._check_restarted(group, service)

    def _check_router(self, group: _Group) -> None:
        """A tenant's router that ended on its own is started again on its port and file, as a service is (its
        services, clients of it, link again on their own); beyond the restart limit it stays down."""
        router = group.router
        code = router.process.poll()
        if code is None or router.gave_up:
            return
        with self._lock:
            if not self._current(group):
                return  # being stopped on purpose
        SERVICE_EXITS.labels(group.space, group.device, "router").inc()
        now = time.monotonic()
        recent = [t for t in router.restarted_at if now - t < self._settings.restart_window_s]
        if len(recent) >= self._settings.restart_limit:
            router.gave_up = True
            log.warning("%s: its router exited with code %d, %d restarts within %.0f s: left down; its log ends:\n%s",
                        group, code, len(recent), self._settings.restart_window_s, router.process.log_tail())
            return
        log.warning("%s: its router exited with code %d; starting it again; its log ends:\n%s",
                    group, code, router.process.log_tail())  # fmt: skip
        try:
            process = router.start_again(self._settings.python)
        except OrchestratorError as exc:
            log.warning("%s: its router not started again: %s", group, exc)
            return
        with self._lock:
            if not self._current(group):  # stopped meanwhile
                process.stop(self._settings.stop_grace_s)
                return
            router.process = process
        router.restarted_at.append(now)
        SERVICE_RESTARTS.labels(group.space, group.device, "router").inc()

    def _check_exit(self, group: _Group, service: _Service) -> None:
        code = service.process.poll()
        if code is None:
            return
        with self._lock:
            if not self._current(group) or service.state is not ServiceState.SERVING:
                return  # being stopped on purpose
            service.state, service.exit_code = ServiceState.EXITED, code
        SERVICE_EXITS.labels(group.space, group.device, service.name).inc()
        now = time.monotonic()
        recent = [t for t in service.restarted_at if now - t < self._settings.restart_window_s]
        restart = len(recent) < self._settings.restart_limit
        window_s = self._settings.restart_window_s
        log.warning(
            "%s: %s (pid %d) exited with code %d (%s); its log (%s) ends:\n%s",
            group,
            service.name,
            service.process.pid,
            code,
            "starting it again" if restart else f"{len(recent)} restarts within {window_s:.0f} s: left exited",
            service.process.log_path,
            service.process.log_tail(),
        )
        if restart:
            self._restart(group, service, now)

    def _restart(self, group: _Group, service: _Service, now: float) -> None:
        service.generation += 1
        service.restarted_at.append(now)
        service.env["ARCOORD_GENERATION"] = str(service.generation)
        try:
            process = ChildProcess(
                service.name, self._settings.python, service.module, service.env, service.process.log_path
            )
        except OrchestratorError as exc:
            log.warning("%s: %s not started again: %s", group, service.name, exc)
            return
        with self._lock:
            if not self._current(group):  # stopped meanwhile
                process.stop(self._settings.stop_grace_s)
                return
            service.process, service.exit_code = process, None
            service.state = ServiceState.RESTARTING
            service.serving_deadline = now + self._settings.start_timeout_s
        SERVICE_RESTARTS.labels(group.space, group.device, service.name).inc()
        self._record(group)

    def _check_restarted(self, group: _Group, service: _Service) -> None:
        code = service.process.poll()
        serving = False
        if code is None:
            try:
                wait_healthy(service.grpc, timeout_s=0.2, tls=self._settings.bus)
                serving = True
            except ControlError:
                if time.monotonic() < service.serving_deadline:
                    return
        with self._lock:
            if not self._current(group) or service.state is not ServiceState.RESTARTING:
                return
            if serving:
                service.state = ServiceState.SERVING
                log.info(
                    "%s: %s serving again (pid %d, generation %d)",
                    group,
                    service.name,
                    service.process.pid,
                    service.generation,
                )
                return
            service.state = ServiceState.SERVING  # let _check_exit count it and decide on another restart
        if code is None:  # alive but not serving in time: end it, the next check restarts it
            service.process.stop(self._settings.stop_grace_s)

"""The backend contract: what a device needs (``DeviceSpec``), what runs for it (``device_plan``), what a space
needs (``SpaceSpec``) and its global map (``space_plan``), and the ``Backend`` interface every placement target
implements, chosen by name from ``BACKENDS``.

``device_plan`` and ``space_plan`` are the one place that turns a device into its services, and a space into its
global map, with their environment (the process/env contract of those services); backends add only ports, the
bus, where it runs and where a global map keeps its store.
"""

from __future__ import annotations

import abc
import enum
import importlib
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import OrchestratorError
from arcoord.common.keys import check_device_id, check_id
from arcoord.common.limits import MAX_ANCHORS_PER_SPACE as MAX_ANCHORS_LIMIT
from arcoord.engines import registry as engine_registry

if TYPE_CHECKING:
    from arcoord.orchestrator.settings import OrchestratorSettings


class UnknownDeviceError(OrchestratorError):
    """No device of that space and id is registered."""


class DeviceExistsError(OrchestratorError):
    """The device is already registered (or being started)."""


class NotServedError(OrchestratorError):
    """The backend does not serve that device (or not with those engines): the static backend's one device."""


class CapacityError(OrchestratorError):
    """The backend admits no more devices now; ``retry_after_s``: when to try again (None: not known)."""

    def __init__(self, message: str, retry_after_s: float | None = None):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class StartError(OrchestratorError):
    """A device's services could not all be started; none of them is left running."""


class UnknownServiceError(OrchestratorError):
    """The device has no service of that name."""


class ServiceNotServingError(OrchestratorError):
    """The service exists but is not serving (it ended, or is starting)."""


class UnknownSpaceError(OrchestratorError):
    """No space of that id exists (or its global map does not run here)."""


class SpaceExistsError(OrchestratorError):
    """The space exists already (or is being created)."""


class QuotaError(OrchestratorError):
    """The space holds as many devices as its quota allows."""


# Presets a registration's ``engines`` field may name, and the engines each starts (one process each):
# every engine preset of ``arcoord.engines.registry`` alone, "none" (decoder and selector only: the
# transport path without SLAM, for tests and for the latency of the hops), and named combinations.
# A comma-separated list of registry presets is accepted too (``engines_of``).
ENGINE_PRESETS: dict[str, tuple[str, ...]] = {
    **{name: (name,) for name in engine_registry.presets()},
    "none": (),
    **(
        {"orbslam3+vio": ("vio", "orbslam3-mono-inertial")}  # the selector prefers the first that tracks
        if "vio" in engine_registry.presets()
        else {}
    ),
}


def engines_of(preset: str) -> tuple[str, ...]:
    """The engines a registration's ``engines`` value starts: a named preset, or ``a,b`` of registry presets."""
    if preset in ENGINE_PRESETS:
        return ENGINE_PRESETS[preset]
    names = tuple(n.strip() for n in preset.split(","))
    known = engine_registry.presets()
    if len(names) < 2 or any(n not in known for n in names) or len(set(names)) != len(names):
        raise OrchestratorError(
            f"unknown engine preset {preset!r} (known: {', '.join(ENGINE_PRESETS)}, or a comma-separated list of "
            f"distinct engines of {', '.join(known)})"
        )
    return names


class DeviceId(NamedTuple):
    space: str
    device: str

    def __str__(self) -> str:
        return f"{self.space}/{self.device}"


@dataclass(frozen=True)
class VideoSpec:
    width: int
    height: int
    rate_hz: float
    codec: str = "h264"


@dataclass(frozen=True, eq=False)
class DeviceSpec:
    """A device to serve: who it is, its calibration, its engine preset and its video stream."""

    space: str
    device: str
    calibration: DeviceCalibration
    video: VideoSpec
    preset: str = "orbslam3-mono-inertial"
    latency_budget_ms: float | None = None  # end to end, for placement across clusters (None: the orchestrator's)

    def __post_init__(self):
        check_id(self.space, "space")
        check_device_id(self.device)
        engines_of(self.preset)  # OrchestratorError when unknown
        budget = self.latency_budget_ms
        if budget is not None and not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget > 0):
            raise OrchestratorError(f"{self.space}/{self.device}: latency_budget_ms must be a positive number")

    @property
    def id(self) -> DeviceId:
        return DeviceId(self.space, self.device)

    @property
    def engines(self) -> tuple[str, ...]:
        return engines_of(self.preset)

    def to_dict(self) -> dict:
        """What a backend that keeps its devices records of one (JSON)."""
        v = self.video
        return {"space": self.space, "device": self.device, "preset": self.preset,
                "latency_budget_ms": self.latency_budget_ms, "calibration": self.calibration.to_dict(),
                "video": {"width": v.width, "height": v.height, "rate_hz": v.rate_hz, "codec": v.codec}}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict) -> DeviceSpec:
        """The spec ``to_dict`` recorded; ``KeyError``, ``TypeError``, ``ValueError`` or ``OrchestratorError`` when it
        is not one."""
        video = data["video"]
        return cls(data["space"], data["device"], DeviceCalibration.from_dict(data["calibration"]),
                   VideoSpec(int(video["width"]), int(video["height"]), float(video["rate_hz"]),
                             video.get("codec", "h264")), data["preset"], data.get("latency_budget_ms"))  # fmt: skip


@dataclass(frozen=True)
class ServicePlan:
    """One per-device service to run: its name, module (``python -m``) and own environment."""

    name: str  # "decoder", "engine:<engine>", "selector"
    module: str
    env: dict[str, str]


def pipeline_plans(engines: Sequence[str], settings: OrchestratorSettings) -> list[ServicePlan]:
    """The services of a pipeline running ``engines``, each with only the variables that do not depend on its device
    (the engine preset, the vocabulary, the selector model): what an idle pooled process is started with."""
    plans = [ServicePlan("decoder", "arcoord.decoder", {})]
    for engine in engines:
        env = {"ARCOORD_ENGINE": engine}
        if settings.vocabulary is not None:
            env["ARCOORD_VOCABULARY"] = str(settings.vocabulary)
        plans.append(ServicePlan(f"engine:{engine}", "arcoord.engines", env))
    plans.append(ServicePlan("selector", "arcoord.selector", {"ARCOORD_SELECTOR_MODEL": settings.selector_model}))
    return plans


def device_plan(
    spec: DeviceSpec, settings: OrchestratorSettings, *, image_vocabulary: bool = False
) -> list[ServicePlan]:
    """The services of ``spec`` with the environment each needs beyond the common per-device variables.

    ``image_vocabulary``: the engines' images hold their ORB vocabulary (Kubernetes), so ``settings.vocabulary``
    (a path on the orchestrator's machine) is neither required nor passed on.
    """
    needing = [e for e in spec.engines if engine_registry.preset(e).needs_vocabulary]
    if image_vocabulary:
        settings = settings.model_copy(update={"vocabulary": None})
    elif needing and (settings.vocabulary is None or not settings.vocabulary.is_file()):
        where = "ARCOORD_VOCABULARY is unset" if settings.vocabulary is None else f"{settings.vocabulary} is missing"
        raise StartError(
            f"{spec.id}: {', '.join(needing)} need an ORB vocabulary and {where} "
            "(build one with `arcoord vocab build --rendered 240 --out FILE.txt`)"
        )
    calibration = spec.calibration.to_json()
    device_env = {
        # the camera-IMU time shift of the IMU slices
        "decoder": {"ARCOORD_WIDTH": str(spec.video.width), "ARCOORD_HEIGHT": str(spec.video.height),
                    "ARCOORD_CALIBRATION": calibration},
        "selector": {"ARCOORD_ENGINES": ",".join(spec.engines), "ARCOORD_CALIBRATION": calibration},
    }  # fmt: skip
    engine_env = {"ARCOORD_CALIBRATION": calibration}
    return [ServicePlan(plan.name, plan.module, {**plan.env, **device_env.get(plan.name, engine_env)})
            for plan in pipeline_plans(spec.engines, settings)]  # fmt: skip


GLOBALMAP = "globalmap"  # the service name of a space's global map (its logs, its Stats' service)


@dataclass(frozen=True)
class SpaceSpec:
    """A space to serve: its id and what its global map is told (the live anchors it may hold, their lifetime)."""

    space: str
    max_anchors: int
    anchor_ttl_s: float
    max_devices: int | None = None  # the space's quota, for a backend that stores the space (None: not told)

    def __post_init__(self):
        check_id(self.space, "space")
        if isinstance(self.max_anchors, bool) or not 0 < int(self.max_anchors) <= MAX_ANCHORS_LIMIT:
            raise OrchestratorError(f"space {self.space}: max_anchors must be in 1..{MAX_ANCHORS_LIMIT}")
        if not (math.isfinite(self.anchor_ttl_s) and self.anchor_ttl_s > 0):
            raise OrchestratorError(f"space {self.space}: anchor_ttl_s must be a positive number of seconds")


def globalmap_plan(settings: OrchestratorSettings) -> ServicePlan:
    """A global map with only the variables that do not depend on its space: what an idle pooled one starts with."""
    env = {"ARCOORD_VOCABULARY": str(settings.vocabulary)} if settings.vocabulary is not None else {}
    return ServicePlan(GLOBALMAP, "arcoord.globalmap", env)


def space_plan(spec: SpaceSpec, settings: OrchestratorSettings, store_path: Path | None) -> ServicePlan:
    """The global map of ``spec`` with the environment it needs beyond the common per-space variables.

    ``store_path``: the SQLite file it keeps its map in (None: in memory only, lost when it ends).
    """
    env = {
        "ARCOORD_STORE_PATH": str(store_path) if store_path is not None else "",
        "ARCOORD_MAX_ANCHORS": str(spec.max_anchors),
        "ARCOORD_ANCHOR_TTL_S": repr(float(spec.anchor_ttl_s)),
    }
    if settings.store_key:
        env["ARCOORD_STORE_KEY"] = settings.store_key
    plan = globalmap_plan(settings)
    return ServicePlan(plan.name, plan.module, {**env, **plan.env})


class ServiceState(str, enum.Enum):
    STARTING = "starting"
    SERVING = "serving"
    EXITED = "exited"  # ended on its own (crash or exit) and not started again: the device is degraded
    RESTARTING = "restarting"  # ended on its own and started again, not SERVING yet: the device is degraded
    UNHEALTHY = "unhealthy"  # not started by us and not SERVING now (static backend): the device is degraded
    STOPPED = "stopped"  # ended because the device was stopped


@dataclass
class ServiceStatus:
    """A snapshot of one running (or ended) service of a device."""

    name: str
    grpc: str  # host:port of its Control + health server
    metrics_port: int  # 0: not known to the backend (static backend: the container's own setting)
    state: ServiceState
    pid: int | None = None
    exit_code: int | None = None
    log_path: str | None = None
    restarts: int = 0  # times it was started again after ending on its own
    tls_name: str = ""  # the name its control server's certificate holds where it is not grpc's host ("": it is)


def state_of(services: list[ServiceStatus]) -> str:
    """``running`` (every service serving), ``degraded`` (one ended or is unhealthy), ``stopped`` or ``starting``."""
    states = {s.state for s in services}
    if states & {ServiceState.EXITED, ServiceState.UNHEALTHY, ServiceState.RESTARTING}:
        return "degraded"
    if states == {ServiceState.SERVING}:
        return "running"
    if states == {ServiceState.STOPPED}:
        return "stopped"
    return "starting"


@dataclass(frozen=True)
class SessionRecord:
    """The session a device's registration issued, kept with the device where the backend stores it, so that a
    restarted orchestrator admits the same token again."""

    session_id: int
    registered_at: float  # Unix seconds
    expires_at: float  # Unix seconds: the token's exp

    def to_dict(self) -> dict:
        return {"session_id": self.session_id, "registered_at": self.registered_at, "expires_at": self.expires_at}

    @classmethod
    def from_dict(cls, data: dict) -> SessionRecord:
        return cls(int(data["session_id"]), float(data["registered_at"]), float(data["expires_at"]))


@dataclass(frozen=True)
class Placement:
    """Where a backend put a device, and why."""

    cluster: str
    kind: str  # "edge" | "cloud" (or "local")
    reason: str
    node: str = ""  # where the cluster's scheduler bound it, once known


@dataclass(frozen=True)
class ClusterView:
    """What placement knows of one cluster a backend places on: CPU in millicores, memory in MiB."""

    name: str
    kind: str  # "edge" | "cloud"
    rtt_ms: float
    reachable: bool
    devices: int
    globalmaps: int
    requested_cpu_m: int  # by the pods placed there (devices and global maps)
    requested_memory_mib: int
    capacity: tuple[int, int, int | None] | None  # configured (cpu_m, memory_mib, max_devices); None: unbounded
    # what its schedulable nodes hold, less other workloads' requests (cpu_m, memory_mib, count); None: unread
    nodes: tuple[int, int, int] | None
    free: tuple[int, int] | None  # what placement sees left (cpu_m, memory_mib); None: unbounded as far as it knows
    others: tuple[int, int] | None = None  # what other workloads' pods request on those nodes; None: not read


@dataclass
class DeviceHandle:
    """A snapshot of a device placed on a backend."""

    id: DeviceId
    spec: DeviceSpec
    services: list[ServiceStatus]
    started_at: float = field(default_factory=time.time)  # Unix seconds
    session: SessionRecord | None = None  # what the backend stored of its registration (None: nothing)
    placement: Placement | None = None
    events: list[str] = field(default_factory=list)  # what happened to it since it started (a pod recreated, ...)
    error: str | None = None  # why it failed to start (its state is then "failed")

    @property
    def state(self) -> str:
        return "failed" if self.error is not None else state_of(self.services)

    def service(self, name: str) -> ServiceStatus:
        for status in self.services:
            if status.name == name:
                return status
        raise UnknownServiceError(
            f"{self.id} has no service {name!r} (it has {', '.join(s.name for s in self.services)})"
        )


@dataclass
class SpaceHandle:
    """A snapshot of a space's global map placed on a backend."""

    spec: SpaceSpec
    globalmap: ServiceStatus
    store_path: str | None = None  # where its global map keeps its state, when this backend knows it
    started_at: float = field(default_factory=time.time)  # Unix seconds

    @property
    def space(self) -> str:
        return self.spec.space

    @property
    def state(self) -> str:
        return state_of([self.globalmap])


class Backend(abc.ABC):
    """Runs the services of devices and the global maps of spaces. Thread-safe: the API calls it from several
    threads."""

    name: str
    # Where the orchestrator's own state lives (``<data_dir>/orchestrator.sqlite``); None: nowhere on disk.
    data_dir: Path | None = None

    def check_device(self, spec: DeviceSpec) -> None:
        """Raise now what ``start_device(spec)`` would refuse before starting anything (``NotServedError``,
        ``StartError``), so a registration refused so is refused before its space is created."""

    @abc.abstractmethod
    def start_device(self, spec: DeviceSpec, session: SessionRecord | None = None) -> DeviceHandle:
        """Start every service of ``spec`` and return once all report SERVING. A backend that keeps its devices
        beyond the orchestrator's life (Kubernetes) stores ``session`` with it and returns it in its handles.

        Raises ``DeviceExistsError``, ``CapacityError``, or ``StartError`` (having stopped whatever it started).
        """

    @abc.abstractmethod
    def stop_device(self, device_id: DeviceId) -> None:
        """Stop every service of the device and forget it; ``UnknownDeviceError`` if it is not there."""

    @abc.abstractmethod
    def status(self, device_id: DeviceId) -> DeviceHandle:
        """The device's current state; ``UnknownDeviceError`` if it is not there."""

    @abc.abstractmethod
    def list(self) -> list[DeviceHandle]:
        """Every device placed here."""

    def clusters(self) -> list[ClusterView]:
        """The clusters this backend places devices on, as placement counts them; none for a backend that places on
        no cluster (local processes, a static list)."""
        return []

    def recorded_spaces(self) -> list[SpaceHandle]:
        """The spaces this backend found served when it started (a Kubernetes cluster keeps them beyond the
        orchestrator); none for a backend that keeps nothing beyond it."""
        return []

    @abc.abstractmethod
    def start_space(self, spec: SpaceSpec) -> SpaceHandle:
        """Start the global map of ``spec`` (on the store it left, if any) and return once it reports SERVING;
        watch it from then on as a device's services are watched.

        Raises ``SpaceExistsError``, ``NotServedError`` (a space this backend runs no global map for), or
        ``StartError`` (having stopped whatever it started).
        """

    @abc.abstractmethod
    def stop_space(self, space: str) -> None:
        """Stop the space's global map and forget it (its store stays); ``UnknownSpaceError`` if it is not there."""

    @abc.abstractmethod
    def erase_space(self, space: str) -> None:
        """Delete what the space's global map stored (its store file and folder), if this backend keeps it; the
        global map must not run (``stop_space`` first)."""

    @abc.abstractmethod
    def space_status(self, space: str) -> SpaceHandle:
        """The state of the space's global map; ``UnknownSpaceError`` if it is not there."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop every device and every global map it runs itself (a Kubernetes backend leaves the cluster's pods
        to the next orchestrator); the backend is unusable afterwards."""


# Backends by name, as "module:Class", imported only when chosen (a local run needs no Kubernetes client).
BACKENDS: dict[str, str] = {
    "local": "arcoord.orchestrator.backends.local:LocalBackend",
    "static": "arcoord.orchestrator.backends.static:StaticBackend",
    "kubernetes": "arcoord.orchestrator.backends.kubernetes:KubernetesBackend",
}


def create_backend(settings: OrchestratorSettings) -> Backend:
    """The backend ``settings.backend`` names, built from ``settings``."""
    try:
        target = BACKENDS[settings.backend]
    except KeyError:
        raise OrchestratorError(
            f"ARCOORD_BACKEND={settings.backend!r} is not a backend (known: {', '.join(BACKENDS)})"
        ) from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)(settings)

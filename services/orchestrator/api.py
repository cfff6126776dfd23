"""The REST admin API (FastAPI): thin routes over the injected ``DeviceRegistry`` and settings: devices, spaces
and their quotas, and the anchors of a space (forwarded to its global map over gRPC).

``/v1/*`` requires ``Authorization: Bearer <ARCOORD_ADMIN_TOKEN>``, checked by ``AdminGate`` before the body is
read; when no admin token is set (allowed only with the local backend bound to a loopback address, on a
developer's machine) the API is open. ``/healthz``, ``/metrics``, ``/docs`` and ``/openapi.json`` are always
open. Bodies over ARCOORD_API_MAX_BODY_BYTES get 413 before they are parsed.
"""

from __future__ import annotations

import base64
import hmac
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime, timezone
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, Depends, FastAPI, Header, HTTPException, Path, Request, Response, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, Counter, generate_latest
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import ControlError
from arcoord.common.errors import OrchestratorError, StoreError
from arcoord.common.keys import check_device_id
from arcoord.common.limits import MAX_ANCHORS_PER_SPACE as MAX_ANCHORS_LIMIT
from arcoord.common.pb import bus_pb2, control_pb2
from arcoord.common.ratelimit import RateLimit
from arcoord.common.settings import check_field
from arcoord.orchestrator.anchors import (
    ID_PATTERN,
    AnchorIn,
    AnchorOut,
    AnchorUpdateIn,
    etag_header,
    if_match_etag,
)
from arcoord.orchestrator.appkeys import AppKey
from arcoord.orchestrator.backends.base import (
    ENGINE_PRESETS,
    CapacityError,
    ClusterView,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    NotServedError,
    QuotaError,
    ServiceNotServingError,
    ServiceStatus,
    SpaceExistsError,
    StartError,
    UnknownDeviceError,
    UnknownServiceError,
    UnknownSpaceError,
    VideoSpec,
    engines_of,
)
from arcoord.orchestrator.gate import AdminGate
from arcoord.orchestrator.mapclient import AnchorRefusedError, GlobalMapUnavailableError
from arcoord.orchestrator.registry import DeviceRegistry, Registration, SpaceView, UnknownAppKeyError
from arcoord.orchestrator.settings import OrchestratorSettings
from arcoord.orchestrator.spaces import Space

APP_KEY_REFUSED = Counter(
    "arcoord_orchestrator_app_key_refused_total", "Registrations refused: an application key of another space"
)

# -- bodies --------------------------------------------------------------------------------------------


class VideoIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    width: int = Field(gt=0, le=8192)
    height: int = Field(gt=0, le=8192)
    rate_hz: float = Field(gt=0, le=240)
    codec: Literal["h264"] = "h264"


class RegisterIn(BaseModel):
    """A device asking to be served."""

    model_config = ConfigDict(extra="forbid")

    space: str = Field(pattern=ID_PATTERN, description="shared space the device joins")
    device: str = Field(pattern=ID_PATTERN, description="device id, unique within the space")
    calibration: dict = Field(description="camera + IMU calibration (DeviceCalibration JSON)")
    engines: str | None = Field(
        default=None,
        description=f"engine preset ({', '.join(ENGINE_PRESETS)}) or a comma-separated list of engines; "
        "default: the orchestrator's",
    )
    video: VideoIn
    latency_budget_ms: float | None = Field(
        default=None, gt=0, le=10_000,
        description="end-to-end budget of a frame (ms): placement puts the device on a cluster whose round trip plus "
        "its engines' processing fits; default: the orchestrator's",
    )

    @field_validator("device")
    @classmethod
    def _not_reserved(cls, value: str) -> str:
        return check_field(check_device_id, value)

    @field_validator("calibration")
    @classmethod
    def _calibration(cls, value: dict) -> dict:
        return check_field(DeviceCalibration.from_dict, value)

    @field_validator("engines")
    @classmethod
    def _preset(cls, value: str | None) -> str | None:
        if value is not None:
            try:
                engines_of(value)
            except OrchestratorError as exc:
                raise ValueError(str(exc)) from None
        return value

    @model_validator(mode="after")
    def _video_matches_calibration(self) -> RegisterIn:
        camera = self.calibration["camera"]
        if (int(camera["width"]), int(camera["height"])) != (self.video.width, self.video.height):
            raise ValueError(
                f"video {self.video.width}x{self.video.height} does not match the calibrated camera "
                f"{camera['width']}x{camera['height']} (calibrate the resolution you stream)"
            )
        return self

    def spec(self, default_preset: str) -> DeviceSpec:
        v = self.video
        return DeviceSpec(
            self.space,
            self.device,
            DeviceCalibration.from_dict(self.calibration),
            VideoSpec(v.width, v.height, v.rate_hz, v.codec),
            self.engines or default_preset,
            self.latency_budget_ms,
        )


class ConfigureIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    service: str = Field(description='service of the device: "decoder", "engine:<name>" or "selector"')
    params: dict[str, str]


class SpaceIn(BaseModel):
    """A space to create; quotas omitted are the orchestrator's defaults."""

    model_config = ConfigDict(extra="forbid")

    space: str = Field(pattern=ID_PATTERN)
    max_devices: int | None = Field(default=None, ge=1, description="devices it admits at once")
    max_anchors: int | None = Field(default=None, ge=1, le=MAX_ANCHORS_LIMIT, description="live anchors it holds")
    anchor_ttl_s: float | None = Field(
        default=None, gt=0, allow_inf_nan=False, description="lifetime of an anchor hosted without one"
    )

    def record(self, settings: OrchestratorSettings) -> Space:
        return Space.new(
            self.space,
            self.max_devices or settings.space_max_devices,
            self.max_anchors or settings.space_max_anchors,
            self.anchor_ttl_s or settings.anchor_ttl_s,
        )


class AppKeyIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=64, pattern=r"^[ -~]+$", description="what the key is for")


# -- replies -------------------------------------------------------------------------------------------


class AppKeyOut(BaseModel):
    key_id: str
    space: str
    name: str
    created_at: datetime

    @classmethod
    def of(cls, key: AppKey) -> AppKeyOut:
        return cls(key_id=key.key_id, space=key.space, name=key.name, created_at=_time(key.created_at))


class AppKeyIssuedOut(AppKeyOut):
    key: str = Field(description="the key, shown once: the application sends it as its bearer token")


class UdpOut(BaseModel):
    host: str
    port: int


class ServiceOut(BaseModel):
    name: str
    grpc: str
    metrics: int = Field(description="port of its Prometheus /metrics (0: unknown to the backend)")
    state: str
    pid: int | None = None
    exit_code: int | None = None
    log: str | None = None
    restarts: int = Field(default=0, description="times it was started again after ending on its own")

    @classmethod
    def of(cls, s: ServiceStatus) -> ServiceOut:
        return cls(
            name=s.name,
            grpc=s.grpc,
            metrics=s.metrics_port,
            state=s.state.value,
            pid=s.pid,
            exit_code=s.exit_code,
            log=s.log_path,
            restarts=s.restarts,
        )


class StatsOut(BaseModel):
    uptime_s: float
    values: dict[str, float]


class ServiceDetailOut(ServiceOut):
    stats: StatsOut | None = None
    stats_error: str | None = None


class RegisterOut(BaseModel):
    space: str
    device: str
    token: str = Field(description="JWT (HS256) to present to the gateway's WebSocket hello")
    session_id: int = Field(description="u64 session id carried in every datagram")
    session_key: str = Field(description="base64 of the 32-byte key of the datagrams' HMAC")
    udp: UdpOut
    ws_url: str
    expires_at: datetime
    services: list[ServiceOut]
    state: str = Field(description="starting (202: its services start in the background) or running (201)")
    status_url: str = Field(description="its status (GET): the admin token, or the device's own token above")


class PlacementOut(BaseModel):
    cluster: str
    kind: str = Field(description="edge | cloud")
    reason: str = Field(description="why this cluster")
    node: str = Field(description="the node its cluster's scheduler bound it to")


class ResourcesOut(BaseModel):
    cpu_m: int = Field(description="CPU, millicores")
    memory_mib: int = Field(description="memory, MiB")


class CapacityOut(ResourcesOut):
    max_devices: int | None = Field(description="null: no cap on the count")


class NodesOut(ResourcesOut):
    count: int = Field(description="its Ready, schedulable nodes of the tier its pods go on, whose allocatable "
                                   "CPU and memory are summed here, less other_workloads")  # fmt: skip
    other_workloads: ResourcesOut | None = Field(description="what pods other than arcoord's request on those "
                                                             "nodes (null: they may not be listed)")  # fmt: skip


class RequestedOut(ResourcesOut):
    devices: int
    globalmaps: int


class ClusterOut(BaseModel):
    name: str
    kind: str = Field(description="edge | cloud")
    rtt_ms: float = Field(description="the round trip from the gateway placement counts")
    reachable: bool = Field(description="its API server answered the last watch")
    capacity: CapacityOut | None = Field(description="configured (null: no clusters file; its nodes bound it)")
    nodes: NodesOut | None = Field(description="what its nodes hold (null: not read, or may not be listed)")
    requested: RequestedOut = Field(description="by the pods placed there")
    free: ResourcesOut | None = Field(description="what placement sees left: the smaller of capacity and nodes, "
                                                   "less requested (null: unbounded as far as it knows)")  # fmt: skip

    @classmethod
    def of(cls, c: ClusterView) -> ClusterOut:
        capacity = None if c.capacity is None else CapacityOut(cpu_m=c.capacity[0], memory_mib=c.capacity[1],
                                                               max_devices=c.capacity[2])  # fmt: skip
        others = None if c.others is None else ResourcesOut(cpu_m=c.others[0], memory_mib=c.others[1])
        nodes = None if c.nodes is None else NodesOut(cpu_m=c.nodes[0], memory_mib=c.nodes[1], count=c.nodes[2],
                                                      other_workloads=others)  # fmt: skip
        free = None if c.free is None else ResourcesOut(cpu_m=c.free[0], memory_mib=c.free[1])
        requested = RequestedOut(cpu_m=c.requested_cpu_m, memory_mib=c.requested_memory_mib, devices=c.devices,
                                 globalmaps=c.globalmaps)  # fmt: skip
        return cls(name=c.name, kind=c.kind, rtt_ms=c.rtt_ms, reachable=c.reachable, capacity=capacity, nodes=nodes,
                   requested=requested, free=free)  # fmt: skip


class DeviceOut(BaseModel):
    space: str
    device: str
    engines: str = Field(description="engine preset")
    state: str = Field(description="running | degraded (a service ended or is unhealthy) | starting")
    session_id: int
    registered_at: datetime
    expires_at: datetime
    services: list[ServiceOut]
    placement: PlacementOut | None = Field(default=None, description="where the backend placed it (Kubernetes)")
    events: list[str] = Field(default_factory=list, description="what happened to it since (a pod created again)")
    error: str | None = Field(default=None, description="why it failed to start (state failed)")


class DeviceDetailOut(DeviceOut):
    services: list[ServiceDetailOut]


class ConfigureOut(BaseModel):
    service: str
    applied: bool
    message: str
    params: dict[str, str]


class MapStatusOut(BaseModel):
    device: str
    engine: str
    map_epoch: int
    keyframes: int
    metric: bool
    gravity_aligned: bool
    aligned: bool = Field(description="connected to the space's frame")
    via: str = Field(description="how it is aligned")
    sigma_m: float
    version: int


class SpaceStatusOut(BaseModel):
    """The global map's ``GlobalMap.Status``."""

    frame_fixed: bool = Field(description="the space's frame is fixed (at a first metric, gravity-aligned keyframe)")
    frame_device: str
    frame_fixed_at: datetime | None
    keyframes: int
    landmarks: int
    constraints: int = Field(description="accepted cross-map constraints")
    anchors: int
    maps: list[MapStatusOut]
    keyframes_culled: int
    matches_refused: int

    @classmethod
    def of(cls, s: control_pb2.SpaceStatus) -> SpaceStatusOut:
        maps = [
            MapStatusOut(
                device=m.device, engine=m.engine, map_epoch=m.map_epoch, keyframes=m.keyframes, metric=m.metric,
                gravity_aligned=m.gravity_aligned, aligned=m.aligned, via=m.via, sigma_m=m.sigma_m, version=m.version,
            )
            for m in s.maps
        ]  # fmt: skip
        return cls(
            frame_fixed=s.frame_fixed, frame_device=s.frame_device,
            frame_fixed_at=_time(s.frame_fixed_unix_ms / 1000.0) if s.frame_fixed_unix_ms > 0 else None,
            keyframes=s.keyframes, landmarks=s.landmarks, constraints=s.constraints, anchors=s.anchors, maps=maps,
            keyframes_culled=s.keyframes_culled, matches_refused=s.matches_refused,
        )  # fmt: skip


class SpaceOut(BaseModel):
    space: str
    max_devices: int
    max_anchors: int
    anchor_ttl_s: float
    created_at: datetime
    state: str = Field(description="of its global map: running | degraded | starting | not running (see error)")
    devices: list[str] = Field(description="ids of its registered devices")
    globalmap: ServiceOut | None = Field(description="its global map service (null: not running)")
    store: str | None = Field(default=None, description="its global map's store file, where the backend knows it")
    error: str | None = Field(default=None, description="why its global map is not running")


class SpaceDetailOut(SpaceOut):
    devices: list[DeviceOut]
    globalmap: ServiceDetailOut | None
    status: SpaceStatusOut | None = None
    status_error: str | None = None


class AnchorListOut(BaseModel):
    anchors: list[AnchorOut]


class ErrorOut(BaseModel):
    detail: str


def _errors(**codes: str) -> dict:
    """OpenAPI descriptions of a route's error replies: ``_errors(e404="no such device")``."""
    return {int(code[1:]): {"model": ErrorOut, "description": text} for code, text in codes.items()}


_UNAUTHORIZED = "admin bearer token missing or wrong (when ARCOORD_ADMIN_TOKEN is set), checked before the body"
_NO_DEVICE = "no such device (or service)"
_NO_SPACE = "no such space"
_NO_ANCHOR = "no such space, or no such anchor in it"
_UNAVAILABLE = "the space's global map is not serving, or did not answer"
_FORGET_HEADER = "X-Arcoord-Forget-Device"


def _time(unix_s: float) -> datetime:
    return datetime.fromtimestamp(unix_s, tz=timezone.utc)


def _device_out(registration: Registration, handle: DeviceHandle) -> dict:
    spec = registration.spec
    return dict(
        space=spec.space,
        device=spec.device,
        engines=spec.preset,
        state=handle.state,
        session_id=registration.session_id,
        registered_at=_time(registration.registered_at),
        expires_at=_time(registration.expires_at),
        services=[ServiceOut.of(s) for s in handle.services],
        placement=PlacementOut(**vars(handle.placement)) if handle.placement is not None else None,
        events=handle.events,
        error=handle.error,
    )


def _space_out(view: SpaceView) -> dict:
    space, handle = view.space, view.handle
    return dict(
        space=space.space,
        max_devices=space.max_devices,
        max_anchors=space.max_anchors,
        anchor_ttl_s=space.anchor_ttl_s,
        created_at=_time(space.created_at),
        state=handle.state if handle is not None else "not running",
        devices=[r.spec.device for r, _ in view.devices],
        globalmap=ServiceOut.of(handle.globalmap) if handle is not None else None,
        store=handle.store_path if handle is not None else None,
        error=view.error,
    )


def _with_stats(service: ServiceOut, stats: dict) -> ServiceDetailOut:
    s = stats.get(service.name)
    detail = ServiceDetailOut(**service.model_dump())
    if isinstance(s, str):
        detail.stats_error = s
    elif s is not None:
        detail.stats = StatsOut(uptime_s=s.uptime_s, values=dict(s.values))
    return detail


def _header_text(text: str) -> str:
    """``text`` as one line of a header value (Latin-1, no control characters)."""
    line = " ".join(text.split())
    return line.encode("latin-1", "replace").decode("latin-1")[:512]


# -- dependencies --------------------------------------------------------------------------------------


def get_settings(request: Request) -> OrchestratorSettings:
    return request.app.state.settings


def get_registry(request: Request) -> DeviceRegistry:
    return request.app.state.registry


_bearer = HTTPBearer(auto_error=False, description="ARCOORD_ADMIN_TOKEN (not required when it is unset)")


def require_admin(
    request: Request,
    settings: Annotated[OrchestratorSettings, Depends(get_settings)],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    if not settings.admin_token or getattr(request.state, "app_key", None) is not None:
        return  # open, or an application key the gate admitted for the one request it may make
    if getattr(request.state, "device", None) is not None:
        return  # a device's own token, for its own status (the gate checked both)
    given = credentials.credentials if credentials is not None else ""
    if not hmac.compare_digest(given.encode(), settings.admin_token.encode()):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "admin bearer token required", headers={"WWW-Authenticate": "Bearer"}
        )


Settings = Annotated[OrchestratorSettings, Depends(get_settings)]
Registry = Annotated[DeviceRegistry, Depends(get_registry)]


# -- routes --------------------------------------------------------------------------------------------

v1 = APIRouter(
    prefix="/v1", dependencies=[Depends(require_admin)], tags=["devices"], responses=_errors(e401=_UNAUTHORIZED)
)


@v1.post(
    "/devices",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=RegisterOut,
    responses={
        201: {"model": RegisterOut, "description": "with ?wait=true: admitted, and every service serving"},
        **_errors(
            e403="its space holds its quota of devices, or this orchestrator does not serve that device, its space, "
            "or not with those engines (static backend)",
            e404="its space was deleted while the device was being started (?wait=true)",
            e409="the device is already registered",
            e503="no capacity now (Retry-After says when to ask again, when known), or with ?wait=true its services "
            "(or its space's global map) could not be started (the detail says why; nothing of the device is left "
            "running)",
        ),
    },
)
def register_device(body: RegisterIn, registry: Registry, settings: Settings, request: Request, response: Response,
                    wait: bool = False) -> RegisterOut:  # fmt: skip
    """Admit a device and issue its gateway session; start its decoder, engines and selector (and its space's
    global map, creating a space that does not exist with the default quotas).

    Answers 202 at once, the services starting: ``status_url`` (GET, with the admin token or the device's own token)
    says ``starting``, then ``running``, or ``failed`` with the reason. With ``?wait=true``, answers 201 once every
    service reports SERVING (up to ARCOORD_START_TIMEOUT_S), or the error that stopped them. With an application key
    instead of the admin token, only a device of the key's space (which exists).
    """
    key = getattr(request.state, "app_key", None)
    if key is not None and body.space != key.space:
        APP_KEY_REFUSED.inc()
        raise HTTPException(status.HTTP_403_FORBIDDEN, f"application key {key.key_id} registers devices of space "
                                                       f"{key.space} only")  # fmt: skip
    admission = registry.register(body.spec(settings.default_engines), wait=wait)
    status_url = request.app.url_path_for("get_device", space=body.space, device=body.device)
    response.headers["Location"] = status_url
    if wait:
        response.status_code = status.HTTP_201_CREATED
    return RegisterOut(
        space=body.space,
        device=body.device,
        token=admission.token,
        session_id=admission.registration.session_id,
        session_key=base64.b64encode(admission.session_key).decode(),
        udp=UdpOut(host=settings.gateway_udp_host, port=settings.gateway_udp_port),
        ws_url=settings.gateway_ws_url,
        expires_at=_time(admission.registration.expires_at),
        services=[ServiceOut.of(s) for s in admission.handle.services],
        state=admission.handle.state,
        status_url=status_url,
    )


@v1.get("/devices", response_model=list[DeviceOut])
def list_devices(registry: Registry) -> list[DeviceOut]:
    return [DeviceOut(**_device_out(r, h)) for r, h in registry.list()]


@v1.get("/devices/{space}/{device}", response_model=DeviceDetailOut, responses=_errors(e404=_NO_DEVICE))
def get_device(space: str, device: str, registry: Registry) -> DeviceDetailOut:
    """The device's state and each serving service's Stats (over gRPC)."""
    registration, handle = registry.get(DeviceId(space, device))
    stats = registry.stats(handle.services)
    out = _device_out(registration, handle)
    services = [_with_stats(service, stats) for service in out.pop("services")]
    return DeviceDetailOut(**out, services=services)


_FORGOTTEN = {
    "description": "stopped and forgotten",
    "headers": {
        _FORGET_HEADER: {
            "description": "whether the space's global map forgot the device's keyframes: `ok; <what it removed>` "
            "or `failed; <why>` (a failure is not an error of the DELETE)",
            "schema": {"type": "string"},
        }
    },
}


@v1.delete(
    "/devices/{space}/{device}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={204: _FORGOTTEN, **_errors(e404=_NO_DEVICE)},
)
def delete_device(space: str, device: str, registry: Registry) -> Response:
    """Stop every service of the device (SIGTERM, then SIGKILL after ARCOORD_STOP_GRACE_S) and forget it; then ask
    its space's global map to forget its keyframes (GlobalMap.ForgetDevice; its anchors stay).

    The static backend only forgets the registration: its services keep running for the next one.
    """
    forgotten = registry.unregister(DeviceId(space, device))
    outcome = f"{'ok' if forgotten.ok else 'failed'}; {forgotten.detail}"
    return Response(status_code=status.HTTP_204_NO_CONTENT, headers={_FORGET_HEADER: _header_text(outcome)})


@v1.post(
    "/devices/{space}/{device}/configure",
    response_model=ConfigureOut,
    responses=_errors(
        e404=_NO_DEVICE, e409="the service is not serving (it ended)", e502="the service's gRPC call failed"
    ),
)
def configure_device(space: str, device: str, body: ConfigureIn, registry: Registry) -> ConfigureOut:
    """Forward run-time parameters to one service over gRPC Configure (``applied`` false if it refused)."""
    reply = registry.configure(DeviceId(space, device), body.service, body.params)
    return ConfigureOut(service=body.service, applied=reply.applied, message=reply.message, params=dict(reply.params))


@v1.get("/clusters", response_model=list[ClusterOut], tags=["clusters"])
def list_clusters(registry: Registry) -> list[ClusterOut]:
    """The clusters devices are placed on, as placement counts them (none with the local or static backend)."""
    return [ClusterOut.of(c) for c in registry.backend.clusters()]


# -- spaces --------------------------------------------------------------------------------------------

spaces = APIRouter(
    prefix="/v1/spaces", dependencies=[Depends(require_admin)], tags=["spaces"], responses=_errors(e401=_UNAUTHORIZED)
)


@spaces.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=SpaceOut,
    responses=_errors(
        e403="this orchestrator runs no global map for that space (static backend)",
        e409="the space exists",
        e503="its global map could not be started (the detail says why; nothing is kept)",
    ),
)
def create_space(body: SpaceIn, registry: Registry, settings: Settings) -> SpaceOut:
    """Create a space with its quotas and start its global map; returns once it reports SERVING.

    A device registering into a space that does not exist creates it with the default quotas.
    """
    return SpaceOut(**_space_out(registry.create_space(body.record(settings))))


@spaces.get("", response_model=list[SpaceOut])
def list_spaces(registry: Registry) -> list[SpaceOut]:
    return [SpaceOut(**_space_out(view)) for view in registry.list_spaces()]


@spaces.get("/{space}", response_model=SpaceDetailOut, responses=_errors(e404=_NO_SPACE))
def get_space(space: str, registry: Registry) -> SpaceDetailOut:
    """The space's quotas, its devices, its global map (with its Stats) and the global map's GlobalMap.Status."""
    view = registry.get_space(space)
    out = _space_out(view)
    out["devices"] = [DeviceOut(**_device_out(r, h)) for r, h in view.devices]
    detail = SpaceDetailOut(**{**out, "globalmap": None})
    if view.handle is not None:
        detail.globalmap = _with_stats(out["globalmap"], registry.stats([view.handle.globalmap]))
        status_reply = registry.space_status(view.handle)
        if isinstance(status_reply, str):
            detail.status_error = status_reply
        else:
            detail.status = SpaceStatusOut.of(status_reply)
    else:
        detail.status_error = view.error
    return detail


@spaces.delete("/{space}", status_code=status.HTTP_204_NO_CONTENT, responses=_errors(e404=_NO_SPACE))
def delete_space(space: str, registry: Registry) -> Response:
    """Stop and forget every device of the space, stop its global map and delete its store (file and folder).

    The static backend forgets the space only: its global map's container keeps running, with its store.
    """
    registry.delete_space(space)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@spaces.post("/{space}/keys", status_code=status.HTTP_201_CREATED, response_model=AppKeyIssuedOut,
             responses=_errors(e404=_NO_SPACE))  # fmt: skip
def issue_app_key(space: str, body: AppKeyIn, registry: Registry) -> AppKeyIssuedOut:
    """A new application key of the space: it registers devices of this space (POST /v1/devices) and does
    nothing else. ``key`` is shown here only; the orchestrator keeps its digest."""
    key, text = registry.issue_app_key(space, body.name)
    return AppKeyIssuedOut(**AppKeyOut.of(key).model_dump(), key=text)


@spaces.get("/{space}/keys", response_model=list[AppKeyOut], responses=_errors(e404=_NO_SPACE))
def list_app_keys(space: str, registry: Registry) -> list[AppKeyOut]:
    return [AppKeyOut.of(k) for k in registry.app_keys(space)]


@spaces.delete("/{space}/keys/{key_id}", status_code=status.HTTP_204_NO_CONTENT,
               responses=_errors(e404="no such key of that space"))  # fmt: skip
def revoke_app_key(space: str, key_id: str, registry: Registry) -> Response:
    """Revoke a key at once: it registers nothing more. The devices it registered stay (DELETE them to end
    their sessions)."""
    registry.revoke_app_key(space, key_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


# -- anchors -------------------------------------------------------------------------------------------

anchors = APIRouter(
    prefix="/v1/spaces/{space}/anchors",
    dependencies=[Depends(require_admin)],
    tags=["anchors"],
    responses=_errors(
        e401=_UNAUTHORIZED, e404=_NO_ANCHOR, e502="the global map's answer is not one of the protocol's",
        e503=_UNAVAILABLE,
    ),
)
AnchorId = Annotated[str, Path(pattern=ID_PATTERN, description="the anchor's id")]
IfMatch = Annotated[str | None, Header(alias="If-Match", description="the anchor's ETag (quoted), or *")]
_ETAG = {"ETag": {"description": "the anchor's etag (If-Match of PUT and DELETE)", "schema": {"type": "string"}}}


def _the_anchor(reply: bus_pb2.AnchorReply) -> bus_pb2.Anchor:
    if len(reply.anchors) != 1:
        raise ControlError(f"the global map answered with {len(reply.anchors)} anchors where one was asked")
    return reply.anchors[0]


def _anchor_reply(anchor: bus_pb2.Anchor, response: Response) -> AnchorOut:
    response.headers["ETag"] = etag_header(anchor.etag)
    return AnchorOut.of(anchor)


@anchors.get("", response_model=AnchorListOut)
def list_anchors(space: str, registry: Registry) -> AnchorListOut:
    """Every live anchor of the space."""
    reply = registry.anchors(space, bus_pb2.AnchorRequest(op=bus_pb2.ANCHOR_OP_LIST))
    return AnchorListOut(anchors=[AnchorOut.of(a) for a in reply.anchors])


@anchors.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=AnchorOut,
    responses={
        201: {"description": "hosted", "headers": {**_ETAG, "Location": {"description": "the anchor's URL",
                                                                          "schema": {"type": "string"}}}},
        **_errors(
            e403="the space holds its quota of live anchors",
            e409="an anchor of that id exists, or the pose cannot be placed in the space's frame",
            e422="a bad body (checked here), or an anchor the global map refuses",
        ),
    },
)  # fmt: skip
def host_anchor(space: str, body: AnchorIn, registry: Registry, response: Response) -> AnchorOut:
    """Host an anchor at ``T_global_anchor`` in the space's frame (its global map keeps it and publishes it)."""
    anchor = _the_anchor(registry.anchors(space, body.request()))
    response.headers["Location"] = f"{anchors.prefix.format(space=space)}/{anchor.anchor_id}"
    return _anchor_reply(anchor, response)


@anchors.get("/{anchor_id}", response_model=AnchorOut, responses={200: {"description": "the anchor", "headers": _ETAG}})
def get_anchor(space: str, anchor_id: AnchorId, registry: Registry, response: Response) -> AnchorOut:
    reply = registry.anchors(space, bus_pb2.AnchorRequest(op=bus_pb2.ANCHOR_OP_RESOLVE, anchor_id=anchor_id))
    return _anchor_reply(_the_anchor(reply), response)


@anchors.put(
    "/{anchor_id}",
    response_model=AnchorOut,
    responses={
        200: {"description": "updated (a new etag)", "headers": _ETAG},
        **_errors(
            e409="the new pose cannot be placed in the space's frame",
            e412="If-Match is not the anchor's current etag",
            e422="a bad body (checked here), or a change the global map refuses",
            e428="If-Match is missing",
        ),
    },
)
def update_anchor(
    space: str, anchor_id: AnchorId, body: AnchorUpdateIn, registry: Registry, response: Response,
    if_match: IfMatch = None,
) -> AnchorOut:
    """Change the fields the body names; ``If-Match`` (the etag read last) is required, so no update is lost."""
    if if_match is None:
        raise HTTPException(status.HTTP_428_PRECONDITION_REQUIRED, "If-Match (the anchor's ETag, or *) is required")
    reply = registry.anchors(space, body.request(anchor_id, if_match_etag(if_match)))
    return _anchor_reply(_the_anchor(reply), response)


@anchors.delete(
    "/{anchor_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=_errors(e412="If-Match is not the anchor's current etag"),
)
def delete_anchor(space: str, anchor_id: AnchorId, registry: Registry, if_match: IfMatch = None) -> Response:
    """Delete the anchor (only if its etag is ``If-Match``, when given)."""
    request = bus_pb2.AnchorRequest(op=bus_pb2.ANCHOR_OP_DELETE, anchor_id=anchor_id, if_match=if_match_etag(if_match))
    registry.anchors(space, request)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


ops = APIRouter(tags=["operations"])


@ops.get("/healthz")
def healthz(registry: Registry, settings: Settings) -> dict:
    return {"status": "ok", "backend": settings.backend, "devices": len(registry.list())}


@ops.get("/metrics", response_class=Response)
def metrics() -> Response:
    """Prometheus metrics of the orchestrator (``arcoord_orchestrator_*``)."""
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)


# -- errors and app ------------------------------------------------------------------------------------

_STATUS = (
    (NotServedError, status.HTTP_403_FORBIDDEN),
    (QuotaError, status.HTTP_403_FORBIDDEN),
    (DeviceExistsError, status.HTTP_409_CONFLICT),
    (SpaceExistsError, status.HTTP_409_CONFLICT),
    (ServiceNotServingError, status.HTTP_409_CONFLICT),
    (UnknownDeviceError, status.HTTP_404_NOT_FOUND),
    (UnknownServiceError, status.HTTP_404_NOT_FOUND),
    (UnknownSpaceError, status.HTTP_404_NOT_FOUND),
    (UnknownAppKeyError, status.HTTP_404_NOT_FOUND),
    (CapacityError, status.HTTP_503_SERVICE_UNAVAILABLE),
    (StartError, status.HTTP_503_SERVICE_UNAVAILABLE),
    (GlobalMapUnavailableError, status.HTTP_503_SERVICE_UNAVAILABLE),
    (ControlError, status.HTTP_502_BAD_GATEWAY),
    (OrchestratorError, status.HTTP_500_INTERNAL_SERVER_ERROR),
)

# A global map's refusal of an anchor request; CONFLICT is an existing id when hosting, else an etag mismatch.
_ANCHOR_STATUS = {
    bus_pb2.ANCHOR_STATUS_NOT_FOUND: status.HTTP_404_NOT_FOUND,
    bus_pb2.ANCHOR_STATUS_CONFLICT: status.HTTP_412_PRECONDITION_FAILED,
    bus_pb2.ANCHOR_STATUS_INVALID: status.HTTP_422_UNPROCESSABLE_CONTENT,
    bus_pb2.ANCHOR_STATUS_QUOTA: status.HTTP_403_FORBIDDEN,
    bus_pb2.ANCHOR_STATUS_NOT_PLACED: status.HTTP_409_CONFLICT,
}


def _error_status(exc: Exception) -> int:
    if isinstance(exc, AnchorRefusedError):
        if exc.status == bus_pb2.ANCHOR_STATUS_CONFLICT and exc.op == bus_pb2.ANCHOR_OP_HOST:
            return status.HTTP_409_CONFLICT
        return _ANCHOR_STATUS.get(exc.status, status.HTTP_502_BAD_GATEWAY)
    for cls, code in _STATUS:
        if isinstance(exc, cls):
            return code
    return status.HTTP_500_INTERNAL_SERVER_ERROR


async def _arcoord_error(request: Request, exc: Exception) -> JSONResponse:
    retry_after_s = getattr(exc, "retry_after_s", None)
    headers = {"Retry-After": str(max(1, math.ceil(retry_after_s)))} if retry_after_s is not None else None
    return JSONResponse({"detail": str(exc)}, status_code=_error_status(exc), headers=headers)


def _json_safe(value):
    """``value`` with its non-finite floats as text: a body may carry NaN (Python's JSON reads it), and its 422
    echoes the input, which strict JSON cannot write."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    content = {"detail": _json_safe(jsonable_encoder(exc.errors()))}
    return JSONResponse(content, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


def create_app(settings: OrchestratorSettings, registry: DeviceRegistry) -> FastAPI:
    """The API app over ``registry``; its lifespan's end stops every device (``registry.close()``)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            await anyio.to_thread.run_sync(registry.close)

    app = FastAPI(
        title="arcoord orchestrator",
        version="1",
        description="Admits AR devices and runs their per-device services (decoder, engines, selector), and the "
        "global map of each space they share, with its quotas and anchors.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.registry = registry
    app.add_middleware(AdminGate, admin_token=settings.admin_token, max_body_bytes=settings.api_max_body_bytes,
                       app_key=registry.app_key, rate=RateLimit(settings.app_key_registrations_per_minute,
                                                                settings.app_key_burst),
                       device_session=registry.is_current_session)  # fmt: skip
    app.include_router(v1)
    app.include_router(spaces)
    app.include_router(anchors)
    app.include_router(ops)
    app.add_exception_handler(OrchestratorError, _arcoord_error)
    app.add_exception_handler(ControlError, _arcoord_error)
    app.add_exception_handler(StoreError, _arcoord_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    return app

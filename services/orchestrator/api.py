"""The REST admin API (FastAPI): thin routes over the injected ``DeviceRegistry`` and settings.

``/v1/*`` requires ``Authorization: Bearer <ARCOORD_ADMIN_TOKEN>``; when no admin token is set (allowed
only with the local backend, on a developer's machine) the API is open. ``/healthz``, ``/metrics``,
``/docs`` and ``/openapi.json`` are always open.
"""

from __future__ import annotations

import base64
import hmac
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import datetime, timezone
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Request, Response, status
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.control import ControlError
from arcoord.common.errors import OrchestratorError
from arcoord.common.keys import check_device_id
from arcoord.common.settings import check_field
from arcoord.orchestrator.backends.base import (
    ENGINE_PRESETS,
    CapacityError,
    DeviceExistsError,
    DeviceHandle,
    DeviceId,
    DeviceSpec,
    NotServedError,
    ServiceNotServingError,
    ServiceStatus,
    StartError,
    UnknownDeviceError,
    UnknownServiceError,
    VideoSpec,
    engines_of,
)
from arcoord.orchestrator.registry import DeviceRegistry, Registration
from arcoord.orchestrator.settings import OrchestratorSettings

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"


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
        )


class ConfigureIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    service: str = Field(description='service of the device: "decoder", "engine:<name>" or "selector"')
    params: dict[str, str]


# -- replies -------------------------------------------------------------------------------------------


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


class DeviceOut(BaseModel):
    space: str
    device: str
    engines: str = Field(description="engine preset")
    state: str = Field(description="running | degraded (a service ended or is unhealthy) | starting")
    session_id: int
    registered_at: datetime
    expires_at: datetime
    services: list[ServiceOut]


class DeviceDetailOut(DeviceOut):
    services: list[ServiceDetailOut]


class ConfigureOut(BaseModel):
    service: str
    applied: bool
    message: str
    params: dict[str, str]


class ErrorOut(BaseModel):
    detail: str


def _errors(**codes: str) -> dict:
    """OpenAPI descriptions of a route's error replies: ``_errors(e404="no such device")``."""
    return {int(code[1:]): {"model": ErrorOut, "description": text} for code, text in codes.items()}


_UNAUTHORIZED = "admin bearer token missing or wrong (when ARCOORD_ADMIN_TOKEN is set)"
_NO_DEVICE = "no such device (or service)"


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
    )


# -- dependencies --------------------------------------------------------------------------------------


def get_settings(request: Request) -> OrchestratorSettings:
    return request.app.state.settings


def get_registry(request: Request) -> DeviceRegistry:
    return request.app.state.registry


_bearer = HTTPBearer(auto_error=False, description="ARCOORD_ADMIN_TOKEN (not required when it is unset)")


def require_admin(
    settings: Annotated[OrchestratorSettings, Depends(get_settings)],
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    if not settings.admin_token:
        return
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
    status_code=status.HTTP_201_CREATED,
    response_model=RegisterOut,
    responses=_errors(
        e403="this orchestrator does not serve that device, or not with those engines (static backend)",
        e409="the device is already registered",
        e503="no capacity, or its services could not be started (the detail says why; nothing is left running)",
    ),
)
def register_device(body: RegisterIn, registry: Registry, settings: Settings) -> RegisterOut:
    """Admit a device: start its decoder, engines and selector, and issue its gateway session.

    Returns once every service reports SERVING (up to ARCOORD_START_TIMEOUT_S).
    """
    admission = registry.register(body.spec(settings.default_engines))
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
    )


@v1.get("/devices", response_model=list[DeviceOut])
def list_devices(registry: Registry) -> list[DeviceOut]:
    return [DeviceOut(**_device_out(r, h)) for r, h in registry.list()]


@v1.get("/devices/{space}/{device}", response_model=DeviceDetailOut, responses=_errors(e404=_NO_DEVICE))
def get_device(space: str, device: str, registry: Registry) -> DeviceDetailOut:
    """The device's state and each serving service's Stats (over gRPC)."""
    registration, handle = registry.get(DeviceId(space, device))
    stats = registry.stats(handle)
    out = _device_out(registration, handle)
    services = []
    for service in out.pop("services"):
        s = stats.get(service.name)
        detail = ServiceDetailOut(**service.model_dump())
        if isinstance(s, str):
            detail.stats_error = s
        elif s is not None:
            detail.stats = StatsOut(uptime_s=s.uptime_s, values=dict(s.values))
        services.append(detail)
    return DeviceDetailOut(**out, services=services)


@v1.delete("/devices/{space}/{device}", status_code=status.HTTP_204_NO_CONTENT, responses=_errors(e404=_NO_DEVICE))
def delete_device(space: str, device: str, registry: Registry) -> Response:
    """Stop every service of the device (SIGTERM, then SIGKILL after ARCOORD_STOP_GRACE_S) and forget it.

    The static backend only forgets the registration: its services keep running for the next one.
    """
    registry.unregister(DeviceId(space, device))
    return Response(status_code=status.HTTP_204_NO_CONTENT)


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
    (DeviceExistsError, status.HTTP_409_CONFLICT),
    (ServiceNotServingError, status.HTTP_409_CONFLICT),
    (UnknownDeviceError, status.HTTP_404_NOT_FOUND),
    (UnknownServiceError, status.HTTP_404_NOT_FOUND),
    (CapacityError, status.HTTP_503_SERVICE_UNAVAILABLE),
    (StartError, status.HTTP_503_SERVICE_UNAVAILABLE),
    (ControlError, status.HTTP_502_BAD_GATEWAY),
    (OrchestratorError, status.HTTP_500_INTERNAL_SERVER_ERROR),
)


def _error_status(exc: Exception) -> int:
    for cls, code in _STATUS:
        if isinstance(exc, cls):
            return code
    return status.HTTP_500_INTERNAL_SERVER_ERROR


async def _arcoord_error(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": str(exc)}, status_code=_error_status(exc))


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
        description="Admits AR devices and runs their per-device services (decoder, engines, selector).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.registry = registry
    app.include_router(v1)
    app.include_router(ops)
    app.add_exception_handler(OrchestratorError, _arcoord_error)
    app.add_exception_handler(ControlError, _arcoord_error)
    return app

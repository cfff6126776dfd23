"""Typed service settings from the environment, read once at start-up and passed down.

Every variable starts with ``ARCOORD_``; nested groups use ``__`` (``ARCOORD_BUS__CONNECT``).
A missing or invalid value fails at start with the variable's name (``SettingsError``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal, TypeVar

from pydantic import BaseModel, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from arcoord.common import bustls
from arcoord.common.errors import ArcoordError, SettingsError
from arcoord.common.keys import check_id

ENV_PREFIX = "ARCOORD_"


def empty_is_none(value):
    """For a ``mode="before"`` validator of an optional path: an empty variable means none."""
    return None if isinstance(value, str) and not value.strip() else value


class BusSettings(BaseModel):
    """How a service joins the Zenoh bus."""

    mode: Literal["peer", "client", "router"] = "client"
    connect: str = "tcp/127.0.0.1:7447"  # comma-separated endpoints
    listen: str = ""  # comma-separated endpoints (routers and listening peers)
    multicast_scouting: bool = False  # off by default: arcoord's deployments name their routers
    shared_memory: bool = True  # large frames between processes of one host through shared memory
    # Batches the transmit queue of each link holds at the real-time priority. Zenoh's default of 2 (with
    # 1 ms of waiting for room before an express sample is dropped) lost 20 of 600 samples with three busy
    # processes on two cores; 16 lost none.
    tx_queue_batches: int = 16
    # Mutual TLS on every link (arcoord.common.bustls): PEM paths of the bus's CA and of this service's
    # certificate and key, all three or none. None is plain TCP, which `make demo` keeps on loopback.
    tls_ca: str = ""
    tls_cert: str = ""
    tls_key: str = ""

    @property
    def connect_endpoints(self) -> list[str]:
        return [e.strip() for e in self.connect.split(",") if e.strip()]

    @property
    def listen_endpoints(self) -> list[str]:
        return [e.strip() for e in self.listen.split(",") if e.strip()]

    @property
    def tls(self) -> bool:
        return bool(self.tls_ca)

    @property
    def scheme(self) -> str:
        """The link protocol of this bus's endpoints: ``tls`` with certificates, else ``tcp``."""
        return bustls.TLS if self.tls else bustls.TCP

    @model_validator(mode="after")
    def _tls_complete(self) -> BusSettings:
        paths = {"tls_ca": self.tls_ca, "tls_cert": self.tls_cert, "tls_key": self.tls_key}
        given = [name for name, value in paths.items() if value]
        if given and len(given) < len(paths):
            missing = ", ".join(name for name in paths if name not in given)
            raise ValueError(f"TLS needs tls_ca, tls_cert and tls_key together; {missing} not given")
        for name in given:
            if not Path(paths[name]).is_file():
                raise ValueError(f"{name}: no file {paths[name]!r}")
        bustls.check_endpoints(self.connect_endpoints + self.listen_endpoints, self.tls)
        return self


class ArcoordSettings(BaseSettings):
    """What every arcoord process reads: logging, metrics and the bus."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, env_nested_delimiter="__", extra="ignore")

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    metrics_port: int = 0  # Prometheus /metrics; 0 = none
    host: str = "127.0.0.1"  # address the service's own servers bind to
    bus: BusSettings = BusSettings()


class TlsServerSettings(ArcoordSettings):
    """A service whose HTTP port is reached from outside (the orchestrator's API, the gateway's WebSocket): it
    serves TLS when given a certificate and its key (PEM files), plain HTTP otherwise."""

    tls_cert: Path | None = None  # ARCOORD_TLS_CERT: the certificate chain, the server's first
    tls_key: Path | None = None  # ARCOORD_TLS_KEY: its private key (unencrypted PEM)

    _empty_tls_is_none = field_validator("tls_cert", "tls_key", mode="before")(empty_is_none)

    @model_validator(mode="after")
    def _tls_files_load(self):
        from arcoord.common.tls import check_server_files

        try:
            check_server_files(self.tls_cert, self.tls_key)
        except SettingsError as exc:
            raise ValueError(str(exc)) from None
        return self

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None


class DeviceServiceSettings(ArcoordSettings):
    """A per-device service (decoder, engine, selector): whose data it serves and its gRPC control port."""

    space: str
    device: str
    grpc_port: int = 0  # gRPC control + health; 0 = pick a free port
    generation: int = 0  # how many times the orchestrator started this service again after it ended

    @field_validator("space", "device")
    @classmethod
    def _valid_id(cls, value: str, info) -> str:
        return check_field(lambda v: check_id(v, info.field_name), value)


class CalibratedDeviceSettings(DeviceServiceSettings):
    """A per-device service that reads the device's calibration: ``calibration`` (ARCOORD_CALIBRATION) is the
    JSON of ``arcoord.common.calibration.DeviceCalibration``, optional here (empty: none), checked at start."""

    calibration: str = ""

    @field_validator("calibration")
    @classmethod
    def _valid_calibration(cls, value: str) -> str:
        from arcoord.common.calibration import DeviceCalibration

        return check_field(DeviceCalibration.from_json, value) if value.strip() else value

    @property
    def device_calibration(self):
        """The parsed ``DeviceCalibration``, or None when none was given."""
        from arcoord.common.calibration import DeviceCalibration

        return DeviceCalibration.from_json(self.calibration) if self.calibration.strip() else None


S = TypeVar("S", bound=BaseSettings)
T = TypeVar("T")


def check_field(check: Callable[[T], object], value: T) -> T:
    """``value`` after ``check(value)`` inside a pydantic validator: an ``ArcoordError`` it raises becomes the
    ``ValueError`` pydantic reports under the field's name."""
    try:
        check(value)
    except ArcoordError as exc:
        raise ValueError(str(exc)) from None
    return value


def check_store_key(value: str) -> str:
    """An ``ARCOORD_STORE_KEY`` (empty: the store is not encrypted), long enough to be one (``ValueError``)."""
    from arcoord.common.sqlstore import MIN_KEY_CHARS

    if value and len(value) < MIN_KEY_CHARS:
        raise ValueError(f"must be at least {MIN_KEY_CHARS} characters (e.g. openssl rand -hex 32)")
    return value


MIN_SECRET_CHARS = 32  # the HS256 key length (RFC 7518 3.2); admin tokens too: `openssl rand -hex 32` gives 64
MIN_SECRET_DISTINCT_CHARS = 8  # 64 random hex digits hold about 16; "x" * 32 holds 1
# Every secret value published in this repository (.env.example; the chart and `make demo` generate theirs):
# a deployment that kept one accepts tokens anyone can forge. Words such placeholders are made of, too.
PUBLISHED_SECRETS = frozenset({"replace-me-with-openssl-rand-hex-32"})
PLACEHOLDER_WORDS = ("replace-me", "replaceme", "change-me", "changeme", "placeholder", "openssl-rand")


def check_secret(value: str) -> str:
    """A signing secret or bearer token strong enough to be one (``ValueError`` with what to do otherwise):
    at least ``MIN_SECRET_CHARS`` long, not a published placeholder, not one character repeated."""
    advice = "set one of your own, e.g. `openssl rand -hex 32`"
    lowered = value.strip().lower()
    if lowered in PUBLISHED_SECRETS or any(word in lowered for word in PLACEHOLDER_WORDS):
        raise ValueError(f"is a published placeholder (.env.example), which anyone can use to forge tokens: {advice}")
    if len(value.encode()) < MIN_SECRET_CHARS:
        raise ValueError(f"must be at least {MIN_SECRET_CHARS} bytes: {advice}")
    if len(set(value)) < MIN_SECRET_DISTINCT_CHARS:
        raise ValueError(f"has under {MIN_SECRET_DISTINCT_CHARS} distinct characters, not a random secret: {advice}")
    return value


def load_settings(cls: type[S], **overrides) -> S:
    """``cls`` built from the environment (and ``overrides``), with one readable error if it cannot be."""
    try:
        return cls(**overrides)
    except ValidationError as exc:
        problems = []
        for error in exc.errors():
            name = ENV_PREFIX + "__".join(str(p) for p in error["loc"]).upper()
            problems.append(f"{name}: {error['msg']}" if error["loc"] else error["msg"])  # a check of several fields
        raise SettingsError(f"{cls.__name__}: " + "; ".join(problems)) from None

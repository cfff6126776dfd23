"""The orchestrator's settings, from ``ARCOORD_*`` environment variables (read once, in ``__main__``)."""

from __future__ import annotations

import ipaddress
import sys
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from arcoord.common.limits import MAX_ANCHORS_PER_SPACE as MAX_ANCHORS_LIMIT
from arcoord.common.settings import TlsServerSettings, check_field, check_secret, check_store_key, empty_is_none
from arcoord.selector.settings import SHIPPED_MODELS

DEFAULT_ENGINES = "orbslam3-mono-inertial"
SERVICE_ACCOUNT_DIR = Path("/var/run/secrets/kubernetes.io/serviceaccount")


class KubernetesSettings(BaseModel):
    """The kubernetes backend (``ARCOORD_KUBERNETES__*``): where it creates each device's pipeline pod and each
    space's global map, from the templates the chart renders (``helm/arcoord/templates/pipeline.yaml``)."""

    namespace: str = "default"  # of this cluster's objects (the chart: the release's namespace)
    name_prefix: str = "arcoord"  # of the objects it creates (the chart: the release's full name)
    pod_template: Path | None = None  # device-pod.yaml: the pipeline pod, every engine container in it
    globalmap_template: Path | None = None  # globalmap-pod.yaml: a space's global map pod
    globalmap_claim_template: Path | None = None  # globalmap-pvc.yaml: its store's claim; unset: an emptyDir
    tiers: Path | None = None  # tiers.yaml: nodeSelector and tolerations of the edge and cloud tiers
    # The API server: empty is this pod's own cluster (KUBERNETES_SERVICE_HOST/PORT and the service account's
    # token and CA under service_account_dir); else its https URL, with token_file and ca_file.
    api_url: str = ""
    service_account_dir: Path = SERVICE_ACCOUNT_DIR
    token_file: Path | None = None
    ca_file: Path | None = None
    kind: Literal["edge", "cloud"] = "edge"  # which tier's placement this cluster's pipeline pods get
    # Clusters to place devices on (a YAML list: arcoord.orchestrator.placement); unset: this one cluster alone.
    clusters: Path | None = None
    watch_interval_s: float = Field(default=2.0, gt=0)  # pods checked this often; a failed one is created again
    request_timeout_s: float = Field(default=10.0, gt=0)

    _empty_is_none = field_validator(
        "pod_template", "globalmap_template", "globalmap_claim_template", "tiers", "token_file", "ca_file",
        "clusters", mode="before",
    )(empty_is_none)


class OrchestratorSettings(TlsServerSettings):
    """What the orchestrator needs; ``bus.connect`` is what it hands to the services it starts. With ARCOORD_TLS_CERT
    and ARCOORD_TLS_KEY the API is HTTPS, and the gateway's URL it tells devices must be wss://."""

    api_port: int = 7700  # REST admin API (and /metrics, /healthz, /docs); 0 = pick a free port
    token_secret: str  # HS256 secret shared with the gateway (required; strong: check_secret)
    token_ttl_s: float = Field(default=24 * 3600.0, gt=0)
    backend: str = "local"  # where per-device services run: "local" (OS processes), "static", "kubernetes"
    # Bearer token of the admin API (strong, as check_secret says). Unset: the API is open, allowed only with the
    # local backend bound to a loopback address (a developer's machine); any other backend, or address, requires it.
    admin_token: str = Field(default="", validate_default=True)
    api_max_body_bytes: int = Field(default=1 << 20, gt=0)  # larger request bodies get 413, unparsed
    max_devices: int = Field(default=16, ge=1)  # admission: further registrations get 503
    # registrations one application key may make: a burst, then this many a minute (more get 429)
    app_key_registrations_per_minute: float = Field(default=30.0, gt=0, allow_inf_nan=False)
    app_key_burst: int = Field(default=10, ge=1)

    # Where state lives: <data_dir>/orchestrator.sqlite (the spaces and their quotas) and
    # <data_dir>/spaces/<space>/globalmap.sqlite (each space's global map). Unset: under run_dir with the
    # local backend; in memory only with the static backend (whose global maps keep their own stores).
    data_dir: Path | None = None
    store_key: str = ""  # ARCOORD_STORE_KEY: encrypt those files at rest (>= 32 characters); empty: not encrypted
    # Quotas of a space created by a device's registration (POST /v1/spaces may set others).
    space_max_devices: int = Field(default=16, ge=1)
    space_max_anchors: int = Field(default=MAX_ANCHORS_LIMIT, ge=1, le=MAX_ANCHORS_LIMIT)
    anchor_ttl_s: float = Field(default=7 * 24 * 3600.0, gt=0, allow_inf_nan=False)  # an anchor hosted without one

    # What a registered device is told to connect to (the shared gateway).
    gateway_udp_host: str = "127.0.0.1"
    gateway_udp_port: int = 7600
    gateway_ws_url: str = "ws://127.0.0.1:7601/v1/ws"

    # Handed to the services it starts.
    # ORB vocabulary of ORB-SLAM3 engines and of the global maps' place recognition (ARCOORD_VOCABULARY)
    vocabulary: Path | None = None
    # the learned selector's model for every device (ARCOORD_SELECTOR_MODEL): "shipped" (the shipped one over the
    # device's engines where one ships, else forwarding), a model file or directory, or empty (forwarding)
    selector_model: str = SHIPPED_MODELS
    default_engines: str = DEFAULT_ENGINES  # engine preset of a registration that names none
    # end-to-end budget (ms) of a registration that gives none: about three frames at 30 FPS, handheld AR's display
    default_latency_budget_ms: float = Field(default=100.0, gt=0, allow_inf_nan=False)
    child_log_level: str = "INFO"

    # Local backend.
    python: str = sys.executable  # interpreter that runs ``python -m arcoord.<service>``
    run_dir: Path | None = None  # per-service log files; unset = a fresh temporary folder
    start_timeout_s: float = Field(default=60.0, gt=0)  # every service of a device SERVING within this
    stop_grace_s: float = Field(default=5.0, ge=0)  # SIGTERM, then SIGKILL after this
    # A per-device service that ends on its own is started again (same ports and settings, the next
    # ARCOORD_GENERATION), at most restart_limit times within restart_window_s; beyond that it stays exited.
    restart_limit: int = Field(default=5, ge=0)
    restart_window_s: float = Field(default=60.0, gt=0)
    # Its services and global maps outlive a crashed orchestrator (SIGKILL, OOM) this long, recorded in
    # <data_dir>/local-backend.sqlite, for the next orchestrator on that data_dir to take over: its devices keep being
    # served and their sessions admitted. 0: they end with it. Not with bus_tenant_routers.
    adopt_window_s: float = Field(default=30.0, ge=0, allow_inf_nan=False)
    # Idle processes of each service of a default_engines pipeline, and of a global map, kept warm (imports and files
    # loaded, no identity, no bus session), each handed its device or space over gRPC at registration (Control.Assign)
    # instead of being started then. 0: none.
    warm_pool: int = Field(default=0, ge=0, le=64)

    # The bus on mutual TLS (arcoord.common.bustls): the folder of its CA (ca.pem, ca.key; arcoord.common.buspki),
    # from which the local backend issues each service it starts a certificate of its role. Unset: none (plain TCP).
    bus_pki_dir: Path | None = None
    # A router per device pipeline and per space, started with it and ruled for that tenant only
    # (arcoord.common.busacl): the tenant's services reach the bus only through it. Needs bus_pki_dir.
    bus_tenant_routers: bool = False

    kubernetes: KubernetesSettings = Field(default_factory=KubernetesSettings)

    # Static backend (docker compose): the one device whose services already run, and where their gRPC
    # control + health servers are: "decoder=decoder:7801,engine:orbslam3-mono-inertial=engine-orbslam3:7810,
    # selector=selector:7802" (service name as device_plan names it = host:port).
    static_device: str = ""  # "space/device"
    static_services: str = ""
    # The global map of each space compose runs: "demo=globalmap:7803,lab=globalmap-lab:7803" (space = host:port).
    static_globalmaps: str = ""

    @field_validator("default_engines")
    @classmethod
    def _known_engines(cls, value: str) -> str:
        from arcoord.orchestrator.backends.base import engines_of

        return check_field(engines_of, value)

    _empty_is_none = field_validator("data_dir", "bus_pki_dir", mode="before")(empty_is_none)

    @model_validator(mode="after")
    def _devices_told_tls(self):
        # A device that got its token over HTTPS would show it over a plain WebSocket next.
        if self.tls and not self.gateway_ws_url.startswith("wss://"):
            raise ValueError(
                f"ARCOORD_GATEWAY_WS_URL {self.gateway_ws_url!r} must be wss:// when the API serves TLS "
                "(ARCOORD_TLS_CERT): devices would show their token over it in clear"
            )
        return self

    @model_validator(mode="after")
    def _warm_pool_is_local(self) -> OrchestratorSettings:
        # Said at start rather than ignored: an operator who asked for a pool would wait for pods none keeps warm.
        if self.warm_pool and self.backend != "local":
            raise ValueError(f"warm_pool is built for the local backend only: the {self.backend!r} backend starts each "
                             "device's services when it registers (set ARCOORD_WARM_POOL=0)")  # fmt: skip
        return self

    @model_validator(mode="after")
    def _bus_pki(self) -> OrchestratorSettings:
        if self.bus_pki_dir is not None and not self.bus.tls:
            raise ValueError("bus_pki_dir is for a bus on TLS: set ARCOORD_BUS__TLS_CA, _TLS_CERT, _TLS_KEY too")
        if self.bus_tenant_routers and self.bus_pki_dir is None:
            raise ValueError("bus_tenant_routers rules its routers by certificate: it needs ARCOORD_BUS_PKI_DIR")
        return self
    _store_key = field_validator("store_key")(check_store_key)
    _strong_secret = field_validator("token_secret")(check_secret)

    @field_validator("admin_token")
    @classmethod
    def _admin_token_outside_local(cls, value: str, info) -> str:
        backend = info.data.get("backend", "local")
        if not value and backend != "local":
            raise ValueError(f"required with the {backend!r} backend (only local runs may leave the API open)")
        host = info.data.get("host", "127.0.0.1")
        if not value and not is_loopback(host):
            raise ValueError(
                f"required when the admin API binds {host!r} (ARCOORD_HOST): only a loopback address (127.0.0.1, "
                "::1, localhost) may serve it open"
            )
        return check_secret(value) if value else value


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine (an empty host or 0.0.0.0 binds every address: not loopback)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # another name: it may resolve anywhere

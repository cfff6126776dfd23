"""The whole local stack in one process: Zenoh router, gateway (a child process) and orchestrator API.

``arcoord up`` runs it until Ctrl-C; the demo, benchmarks and end-to-end tests embed it and register
devices through the REST API::

    with LocalStack(vocabulary=path) as stack:          # every port ephemeral by default
        reply = stack.register("lab", "phone1", calibration, engines="orbslam3-mono-inertial")
        ...  # a device (SDK / simulator) uses reply["token"], reply["udp"], reply["ws_url"]
        stack.unregister("lab", "phone1")
    # router, gateway, every per-device service and global map are gone here (the spaces' stores stay in run_dir)

``stop_gateway`` / ``start_gateway`` and ``stop_router`` / ``start_router`` take the stack's own parts down and
up again on the same ports, as a crash and its supervisor's restart would (the fault tests; the orchestrator
restarts the per-device services it owns by itself).
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import signal
import ssl
import sys
import tempfile
import time
from pathlib import Path

import httpx

from arcoord.common import busacl, bustls
from arcoord.common.bus import client_settings, open_router
from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import OrchestratorError
from arcoord.common.net import free_port
from arcoord.common.settings import BusSettings, load_settings
from arcoord.orchestrator.processes import ChildProcess
from arcoord.orchestrator.service import OrchestratorRunner
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)

GATEWAY_START_TIMEOUT_S = 30.0


def _endpoint_with_port(endpoint: str) -> str:
    """``endpoint`` (``tcp/HOST:PORT``) with a free port in place of port 0."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if not proto or not host or not port.isdigit():
        raise OrchestratorError(f"router endpoint {endpoint!r} is not of the form tcp/HOST:PORT")
    if int(port) == 0:
        port = str(free_port("tcp", host.strip("[]") if host != "0.0.0.0" else "127.0.0.1"))
    return f"{proto}/{host}:{port}"


def _connect_endpoint(listen: str) -> str:
    """Where local clients reach a router listening on ``listen`` (a wildcard host becomes loopback)."""
    return listen.replace("/0.0.0.0:", "/127.0.0.1:").replace("/[::]:", "/[::1]:")


class LocalStack:
    """Router + gateway + orchestrator on this host; a context manager (``start()`` / ``close()``).

    Ports given as 0 are picked free; the chosen ones are the attributes ``api_port``, ``udp_port``,
    ``ws_port`` and ``router``. ``settings`` are further ``OrchestratorSettings`` fields (``vocabulary``,
    ``start_timeout_s``, ``max_devices``...); what is not given comes from ``ARCOORD_*`` variables.
    """

    def __init__(
        self,
        *,
        api_port: int = 0,
        udp_port: int = 0,
        ws_port: int = 0,
        router: str = "tcp/127.0.0.1:0",
        host: str = "127.0.0.1",
        public_host: str | None = None,
        run_dir: Path | str | None = None,
        token_secret: str | None = None,
        admin_token: str = "",
        gateway: bool = True,
        gateway_metrics_port: int | None = None,
        python: str = sys.executable,
        bus_tls: bool = False,
        bus_tenant_routers: bool = False,
        tls_cert: Path | str | None = None,
        tls_key: Path | str | None = None,
        tls_ca: Path | str | None = None,
        **settings,
    ):
        self.api_port, self.udp_port, self.ws_port = api_port, udp_port, ws_port
        self.router_listen = router
        self.host = host
        self.public_host = public_host or ("127.0.0.1" if host in ("0.0.0.0", "") else host)
        self.run_dir = Path(run_dir) if run_dir else None
        self.token_secret = token_secret or secrets.token_urlsafe(32)
        self.admin_token = admin_token
        self.with_gateway = gateway
        self.gateway_metrics_port = gateway_metrics_port  # None: none; 0: a free port
        self.python = python
        # Plain TCP on loopback by default (`make demo`); mutual TLS on every link with `bus_tls`, and a router
        # per device and per space, each ruled for its tenant only, with `bus_tenant_routers` (which needs TLS).
        self.bus_tls = bus_tls or bus_tenant_routers
        self.bus_tenant_routers = bus_tenant_routers
        # TLS at the edges with ``tls_cert`` and ``tls_key``: the API on HTTPS, the device WebSocket on wss://;
        # ``tls_ca`` is what the stack's own clients trust (default: the certificate itself, as when self-signed)
        if (tls_cert is None) != (tls_key is None):
            raise OrchestratorError("TLS at the edges needs both a certificate and its key")
        self.tls_cert, self.tls_key = (Path(tls_cert), Path(tls_key)) if tls_cert is not None else (None, None)
        self.tls_ca = Path(tls_ca) if tls_ca is not None else self.tls_cert
        self._identities: dict[str, dict[str, str]] = {}  # BusSettings TLS fields by common name
        self._ca = None  # the bus CA, on a TLS bus
        self._settings = {k: v for k, v in settings.items() if v is not None}
        self.gateway: ChildProcess | None = None
        self.orchestrator: OrchestratorRunner | None = None
        self._router = None  # the open router session's context manager, while it runs
        self._exit = contextlib.ExitStack()

    # -- endpoints -----------------------------------------------------------------------------------

    @property
    def router(self) -> str:
        """The endpoint bus clients connect to."""
        return _connect_endpoint(self.router_listen)

    @property
    def api_url(self) -> str:
        return self.orchestrator.url

    @property
    def tls(self) -> bool:
        return self.tls_cert is not None

    @property
    def verify(self) -> ssl.SSLContext | bool:
        """What the stack's own HTTPS clients verify its servers with (httpx's ``verify``)."""
        return ssl.create_default_context(cafile=str(self.tls_ca)) if self.tls else True

    @property
    def ws_url(self) -> str:
        return f"{'wss' if self.tls else 'ws'}://{self.public_host}:{self.ws_port}/v1/ws"

    @property
    def gateway_url(self) -> str:
        return f"{'https' if self.tls else 'http'}://{self.public_host}:{self.ws_port}"

    # -- life ----------------------------------------------------------------------------------------

    def start(self) -> LocalStack:
        """Start router, gateway and orchestrator (once; a started stack is returned as it is)."""
        if self.orchestrator is not None:
            return self
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def _start(self) -> None:
        if self.run_dir is None:
            self.run_dir = Path(tempfile.mkdtemp(prefix="arcoord-stack-"))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.router_listen = _endpoint_with_port(self.router_listen)
        bus_settings = self._start_pki() if self.bus_tls else {}
        self._exit.callback(self.stop_router)
        self.start_router()
        self.udp_port = self.udp_port or free_port("udp", self.host)
        self.ws_port = self.ws_port or free_port("tcp", self.host)
        if self.with_gateway:
            if self.gateway_metrics_port == 0:
                self.gateway_metrics_port = free_port()
            self._exit.callback(self.stop_gateway, signal.SIGTERM)
            self.start_gateway()
        settings = load_settings(  # a refused setting (an open API off loopback, say) is one line, not a traceback
            OrchestratorSettings,
            **{
                "host": self.host,
                "api_port": self.api_port,
                "token_secret": self.token_secret,
                "admin_token": self.admin_token,
                "backend": "local",
                "bus": {"mode": "client", "connect": self.router, **self._identities.get(busacl.ORCHESTRATOR, {})},
                **bus_settings,
                "gateway_udp_host": self.public_host,
                "gateway_udp_port": self.udp_port,
                "gateway_ws_url": self.ws_url,
                "python": self.python,
                "run_dir": self.run_dir / "devices",  # logs of devices and global maps
                "data_dir": self.run_dir / "data",  # the spaces, and their global maps' stores
                "adopt_window_s": 0.0,  # the bus is this process's router: the services cannot outlive it
                **({"tls_cert": self.tls_cert, "tls_key": self.tls_key} if self.tls else {}),
                **self._settings,
            },
        )
        self.orchestrator = OrchestratorRunner(settings).start()
        self._exit.callback(self.orchestrator.stop)
        self.api_port = self.orchestrator.port

    def start_router(self) -> None:
        """Open the in-process Zenoh router on ``router_listen`` (nothing if it runs): with the shared router's
        access rules when tenants have routers of their own, and its certificate on a TLS bus."""
        if self._router is None:
            # the observer's rules are there for a benchmark on this stack; no certificate of it exists until
            # ``observer_bus`` issues one
            acl = {"access_control": busacl.shared_router_acl(observer=True)} if self.bus_tenant_routers else None
            router = open_router(self.router_listen, acl, **self._identities.get(busacl.SHARED_ROUTER, {}))
            router.__enter__()
            self._router = router
            log.info("Zenoh router listening on %s", self.router_listen)

    def stop_router(self) -> None:
        """Close the router: every link through it drops until ``start_router``."""
        router, self._router = self._router, None
        if router is not None:
            router.__exit__(None, None, None)

    def _start_pki(self) -> dict:
        """A CA of this stack's own (its key in ``run_dir/pki/ca``, for the orchestrator to issue the services'
        certificates), the router's, gateway's and orchestrator's certificates; the orchestrator's settings."""
        from arcoord.common.buspki import BusCA

        self.router_listen = bustls.with_scheme(self.router_listen, bustls.TLS)
        ca_dir = self.run_dir / "pki" / "ca"
        ca = self._ca = BusCA.create()
        ca.save(ca_dir)
        for cn in (busacl.SHARED_ROUTER, busacl.GATEWAY, busacl.ORCHESTRATOR):
            self._issue(cn)
        return {"bus_pki_dir": ca_dir, "bus_tenant_routers": self.bus_tenant_routers}

    def _issue(self, cn: str) -> dict[str, str]:
        from arcoord.common.buspki import LOOPBACK_HOSTS

        if cn not in self._identities:
            hosts = tuple(dict.fromkeys((self.host, *LOOPBACK_HOSTS)))
            self._identities[cn] = self._ca.issue(self.run_dir / "pki", cn, hosts).bus_fields()
        return self._identities[cn]

    def observer_bus(self) -> BusSettings:
        """Bus settings for a benchmark's own listener on this stack: on a TLS bus, with a certificate of the
        observer role (read only: keyframes, engine and selected poses, alignments)."""
        return client_settings(self.router, **(self._issue(busacl.OBSERVER) if self.bus_tls else {}))

    @property
    def control_tls(self) -> BusSettings | None:
        """What the stack's own gRPC control calls present (the orchestrator's certificate); None when plain."""
        return client_settings(self.router, **self._identities[busacl.ORCHESTRATOR]) if self.bus_tls else None

    def stop_gateway(self, sig: int = signal.SIGTERM) -> None:
        """End the gateway process with ``sig`` (SIGTERM: a clean stop, devices told 1012; SIGKILL: a crash)."""
        gateway, self.gateway = self.gateway, None
        if gateway is None:
            return
        if sig == signal.SIGTERM:
            gateway.stop(self._settings.get("stop_grace_s", 5.0))
        else:
            gateway.send_signal(sig)
            gateway.wait(self._settings.get("stop_grace_s", 5.0))

    def start_gateway(self) -> None:
        """Start the gateway process on the stack's ports; returns once it answers ``/healthz``."""
        env = {
            "ARCOORD_HOST": self.host,
            "ARCOORD_UDP_PORT": str(self.udp_port),
            "ARCOORD_HTTP_PORT": str(self.ws_port),
            "ARCOORD_TOKEN_SECRET": self.token_secret,
            "ARCOORD_PUBLIC_HOST": self.public_host,
            "ARCOORD_METRICS_PORT": str(self.gateway_metrics_port or 0),
            "ARCOORD_BUS__MODE": "peer",  # direct links to the per-device services (see the local backend)
            "ARCOORD_BUS__LISTEN": f"{bustls.TLS if self.bus_tls else bustls.TCP}/{self.host}:0",
            "ARCOORD_BUS__CONNECT": self.router,
        }
        if self.bus_tenant_routers:  # the per-device services listen on nothing: every link goes through a router
            env.update({"ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__LISTEN": ""})
        env.update({f"ARCOORD_BUS__{k.upper()}": v for k, v in self._identities.get(busacl.GATEWAY, {}).items()})
        if self.tls:
            env.update({"ARCOORD_TLS_CERT": str(self.tls_cert), "ARCOORD_TLS_KEY": str(self.tls_key)})
        self.gateway = ChildProcess("gateway", self.python, "arcoord.gateway", env, self.run_dir / "gateway.log")
        deadline = time.monotonic() + GATEWAY_START_TIMEOUT_S
        url = f"{self.gateway_url}/healthz"
        while True:
            code = self.gateway.poll()
            if code is not None:
                raise OrchestratorError(
                    f"the gateway exited with code {code}; its log ({self.gateway.log_path}) ends:\n"
                    f"{self.gateway.log_tail()}"
                )
            try:
                if httpx.get(url, timeout=1.0, verify=self.verify).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise OrchestratorError(f"the gateway did not answer {url} within {GATEWAY_START_TIMEOUT_S:.0f} s")
            time.sleep(0.1)
        log.info("gateway (pid %d): UDP %s:%d, WebSocket %s", self.gateway.pid, self.host, self.udp_port, self.ws_url)

    def close(self) -> None:
        """Stop the orchestrator (and every device), then the gateway, then the router."""
        self._exit.close()

    def __enter__(self) -> LocalStack:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the REST API --------------------------------------------------------------------------------

    def client(self, timeout_s: float | None = None) -> httpx.Client:
        """An HTTP client of the orchestrator API carrying the admin token."""
        headers = {"Authorization": f"Bearer {self.admin_token}"} if self.admin_token else {}
        timeout = timeout_s if timeout_s is not None else self.orchestrator.settings.start_timeout_s + 15.0
        return httpx.Client(base_url=self.api_url, headers=headers, timeout=timeout, verify=self.verify)

    def register(
        self,
        space: str,
        device: str,
        calibration: DeviceCalibration | dict,
        engines: str | None = None,
        rate_hz: float | None = None,
    ) -> dict:
        """``POST /v1/devices`` (video size from the calibration); the reply, or ``OrchestratorError``."""
        cal = calibration.to_dict() if isinstance(calibration, DeviceCalibration) else dict(calibration)
        camera = cal["camera"]
        body = {
            "space": space,
            "device": device,
            "calibration": cal,
            "video": {
                "width": int(camera["width"]),
                "height": int(camera["height"]),
                "rate_hz": float(rate_hz or camera.get("rate_hz", 30.0)),
                "codec": "h264",
            },
        }
        if engines is not None:
            body["engines"] = engines
        with self.client() as client:
            response = client.post("/v1/devices", params={"wait": "true"}, json=body)
        if response.status_code != 201:
            raise OrchestratorError(f"registering {space}/{device}: HTTP {response.status_code}: {response.text}")
        return response.json()

    def unregister(self, space: str, device: str) -> None:
        with self.client() as client:
            response = client.delete(f"/v1/devices/{space}/{device}")
        if response.status_code != 204:
            raise OrchestratorError(f"stopping {space}/{device}: HTTP {response.status_code}: {response.text}")

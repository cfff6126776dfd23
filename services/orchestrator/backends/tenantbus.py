"""How the local backend puts a tenant's services on the bus: their certificates, and the tenant's own router.

Plain (the default, ``make demo``): every service is a peer on TCP that meets the others through the shared
router. With ``bus_pki_dir`` each service also gets a certificate whose common name is its role
(``arcoord.common.busacl``) and every link is mutual TLS. With ``bus_tenant_routers`` a device's pipeline (and a
space's global map) gets a router of its own, ruled for that tenant and linked up to the shared router; the
tenant's services are its clients and listen on nothing, so no link bypasses its rules.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

from arcoord.common import busacl
from arcoord.common.bus import router_settings
from arcoord.common.busrouter import CONFIG_ENV, write_router_config
from arcoord.orchestrator.backends.base import StartError
from arcoord.orchestrator.processes import ChildProcess, PortAllocator
from arcoord.orchestrator.settings import OrchestratorSettings

ROUTER_MODULE = "arcoord.common.busrouter"
ROUTER_POLL_S = 0.05


def role_cn(space: str, device: str, service: str) -> str:
    """The common name of a service as ``device_plan``/``space_plan`` name it (``engine:<name>``, ``globalmap``)."""
    if service == "globalmap":
        return busacl.globalmap_cn(space)
    if service == "decoder":
        return busacl.decoder_cn(space, device)
    if service == "selector":
        return busacl.selector_cn(space, device)
    kind, _, engine = service.partition(":")
    if kind == "engine" and engine:
        return busacl.engine_cn(space, device, engine)
    raise StartError(f"{space}/{device}: no bus role for a service called {service!r}")


def tenant_acl(space: str, device: str, services: list[str]) -> dict:
    """The access rules of a tenant's router: one device's pipeline (``device``), or a space's global map."""
    if not device:
        return busacl.space_router_acl(space)
    engines = [name.partition(":")[2] for name in services if name.startswith("engine:")]
    return busacl.device_router_acl(space, device, engines)


class TenantBus:
    """The bus side of the local backend: each service's bus variables, and the tenants' routers."""

    def __init__(self, settings: OrchestratorSettings, ports: PortAllocator):
        self._settings = settings
        self._ports = ports
        self._ca = None
        if settings.bus_pki_dir is not None:
            from arcoord.common.buspki import BusCA  # only a TLS bus needs cryptography

            self._ca = BusCA.load(settings.bus_pki_dir)

    @property
    def tenant_routers(self) -> bool:
        return self._settings.bus_tenant_routers

    def _identity(self, folder: Path, common_name: str):
        return self._ca.issue(folder / "pki", common_name, hosts=(self._settings.host, "localhost"))

    def service_env(self, space: str, device: str, service: str, folder: Path, router: str = "") -> dict[str, str]:
        """The ``ARCOORD_BUS__*`` variables of one service; ``router``: its tenant's router, if it has one."""
        s = self._settings
        if router:
            env = {"ARCOORD_BUS__MODE": "client", "ARCOORD_BUS__CONNECT": router, "ARCOORD_BUS__LISTEN": ""}
        else:
            # Peers that find each other through the router and then talk directly: one TCP hop
            # less than clients routed through it (bus hop p50 0.3-0.9 ms instead of 0.5-1.1 ms
            # in `arcoord bench latency`, 2 cores).
            env = {"ARCOORD_BUS__MODE": "peer", "ARCOORD_BUS__LISTEN": f"{s.bus.scheme}/{s.host}:0",
                   "ARCOORD_BUS__CONNECT": s.bus.connect}  # fmt: skip
        env["ARCOORD_BUS__SHARED_MEMORY"] = str(s.bus.shared_memory).lower()
        if self._ca is not None:
            env.update(self._identity(folder, role_cn(space, device, service)).env())
        return env

    def pool_env(self, folder: Path) -> dict[str, str]:
        """The ``ARCOORD_BUS__*`` variables of an idle pooled process: on a TLS bus, the certificate its control
        server presents (``busacl.POOL``, which no rule names); it opens no bus session until assigned."""
        if self._ca is None:
            return {}
        return {"ARCOORD_BUS__CONNECT": self._settings.bus.connect,
                **self._identity(folder, busacl.POOL).env()}  # fmt: skip

    def start_router(self, space: str, device: str, services: list[str], folder: Path) -> TenantRouter:
        """A tenant's router, listening once this returns (else ``StartError`` with its log's end)."""
        s = self._settings
        port = self._ports.allocate()
        endpoint = f"{s.bus.scheme}/{s.host}:{port}"
        cn = busacl.PIPELINE_ROUTER if device else busacl.SPACE_ROUTER
        bus = router_settings(endpoint, connect=s.bus.connect, **self._identity(folder, cn).bus_fields())
        folder.mkdir(parents=True, exist_ok=True)
        config = write_router_config(folder / "router.json", bus, tenant_acl(space, device, services))
        label = f"{space}/{device}" if device else f"space {space}"
        try:
            process = ChildProcess(f"router of {label}", s.python, ROUTER_MODULE, {CONFIG_ENV: str(config)},
                                   folder / "router.log")  # fmt: skip
        except Exception:
            self._ports.release(port)
            raise
        router = TenantRouter(endpoint, port, process, self._ports, config)
        router.wait_listening(s.host, time.monotonic() + s.start_timeout_s, label)
        return router


class TenantRouter:
    """A tenant's router process and the endpoint its services connect to."""

    def __init__(self, endpoint: str, port: int, process: ChildProcess, ports: PortAllocator, config: Path):
        self.endpoint, self.port, self.process, self._ports, self.config = endpoint, port, process, ports, config
        self.restarted_at: list[float] = []  # monotonic times the backend started it again
        self.gave_up = False

    def start_again(self, python: str) -> ChildProcess:
        """The same router again, on the same port and file (``OrchestratorError`` if it cannot be started); the
        caller makes it ``process``."""
        return ChildProcess(self.process.name, python, ROUTER_MODULE, {CONFIG_ENV: str(self.config)},
                            self.process.log_path)  # fmt: skip

    def wait_listening(self, host: str, deadline: float, label: str) -> None:
        while True:
            code = self.process.poll()
            if code is not None:
                self.stop(0.0)
                raise StartError(f"{label}: its router exited with code {code}; its log ends:\n"
                                 f"{self.process.log_tail()}")  # fmt: skip
            try:
                with socket.create_connection((host, self.port), timeout=0.5):
                    return
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.stop(0.0)
                raise StartError(f"{label}: its router does not listen on {self.endpoint}; its log ends:\n"
                                 f"{self.process.log_tail()}")  # fmt: skip
            time.sleep(ROUTER_POLL_S)

    def stop(self, grace_s: float) -> None:
        self.process.stop(grace_s)
        self._ports.release(self.port)

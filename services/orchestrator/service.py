"""What ``python -m arcoord.orchestrator`` runs: the REST API on uvicorn over a backend.

``OrchestratorRunner`` serves the API from a background thread, so another process (``arcoord up``,
tests, the demo) can embed it; port 0 binds an ephemeral port (``runner.port``). Starting it serves the spaces
of its store again (their global maps started) before the API answers. It joins the bus (``settings.bus``) to
announce which session of each device is admitted (``arcoord.common.admission``), what the gateways check.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import socket
import threading
import time

import uvicorn

from arcoord.common.admission import AdmissionBoard
from arcoord.common.bus import open_session
from arcoord.common.errors import BusError, OrchestratorError
from arcoord.common.net import bind_socket
from arcoord.common.service import wait_signalled
from arcoord.common.telemetry import setup_logging, start_metrics
from arcoord.common.tls import uvicorn_options
from arcoord.orchestrator.api import create_app
from arcoord.orchestrator.backends.base import Backend, create_backend
from arcoord.orchestrator.registry import DeviceRegistry
from arcoord.orchestrator.settings import OrchestratorSettings

log = logging.getLogger(__name__)


class OrchestratorRunner:
    """The orchestrator API served by uvicorn in a thread: ``start()``, ``port``/``url``, ``stop()``.

    ``stop()`` ends the server, which stops every device (the app's lifespan closes the registry).
    """

    def __init__(self, settings: OrchestratorSettings, backend: Backend | None = None):
        self.settings = settings
        self.backend = backend or create_backend(settings)
        self._bus = contextlib.ExitStack()
        try:
            try:
                session = self._bus.enter_context(open_session(settings.bus))
            except BusError as exc:
                raise OrchestratorError(f"orchestrator: {exc} (gateways learn the devices' admissions there)") from None
            self.admissions = AdmissionBoard(session)
            self._bus.callback(self.admissions.close)
            self.registry = DeviceRegistry(self.backend, settings, self.admissions)
        except BaseException:
            self._bus.close()
            self.backend.close()
            raise
        self.app = create_app(settings, self.registry)
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self.port: int | None = None

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.settings.host in ("0.0.0.0", "") else self.settings.host
        return f"{'https' if self.settings.tls else 'http'}://{host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> OrchestratorRunner:
        host = self.settings.host
        try:
            sock = bind_socket(socket.SOCK_STREAM, host, self.settings.api_port)
        except OSError as exc:
            self.registry.close()
            self._bus.close()
            raise OrchestratorError(f"cannot bind the orchestrator API to {host}:{self.settings.api_port}: {exc}")
        try:
            self.registry.restore_spaces()
            self.registry.restore_devices()
        except BaseException:
            sock.close()
            self.registry.close()
            self._bus.close()
            raise
        self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.app,
            log_config=None,
            log_level=self.settings.log_level.lower(),
            access_log=False,
            lifespan="on",
            timeout_graceful_shutdown=5,
            **uvicorn_options(self.settings.tls_cert, self.settings.tls_key),
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [sock]}, name="arcoord-orchestrator-api", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise OrchestratorError(f"the orchestrator API did not start on {host}:{self.port}")
            time.sleep(0.02)
        if not self.settings.admin_token:
            log.warning("ARCOORD_ADMIN_TOKEN is unset: the admin API on %s is open (local runs only)", self.url)
        log.info("orchestrator API on %s (backend %s, docs %s/docs)", self.url, self.backend.name, self.url)
        return self

    def stop(self) -> None:
        """Stop serving and stop every device; leaves no child process behind."""
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=self.settings.stop_grace_s + 15.0)
        # Normally done by the app's lifespan already; idempotent, and covers a server that never started.
        self.registry.close()
        self._bus.close()

    def __enter__(self) -> OrchestratorRunner:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(settings: OrchestratorSettings) -> None:
    """Serve until SIGTERM or SIGINT, then stop every device."""
    setup_logging(settings.log_level)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    # metrics on a port of their own too: Prometheus reaches them in plain HTTP whether or not the API serves TLS
    start_metrics(settings.metrics_port, settings.host)
    with OrchestratorRunner(settings):
        wait_signalled(stop)
    log.info("orchestrator stopped")

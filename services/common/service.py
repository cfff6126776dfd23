"""The frame every per-device service runs in: logging, /metrics, gRPC control and health, clean stop.

``__main__`` of a service builds its settings, then::

    with open_session(settings.bus) as session, DeviceService("decoder", settings, params) as service:
        module = DecoderModule(session, settings)   # subscribes, publishes
        service.ready()
        service.wait()                               # until SIGTERM / SIGINT or stop()
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable

from arcoord.common.control import ControlServer
from arcoord.common.settings import DeviceServiceSettings
from arcoord.common.telemetry import setup_logging, start_metrics

log = logging.getLogger(__name__)


class DeviceService:
    """Context manager owning a service's control server, metrics endpoint and stop event."""

    def __init__(
        self,
        name: str,
        settings: DeviceServiceSettings,
        params: dict[str, str] | None = None,
        apply: Callable[[dict[str, str]], None] | None = None,
        handle_signals: bool = True,
    ):
        self.name = name
        self.settings = settings
        self._params = params
        self._apply = apply
        self._handle_signals = handle_signals
        self.stop_event = threading.Event()
        self.control: ControlServer | None = None

    def __enter__(self) -> DeviceService:
        setup_logging(self.settings.log_level) if self._handle_signals else None
        start_metrics(self.settings.metrics_port, self.settings.host)
        self.control = ControlServer(
            self.name, self.settings.space, self.settings.device, self._params, self._apply,
            host=self.settings.host, port=self.settings.grpc_port,
        )
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self.stop_event.set())
        log.info(
            "%s for %s/%s: control on %s", self.name, self.settings.space, self.settings.device, self.control.address
        )
        return self

    def ready(self) -> None:
        """Report SERVING on the health check (call once subscriptions exist)."""
        self.control.set_serving(True)

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.stop_event.wait(timeout_s)

    def stop(self) -> None:
        self.stop_event.set()

    def __exit__(self, *exc) -> None:
        self.control.stop()
        log.info("%s for %s/%s stopped", self.name, self.settings.space, self.settings.device)

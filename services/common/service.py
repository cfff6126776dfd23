"""The frame every per-device (and per-space) service runs in: logging, /metrics, gRPC control and health, clean stop.

``__main__`` of a service builds its settings, then::

    with open_session(settings.bus) as session, DeviceService("decoder", settings, params) as service:
        module = DecoderModule(session, settings)   # subscribes, publishes
        service.ready()
        service.wait()                               # until SIGTERM / SIGINT or stop()

A per-space service (the global map) runs in the same frame: its settings have ``space`` and ``grpc_port``
but no ``device`` (``ServiceSettings``), and its control server reports an empty device.
"""

from __future__ import annotations

import faulthandler
import logging
import signal
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

from arcoord.common.control import ControlServer
from arcoord.common.settings import BusSettings
from arcoord.common.telemetry import setup_logging, start_metrics

log = logging.getLogger(__name__)

SIGNAL_POLL_S = 0.25
STOP_DEADLINE_S = 4.0  # after SIGTERM/SIGINT; the orchestrator's SIGKILL comes after its stop grace (5 s)


class ServiceSettings(Protocol):
    """What the frame reads of a service's settings: ``DeviceServiceSettings`` or a per-space service's settings
    (which have no ``device``: it is read as "")."""

    log_level: str
    metrics_port: int
    host: str
    bus: BusSettings
    space: str
    grpc_port: int


def _served(settings: ServiceSettings) -> str:
    """``space/device``, or ``space`` for a per-space service (for log lines)."""
    device = getattr(settings, "device", "")
    return f"{settings.space}/{device}" if device else settings.space


def wait_signalled(event: threading.Event) -> None:
    """Block until ``event`` is set, waking every ``SIGNAL_POLL_S``.

    CPython runs signal handlers in the main thread only, between bytecodes; a signal the kernel hands
    to another thread (one of Zenoh's or gRPC's) is handled once the main thread runs again, which the
    wake-ups guarantee whatever the blocking wait does with it.
    """
    while not event.wait(SIGNAL_POLL_S):
        pass


class DeviceService:
    """Context manager owning a service's control server, metrics endpoint and stop event."""

    def __init__(
        self,
        name: str,
        settings: ServiceSettings,
        params: dict[str, str] | None = None,
        apply: Callable[[dict[str, str]], None] | None = None,
        handle_signals: bool = True,
        servicers: Sequence[Callable] = (),
    ):
        self.name = name
        self._servicers = tuple(servicers)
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
            self.name, self.settings.space, getattr(self.settings, "device", ""), self._params, self._apply,
            host=self.settings.host, port=self.settings.grpc_port, servicers=self._servicers, tls=self.settings.bus,
        )
        if self._handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self._stop_requested())
        log.info("%s for %s: control on %s", self.name, _served(self.settings), self.control.address)
        return self

    def _stop_requested(self) -> None:
        """A signal: stop cleanly, but within ``STOP_DEADLINE_S`` whatever hangs.

        faulthandler's watchdog is a C thread that needs no GIL: if the clean stop blocks (seen once under
        load: a decoder whose parent orchestrator was killed never finished stopping), it writes every
        thread's traceback to the log and ends the process.
        """
        self.stop_event.set()
        faulthandler.dump_traceback_later(STOP_DEADLINE_S, exit=True)

    def ready(self) -> None:
        """Report SERVING on the health check (call once subscriptions exist)."""
        self.control.set_serving(True)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until stopped (a signal or ``stop()``), or ``timeout_s``; whether it was stopped."""
        if timeout_s is not None:
            return self.stop_event.wait(timeout_s)
        wait_signalled(self.stop_event)
        return True

    def stop(self) -> None:
        self.stop_event.set()

    def __exit__(self, *exc) -> None:
        self.control.stop()
        log.info("%s for %s stopped", self.name, _served(self.settings))


def run_module(
    name: str,
    settings: ServiceSettings,
    params: dict[str, str],
    start_module: Callable,
    stop_event: threading.Event | None = None,
    servicers: Sequence[Callable] = (),
) -> None:
    """Serve one per-device (or per-space) service: bus session, control + health, the module, until stopped.

    ``start_module(session)`` builds the module wrapper (it subscribes and publishes); it must have
    ``close()`` and may have ``configure(changes)``, which the gRPC Configure call reaches. Runs until
    SIGTERM/SIGINT, or until ``stop_event`` is set (in-process runs, which install no signal handlers).
    ``servicers``: more gRPC services on the control server (``add_*_to_server`` callables).
    """
    from arcoord.common.bus import open_session

    module = None

    def apply(changes: dict[str, str]) -> None:
        configure = getattr(module, "configure", None)
        if module is None:
            raise ValueError(f"{name} not started yet")
        if configure is None:
            raise ValueError(f"{name}: its parameters are fixed at start ({', '.join(sorted(changes))})")
        configure(changes)

    with (
        open_session(settings.bus) as session,
        DeviceService(name, settings, params, apply, handle_signals=stop_event is None, servicers=servicers) as service,
    ):
        module = start_module(session)
        try:
            service.ready()
            wait_signalled(stop_event or service.stop_event)
        finally:
            module.close()


def entry_point(prog: str, main: Callable, settings_class: type) -> int:
    """What a service's ``__main__`` runs: settings from the environment, ``main(settings)``, one-line errors."""
    import sys

    from arcoord.common.errors import ArcoordError
    from arcoord.common.settings import load_settings

    try:
        main(load_settings(settings_class))
    except ArcoordError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    return 0

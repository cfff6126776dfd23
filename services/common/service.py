"""The frame every per-device (and per-space) service runs in: logging, /metrics, gRPC control and health, clean stop.

``__main__`` of a service builds its settings, then::

    with open_session(settings.bus) as session, DeviceService("decoder", settings, params) as service:
        module = DecoderModule(session, settings)   # subscribes, publishes
        service.ready()
        service.wait()                               # until SIGTERM / SIGINT or stop()

A per-space service (the global map) runs in the same frame: its settings have ``space`` and ``grpc_port``
but no ``device`` (``ServiceSettings``), and its control server reports an empty device.

Started with ``ARCOORD_POOL=1`` (a warm pool's idle process), a service has no identity yet: ``serve_pooled``
opens its control server and metrics, does what is slow and needs no identity (imports, ``warm``), reports
``POOL_SERVICE`` SERVING, and waits. ``Control.Assign`` then hands it the variables it would have been started
with; its settings are built once from the idle environment plus those, and it runs as if started with them, on
the same control server. Until then it opens no bus session: an idle process holds no device's data or keys.
"""

from __future__ import annotations

import faulthandler
import logging
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

from arcoord.common.control import ControlServer
from arcoord.common.settings import ArcoordSettings, BusSettings
from arcoord.common.telemetry import setup_logging, start_metrics

log = logging.getLogger(__name__)

SIGNAL_POLL_S = 0.25
POOL_ENV = "ARCOORD_POOL"  # "1": start idle, for a warm pool, and take the identity from Control.Assign
# What an assignment may not change: the idle process is already bound to them and the orchestrator reaches it there.
POOL_FIXED = ("ARCOORD_HOST", "ARCOORD_GRPC_PORT", "ARCOORD_METRICS_PORT", POOL_ENV)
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
        control: ControlServer | None = None,
    ):
        """``control``: the running control server of an assigned pooled process (``serve_pooled``), which this
        service takes over (with its metrics and logging) instead of starting its own."""
        self.name = name
        self._servicers = tuple(servicers)
        self._pooled = control
        self.settings = settings
        self._params = params
        self._apply = apply
        self._handle_signals = handle_signals
        self.stop_event = threading.Event()
        self.control: ControlServer | None = None

    def __enter__(self) -> DeviceService:
        device = getattr(self.settings, "device", "")
        if self._pooled is not None:
            if self._servicers:
                raise ValueError(f"{self.name}: a pooled control server has its servicers from the start")
            logging.getLogger().setLevel(self.settings.log_level)
            self.control = self._pooled
            self.control.assume(self.name, self.settings.space, device, self._params, self._apply)
        else:
            setup_logging(self.settings.log_level) if self._handle_signals else None
            start_metrics(self.settings.metrics_port, self.settings.host)
            self.control = ControlServer(
                self.name, self.settings.space, device, self._params, self._apply,
                host=self.settings.host, port=self.settings.grpc_port, servicers=self._servicers,
                tls=self.settings.bus,
            )  # fmt: skip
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
    control: ControlServer | None = None,
) -> None:
    """Serve one per-device (or per-space) service: bus session, control + health, the module, until stopped.

    ``start_module(session)`` builds the module wrapper (it subscribes and publishes); it must have
    ``close()`` and may have ``configure(changes)``, which the gRPC Configure call reaches. Runs until
    SIGTERM/SIGINT, or until ``stop_event`` is set (in-process runs, which install no signal handlers).
    ``servicers``: more gRPC services on the control server (``add_*_to_server`` callables); ``control``: an
    assigned pooled process's control server, taken over (``serve_pooled``).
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
        DeviceService(name, settings, params, apply, handle_signals=stop_event is None, servicers=servicers,
                      control=control) as service,
    ):
        module = start_module(session)
        try:
            service.ready()
            wait_signalled(stop_event or service.stop_event)
        finally:
            module.close()


class IdleSettings(ArcoordSettings):
    """What a pooled process reads at start, before it has an identity: logging, metrics, where its control server
    listens, and the bus settings whose certificate (a pool identity, on a TLS bus) that server presents."""

    grpc_port: int = 0


class _Pooled:
    """An idle process's wait for its assignment: ``take`` (from the gRPC thread) checks and builds the settings,
    the main thread gets them from ``wait``."""

    def __init__(self, settings_class: type):
        self._settings_class = settings_class
        self._assigned: queue.Queue = queue.Queue(maxsize=1)
        self.fixed: dict[str, str] | None = None  # POOL_FIXED's effective values, once the control server is bound

    def take(self, env: dict[str, str]) -> None:
        from arcoord.common.settings import ENV_PREFIX, load_settings

        foreign = sorted(k for k in env if not k.startswith(ENV_PREFIX))
        if foreign:
            raise ValueError(f"an assignment holds {ENV_PREFIX}* variables only, not {', '.join(foreign)}")
        if self.fixed is None:
            raise ValueError("this process is not ready for an assignment yet")
        moved = sorted(k for k in POOL_FIXED if k in env and env[k] != self.fixed[k])
        if moved:
            raise ValueError(f"an assignment cannot change {', '.join(moved)}: this process is bound to them")
        before = dict(os.environ)
        os.environ.update(env)  # the settings are built once, from the environment the service would have started with
        try:
            settings = load_settings(self._settings_class)
        except Exception:
            os.environ.clear()
            os.environ.update(before)
            raise
        self._assigned.put_nowait(settings)

    def wait(self, stop_event: threading.Event):
        """The assigned settings, or None once ``stop_event`` is set first."""
        while not stop_event.is_set():
            try:
                return self._assigned.get(timeout=SIGNAL_POLL_S)
            except queue.Empty:
                continue
        return None


def serve_pooled(
    prog: str, main: Callable, settings_class: type, warm: Callable[[], None] | None = None,
    servicers: Sequence[Callable] = (),
) -> None:  # fmt: skip
    """Run idle until ``Control.Assign``, then ``main(settings, control=...)`` with the assigned settings.

    ``warm()`` does, before the process reports itself warm, what is slow and needs no identity (imports, files a
    model or vocabulary reads); a failure of it is logged and the process still serves, only colder. ``servicers``:
    more gRPC services the control server holds from the start (``main`` must not add them again).
    """
    from arcoord.common.settings import load_settings

    idle = load_settings(IdleSettings)
    setup_logging(idle.log_level)
    start_metrics(idle.metrics_port, idle.host)
    pooled = _Pooled(settings_class)
    stop_event = threading.Event()
    control = ControlServer(prog, host=idle.host, port=idle.grpc_port, tls=idle.bus, assign=pooled.take,
                            servicers=servicers)
    pooled.fixed = {"ARCOORD_HOST": idle.host, "ARCOORD_GRPC_PORT": str(control.port),
                    "ARCOORD_METRICS_PORT": str(idle.metrics_port), POOL_ENV: "1"}  # fmt: skip
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop_event.set())
    try:
        started = time.monotonic()
        if warm is not None:
            try:
                warm()
            except Exception as exc:  # the service itself reports what is wrong once assigned
                log.warning("%s: warming failed (it starts colder once assigned): %r", prog, exc)
        control.set_warm()
        log.info("%s idle in the pool: warm in %.2f s, control on %s", prog, time.monotonic() - started,
                 control.address)  # fmt: skip
        settings = pooled.wait(stop_event)
    except BaseException:
        control.stop()
        raise
    if settings is None:
        control.stop()
        log.info("%s stopped while idle", prog)
        return
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, signal.SIG_DFL)  # DeviceService installs its own
    log.info("%s assigned to %s", prog, _served(settings))
    main(settings, control=control)


def entry_point(
    prog: str, main: Callable, settings_class: type, warm: Callable[[], None] | None = None,
    servicers: Sequence[Callable] = (),
) -> int:  # fmt: skip
    """What a service's ``__main__`` runs: settings from the environment, ``main(settings)``, one-line errors; idle
    first with ``ARCOORD_POOL=1`` (``serve_pooled``, which runs ``warm`` and serves ``servicers`` from the start)."""
    import sys

    from arcoord.common.errors import ArcoordError
    from arcoord.common.settings import load_settings

    try:
        if os.environ.get(POOL_ENV) == "1":
            serve_pooled(prog, main, settings_class, warm, servicers)
        else:
            main(load_settings(settings_class))
    except ArcoordError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    return 0

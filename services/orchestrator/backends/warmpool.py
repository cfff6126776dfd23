"""The local backend's warm pool: idle processes of a default pipeline's services, started ahead of registrations.

An idle process (``ARCOORD_POOL=1``, ``arcoord.common.service.serve_pooled``) has done what is slow and needs no
device: its imports, its engine's native libraries, its vocabulary read. It has no identity and no bus session; on
a TLS bus its control server presents the ``busacl.POOL`` certificate, which no router rule names. ``take`` hands
one out for a device's service; the backend then sends it that service's variables with ``Control.Assign`` (over
the control channel's mutual TLS), and it runs as if started with them. A filler thread keeps ``size`` idle
processes of each service, starting one at a time so that refilling never takes the CPU from the devices at once.
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from prometheus_client import Counter, Gauge

from arcoord.common.control import POOL_SERVICE, ControlError, wait_healthy
from arcoord.common.errors import OrchestratorError
from arcoord.common.service import POOL_ENV
from arcoord.common.settings import BusSettings
from arcoord.orchestrator.backends.base import ServicePlan
from arcoord.orchestrator.processes import AdoptedProcess, ChildProcess, PortAllocator

log = logging.getLogger(__name__)

FILL_INTERVAL_S = 0.25
# After a take, refilling waits this long: the assigned device is building its engines and meeting its first frames,
# and a new process's imports would take a core from it (two cores here).
REFILL_PAUSE_S = 3.0
WARM_CHECK_TIMEOUT_S = 0.2

POOL_IDLE = Gauge("arcoord_orchestrator_pool_idle", "Idle pooled processes warm and ready to be assigned",
                  ["service"])  # fmt: skip
POOL_TAKEN = Counter("arcoord_orchestrator_pool_taken_total",
                     "Services of devices and spaces started by assigning a pooled process (hit), cold for want of one "
                     "(miss), or cold after a pooled one refused its assignment or did not answer (refused)",
                     ["service", "outcome"])  # fmt: skip
POOL_EXITS = Counter("arcoord_orchestrator_pool_exits_total", "Idle pooled processes that ended on their own",
                     ["service"])  # fmt: skip


@dataclass
class Idle:
    """One pooled process: the plan it was started for, its ports, and the environment it was started with."""

    name: str
    module: str
    process: ChildProcess | AdoptedProcess
    grpc_port: int
    metrics_port: int
    host: str
    env: dict[str, str]
    warm: bool = False

    @property
    def grpc(self) -> str:
        return f"{self.host}:{self.grpc_port}"

    def record(self) -> dict:
        p = self.process
        return {"name": self.name, "module": self.module, "pid": p.pid, "create_time": p.create_time,
                "log_path": str(p.log_path)}  # fmt: skip


def assignment(idle_env: dict[str, str], env: dict[str, str]) -> dict[str, str]:
    """What ``Control.Assign`` sends a pooled process to run with ``env``: the variables its idle environment does
    not already hold with the same value."""
    return {name: value for name, value in env.items() if idle_env.get(name) != value}


class WarmPool:
    """``size`` idle processes of each of ``plans``, kept by a filler thread; ``take`` one, ``close`` them all.

    ``common_env(grpc_port, metrics_port, folder)`` gives an idle process's variables beyond its plan's (host,
    ports, log level, lease, its bus identity); ``record``/``forget`` keep them in the backend's records, so that
    the orchestrator after a crash stops the ones this one left.
    """

    def __init__(
        self, plans: list[ServicePlan], size: int, *, python: str, host: str, folder: Path, ports: PortAllocator,
        common_env: Callable[[int, int, Path], dict[str, str]], bus: BusSettings, stop_grace_s: float,
        record: Callable[[Idle], None] = lambda idle: None, forget: Callable[[Idle], None] = lambda idle: None,
    ):  # fmt: skip
        self._plans = {plan.name: plan for plan in plans}
        self.size = size
        self._python, self._host, self._folder, self._ports = python, host, folder, ports
        self._common_env, self._bus, self._grace_s = common_env, bus, stop_grace_s
        self._record, self._forget = record, forget
        self._idle: dict[str, list[Idle]] = {name: [] for name in self._plans}
        self._serial = itertools.count()
        self._taken_at = -REFILL_PAUSE_S  # monotonic time of the last take
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._filler = threading.Thread(target=self._fill, name="arcoord-warm-pool", daemon=True)
        self._filler.start()

    @property
    def services(self) -> tuple[str, ...]:
        return tuple(self._plans)

    def take(self, name: str) -> Idle | None:
        """A warm idle process of service ``name`` (out of the pool from now on), or None if there is none."""
        with self._lock:
            warm = [idle for idle in self._idle.get(name, ()) if idle.warm and idle.process.poll() is None]
            if warm:
                self._idle[name].remove(warm[0])
                self._gauge(name)
            self._taken_at = time.monotonic()
        if not warm:
            POOL_TAKEN.labels(name, "miss").inc()
            return None
        self._forget(warm[0])
        return warm[0]

    def assigned(self, idle: Idle, ok: bool) -> None:
        """Count how a taken process's assignment went (the caller stops one that refused)."""
        POOL_TAKEN.labels(idle.name, "hit" if ok else "refused").inc()

    def counts(self) -> dict[str, dict[str, int]]:
        """Per service: idle processes warm, and still warming."""
        with self._lock:
            return {name: {"warm": self._count_warm(name), "warming": len(idle) - self._count_warm(name)}
                    for name, idle in self._idle.items()}  # fmt: skip

    def wait_warm(self, timeout_s: float) -> bool:
        """Whether every service has ``size`` warm idle processes within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(c["warm"] >= self.size for c in self.counts().values()):
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self._closed.set()
        self._wake.set()
        self._filler.join(timeout=5.0)
        with self._lock:
            idle = [i for group in self._idle.values() for i in group]
            for name, group in self._idle.items():
                group.clear()
                self._gauge(name)
        for i in idle:
            self._release(i)

    # -- the filler ----------------------------------------------------------------------------------

    def _count_warm(self, name: str) -> int:
        return sum(1 for idle in self._idle[name] if idle.warm)

    def _gauge(self, name: str) -> None:
        """Under the lock: ``POOL_IDLE`` of ``name`` after a change."""
        POOL_IDLE.labels(name).set(self._count_warm(name))

    def _fill(self) -> None:
        while not self._closed.is_set():
            self._check()
            started = self._start_one()
            if not started:
                self._wake.wait(FILL_INTERVAL_S)
                self._wake.clear()

    def _check(self) -> None:
        """Idle processes that ended are dropped (and counted); warming ones that report warm are marked so."""
        with self._lock:
            idle = [i for group in self._idle.values() for i in group]
        for i in idle:
            code = i.process.poll()
            if code is not None:
                log.warning("pool: idle %s (pid %d) exited with code %d; its log (%s) ends:\n%s", i.name,
                            i.process.pid, code, i.process.log_path, i.process.log_tail())  # fmt: skip
                POOL_EXITS.labels(i.name).inc()
                with self._lock:
                    if i in self._idle[i.name]:
                        self._idle[i.name].remove(i)
                    self._gauge(i.name)
                self._release(i)
                continue
            if not i.warm:
                try:
                    wait_healthy(i.grpc, timeout_s=WARM_CHECK_TIMEOUT_S, service=POOL_SERVICE, tls=self._bus)
                except ControlError:
                    continue
                with self._lock:
                    i.warm = True
                    self._gauge(i.name)

    def _start_one(self) -> bool:
        """Start an idle process of the first service short of ``size`` (none while one is still warming)."""
        with self._lock:
            if any(not i.warm for group in self._idle.values() for i in group):
                return False  # one at a time: each warms on a core of its own
            if time.monotonic() - self._taken_at < REFILL_PAUSE_S:
                return False
            short = [name for name, group in self._idle.items() if len(group) < self.size]
        if not short or self._closed.is_set():
            return False
        plan = self._plans[short[0]]
        # unique across orchestrators on one run_dir: a successor's idle processes never share a log with the
        # services it took over (an assigned service keeps logging where it started)
        slot = f"{plan.name.replace(':', '-')}-{os.getpid()}-{next(self._serial)}"
        grpc_port, metrics_port = self._ports.allocate(), self._ports.allocate()
        folder = self._folder / slot
        env = {POOL_ENV: "1", **self._common_env(grpc_port, metrics_port, folder), **plan.env}
        try:
            process = ChildProcess(f"idle {plan.name}", self._python, plan.module, env, folder / "service.log")
        except OrchestratorError as exc:
            self._ports.release(grpc_port)
            self._ports.release(metrics_port)
            log.warning("pool: %s not started: %s", plan.name, exc)
            self._closed.wait(1.0)
            return False
        idle = Idle(plan.name, plan.module, process, grpc_port, metrics_port, self._host, env)
        with self._lock:
            self._idle[plan.name].append(idle)
        self._record(idle)
        log.debug("pool: idle %s started (pid %d)", plan.name, process.pid)
        return True

    def _release(self, idle: Idle) -> None:
        idle.process.stop(self._grace_s)
        self._ports.release(idle.grpc_port)
        self._ports.release(idle.metrics_port)
        self._forget(idle)

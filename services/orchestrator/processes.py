"""Child OS processes of the orchestrator: spawned in their own process group with their output in a
log file, stopped with SIGTERM then SIGKILL, and tied to the orchestrator's life (``launch.py``): they end with it,
or, given a lease, once the lease goes stale (a crashed orchestrator's children wait that long for the next one to
take them over as ``AdoptedProcess``)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import psutil

from arcoord.common.errors import OrchestratorError
from arcoord.common.net import free_port

log = logging.getLogger(__name__)

# Children are forked from this one long-lived thread: Linux delivers the parent-death signal when the
# *thread* that forked a child ends, so an API worker thread (which may retire) must not fork them.
_spawner: ThreadPoolExecutor | None = None
_spawner_lock = threading.Lock()


def _spawn_thread() -> ThreadPoolExecutor:
    global _spawner
    with _spawner_lock:
        if _spawner is None:
            _spawner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="arcoord-spawner")
        return _spawner


def child_env(env: Mapping[str, str]) -> dict[str, str]:
    """This process's environment without its ``ARCOORD_*`` variables (secrets, its own ports), plus ``env``."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("ARCOORD_")}
    base["PYTHONUNBUFFERED"] = "1"
    base.update(env)
    return base


# A child given a lease (launch.py): it ends once the file's modification time is older than LEASE_S seconds.
LEASE_ENV, LEASE_S_ENV = "ARCOORD_LAUNCH_LEASE", "ARCOORD_LAUNCH_LEASE_S"


class _Process:
    """What the backends do with a service's process: signal its group, stop it, read its log."""

    name: str
    pid: int
    log_path: Path

    def poll(self) -> int | None:
        raise NotImplementedError

    def wait(self, grace_s: float) -> int:
        raise NotImplementedError

    @property
    def alive(self) -> bool:
        return self.poll() is None

    def _signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def send_signal(self, sig: int) -> None:
        """``sig`` to the whole process group (SIGKILL: a crash; SIGSTOP / SIGCONT: a hang and its end)."""
        if self.alive:
            self._signal_group(sig)

    def terminate(self) -> None:
        """Ask the whole process group to stop (SIGTERM); ``wait`` for it."""
        if self.alive:
            self._signal_group(signal.SIGTERM)

    def stop(self, grace_s: float) -> int:
        self.terminate()
        return self.wait(grace_s)

    def log_tail(self, lines: int = 8) -> str:
        """The last ``lines`` lines of the log (for error messages)."""
        try:
            with open(self.log_path, "rb") as f:
                f.seek(0, os.SEEK_END)
                f.seek(max(0, f.tell() - 8192))
                text = f.read().decode(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


class ChildProcess(_Process):
    """One running ``python -m module`` in its own process group, its stdout and stderr in ``log_path``."""

    def __init__(self, name: str, python: str, module: str, env: Mapping[str, str], log_path: Path):
        self.name = name
        self.module = module
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        argv = [python, "-m", "arcoord.orchestrator.launch", str(os.getpid()), module]
        with open(self.log_path, "ab") as out:
            out.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} starting {name}: python -m {module}\n".encode())
            out.flush()
            try:
                self._popen = (
                    _spawn_thread()
                    .submit(
                        subprocess.Popen,
                        argv,
                        env=child_env(env),
                        stdin=subprocess.DEVNULL,
                        stdout=out,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,  # own session and process group: Ctrl-C on a terminal
                    )  # reaches the orchestrator, which stops its children in order
                    .result()
                )
            except OSError as exc:
                raise OrchestratorError(f"cannot start {name} ({python} -m {module}): {exc}") from None
        self.pid = self._popen.pid
        try:
            self.create_time = psutil.Process(self.pid).create_time()  # with the pid, which process this is
        except psutil.Error:
            self.create_time = 0.0  # ended already: poll() says so
        log.debug("%s started: pid %d, log %s", name, self.pid, self.log_path)

    def poll(self) -> int | None:
        """The exit code once the process has ended, else None."""
        return self._popen.poll()

    def wait(self, grace_s: float) -> int:
        """Wait up to ``grace_s`` for the exit, then SIGKILL the group; returns the exit code."""
        try:
            code = self._popen.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) did not stop within %.1f s: killing it", self.name, self.pid, grace_s)
            self._signal_group(signal.SIGKILL)
            code = self._popen.wait()
        self._signal_group(signal.SIGKILL)  # anything the service itself started, still in its group
        return code


ADOPTED_EXIT = -1  # an adopted process's exit code is its first parent's to read: not known here
_POLL_S = 0.05


class AdoptedProcess(_Process):
    """A child an earlier orchestrator started (it crashed; the child's lease kept it running), found again by its
    pid and start time, so that a pid reused by another process is never taken for it."""

    def __init__(self, name: str, pid: int, create_time: float, module: str, log_path: Path):
        self.name, self.pid, self.create_time, self.module = name, pid, create_time, module
        self.log_path = Path(log_path)

    def poll(self) -> int | None:
        try:
            process = psutil.Process(self.pid)
            if abs(process.create_time() - self.create_time) > 0.01 or process.status() == psutil.STATUS_ZOMBIE:
                return ADOPTED_EXIT
        except psutil.Error:
            return ADOPTED_EXIT
        return None

    def wait(self, grace_s: float) -> int:
        deadline = time.monotonic() + grace_s
        while self.alive and time.monotonic() < deadline:
            time.sleep(_POLL_S)
        if self.alive:
            log.warning("%s (pid %d) did not stop within %.1f s: killing it", self.name, self.pid, grace_s)
        self._signal_group(signal.SIGKILL)
        while self.alive and time.monotonic() < deadline + 5.0:
            time.sleep(_POLL_S)
        return ADOPTED_EXIT


def stop_all(children: list[_Process], grace_s: float) -> None:
    """SIGTERM every child at once, then wait for each (SIGKILL after the shared grace)."""
    for child in children:
        child.terminate()
    deadline = time.monotonic() + grace_s
    for child in children:
        child.wait(max(0.0, deadline - time.monotonic()))


class PortAllocator:
    """Free local ports for children, never handing out one it already gave and has not taken back."""

    def __init__(self, host: str = "127.0.0.1"):
        self._host = host
        self._taken: set[tuple[str, int]] = set()
        self._lock = threading.Lock()

    def allocate(self, kind: str = "tcp") -> int:
        with self._lock:
            for _ in range(100):
                port = free_port(kind, self._host)
                if (kind, port) not in self._taken:
                    self._taken.add((kind, port))
                    return port
        raise OrchestratorError(f"no free {kind} port on {self._host}")

    def claim(self, port: int, kind: str = "tcp") -> None:
        """Count ``port`` as handed out (an adopted service's)."""
        with self._lock:
            self._taken.add((kind, port))

    def release(self, port: int, kind: str = "tcp") -> None:
        with self._lock:
            self._taken.discard((kind, port))

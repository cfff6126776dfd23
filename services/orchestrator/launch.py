"""``python -m arcoord.orchestrator.launch PARENT_PID MODULE``: run ``python -m MODULE`` as a child that
dies with its parent, or with its lease.

Without a lease, it sets Linux's parent-death signal (SIGTERM) before running the module, so a crashed or
SIGKILLed orchestrator leaves no per-device service behind; elsewhere it only runs the module. A thread backs the
signal up: ``ORPHAN_GRACE_S`` after the parent is gone, it kills the process, whatever its clean stop is doing.

With a lease (``ARCOORD_LAUNCH_LEASE``, a file the orchestrator touches every second, and
``ARCOORD_LAUNCH_LEASE_S``), the child outlives its parent while the lease is fresh: a crashed orchestrator's
successor takes it over by touching the same file. Once the lease is older than that, or gone, the child stops
(SIGTERM, then SIGKILL ``ORPHAN_GRACE_S`` later).
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import runpy
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
# longer than a service's own deadline after SIGTERM (common.service.STOP_DEADLINE_S): the clean stop goes first
ORPHAN_GRACE_S = 6.0


def _end_when_orphaned(parent_pid: int) -> None:
    """Kill this process ``ORPHAN_GRACE_S`` after its parent is gone. About once in 40 runs under load, a service
    was still alive 10 s after its orchestrator was killed, though its SIGTERM handler arms a 4 s watchdog."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    time.sleep(ORPHAN_GRACE_S)
    os.kill(os.getpid(), signal.SIGKILL)


def _end_when_lease_stale(lease: str, lease_s: float) -> None:
    while True:
        try:
            age_s = time.time() - os.stat(lease).st_mtime
        except OSError:
            age_s = float("inf")  # the orchestrator closed: it removes the lease once its children are stopped
        if age_s > lease_s:
            break
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(ORPHAN_GRACE_S)
    os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> None:
    parent_pid, module = int(argv[0]), argv[1]
    lease, lease_s = os.environ.get("ARCOORD_LAUNCH_LEASE", ""), float(os.environ.get("ARCOORD_LAUNCH_LEASE_S") or 0)
    if lease and lease_s > 0:
        threading.Thread(target=_end_when_lease_stale, args=(lease, lease_s), name="lease-watch", daemon=True).start()
    elif sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            sys.exit(1)
        threading.Thread(target=_end_when_orphaned, args=(parent_pid,), name="orphan-watch", daemon=True).start()
    if importlib.util.find_spec(module) is None:
        print(f"arcoord.orchestrator.launch: error: no module named {module}", file=sys.stderr)
        sys.exit(1)
    sys.argv = [module, *argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])

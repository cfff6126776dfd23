"""``python -m arcoord.orchestrator.launch PARENT_PID MODULE``: run ``python -m MODULE`` as a child that
dies with its parent.

Sets Linux's parent-death signal (SIGTERM) before running the module, so a crashed or SIGKILLed
orchestrator leaves no per-device service behind; elsewhere it only runs the module.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import runpy
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> None:
    parent_pid, module = int(argv[0]), argv[1]
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            sys.exit(1)
    if importlib.util.find_spec(module) is None:
        print(f"arcoord.orchestrator.launch: error: no module named {module}", file=sys.stderr)
        sys.exit(1)
    sys.argv = [module, *argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])

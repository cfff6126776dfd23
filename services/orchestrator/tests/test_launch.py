"""``arcoord.orchestrator.launch``: a child that dies with its parent, even one whose clean stop never ends."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time

from arcoord.orchestrator.launch import ORPHAN_GRACE_S


def test_an_orphan_that_ignores_its_sigterm_is_killed_after_the_grace(tmp_path, alive):
    """The parent-death signal is SIGTERM, which a service handles with a clean stop; a child whose handling
    never runs (here: SIGTERM ignored) is still gone ``ORPHAN_GRACE_S`` after its parent."""
    (tmp_path / "stubborn.py").write_text("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
                                         "print('ready', flush=True)\ntime.sleep(300)\n")  # fmt: skip
    parent_script = textwrap.dedent(
        f"""
        import json, os, subprocess, sys, time
        env = dict(os.environ, PYTHONPATH={str(tmp_path)!r} + os.pathsep + os.environ.get("PYTHONPATH", ""))
        child = subprocess.Popen([sys.executable, "-m", "arcoord.orchestrator.launch", str(os.getpid()), "stubborn"],
                                 env=env, stdout=subprocess.PIPE, text=True)
        child.stdout.readline()
        print(json.dumps(child.pid), flush=True)
        time.sleep(300)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_script], stdout=subprocess.PIPE, text=True)
    try:
        pid = json.loads(parent.stdout.readline())
        assert alive(pid)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    time.sleep(1.0)
    assert alive(pid), "SIGTERM is ignored here: only the backstop can end it"
    deadline = time.monotonic() + ORPHAN_GRACE_S + 5.0
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not alive(pid)

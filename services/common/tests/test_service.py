"""The frame of a per-device service: a signal stops it cleanly, and within a deadline when stopping hangs."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

from arcoord.common.service import STOP_DEADLINE_S

_SERVICE = textwrap.dedent(
    """
    import signal, sys, threading, time
    from arcoord.common.service import DeviceService
    from arcoord.common.settings import DeviceServiceSettings

    settings = DeviceServiceSettings(space="lab", device="phone1")
    with DeviceService("stuck", settings) as service:
        service.ready()
        print("ready", flush=True)
        if sys.argv[1] == "other-thread":  # the signal lands on a thread that is not the main one
            threading.Thread(target=lambda: signal.pthread_kill(threading.get_ident(), signal.SIGTERM)).start()
        service.wait()
        print("stopping", flush=True)
        if sys.argv[1] == "hang":
            time.sleep(120)  # a clean stop that never ends
    print("stopped", flush=True)
    """
)


def _run_until_signalled(mode: str) -> tuple[int, str, str, float]:
    process = subprocess.Popen([sys.executable, "-c", _SERVICE, mode], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    started = time.monotonic()
    if mode != "other-thread":
        process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=STOP_DEADLINE_S + 20)
    return process.returncode, out, err, time.monotonic() - started


def test_sigterm_stops_a_service_cleanly():
    code, out, _, _ = _run_until_signalled("clean")
    assert code == 0 and out.split() == ["stopping", "stopped"]


def test_a_stop_that_hangs_ends_after_the_deadline_with_every_thread_traced():
    code, out, err, elapsed = _run_until_signalled("hang")
    assert code != 0 and "stopped" not in out
    assert STOP_DEADLINE_S - 0.5 < elapsed < STOP_DEADLINE_S + 10
    assert "Timeout (0:00:0" in err and 'File "<string>"' in err  # faulthandler's dump of the stuck thread


def test_a_signal_delivered_to_another_thread_still_stops_the_service():
    """CPython runs handlers in the main thread only: the waiting main thread still handles it, promptly."""
    code, out, _, elapsed = _run_until_signalled("other-thread")
    assert code == 0 and out.split() == ["stopping", "stopped"] and elapsed < 5

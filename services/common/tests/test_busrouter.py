"""A tenant's router in its own process (``python -m arcoord.common.busrouter``) with a rendered configuration."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

from arcoord.common import busacl, keys
from arcoord.common.bus import client_settings, open_session, router_settings
from arcoord.common.buspki import BusCA
from arcoord.common.busrouter import write_router_config
from arcoord.common.net import free_port


def test_a_device_router_process_serves_its_pipeline_under_its_rules(tmp_path):
    ca = BusCA.create()
    router_id = ca.issue(tmp_path, busacl.PIPELINE_ROUTER)
    decoder = ca.issue(tmp_path, busacl.decoder_cn("lab", "a"))
    engine = ca.issue(tmp_path, busacl.engine_cn("lab", "a", "vio"))
    endpoint = f"tls/127.0.0.1:{free_port()}"
    path = write_router_config(
        tmp_path / "router.json", router_settings(endpoint, **router_id.bus_fields()),
        busacl.device_router_acl("lab", "a", ["vio"]),
    )  # fmt: skip
    written = json.loads(path.read_text())
    assert written["mode"] == "router" and written["access_control"]["default_permission"] == "deny"
    link = written["transport"]["link"]
    assert link["tls"]["enable_mtls"] is True and link["protocols"] == ["tls"]
    command = [sys.executable, "-m", "arcoord.common.busrouter", str(path)]
    router = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        assert "listening" in router.stdout.readline()
        frames, forged, done = [], [], threading.Event()
        with (
            open_session(client_settings(endpoint, **decoder.bus_fields())) as dec,
            open_session(client_settings(endpoint, **engine.bus_fields())) as eng,
        ):
            eng.declare_subscriber(keys.frame("lab", "a"), lambda s: (frames.append(s), done.set()))
            eng.declare_subscriber(keys.video("lab", "a"), forged.append)  # not the engine's: refused
            time.sleep(0.5)
            dec.put(keys.frame("lab", "a"), b"frame")
            dec.put(keys.video("lab", "a"), b"video")  # not the decoder's to put either
            assert done.wait(5.0)
            time.sleep(0.3)
        assert [s.payload.to_bytes() for s in frames] == [b"frame"] and forged == []
    finally:
        router.send_signal(signal.SIGTERM)
        assert router.wait(10) == 0

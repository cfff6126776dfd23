"""The local backend on its own: the env contract, start failures, process groups, parent death."""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import textwrap
import time

import httpx
import psutil
import pytest

from arcoord.common.calibration import DeviceCalibration
from arcoord.common.errors import OrchestratorError, SettingsError
from arcoord.common.net import free_port
from arcoord.common.settings import load_settings
from arcoord.orchestrator.backends import DeviceId, DeviceSpec, VideoSpec, create_backend, device_plan
from arcoord.orchestrator.backends.base import DeviceExistsError, StartError, UnknownDeviceError
from arcoord.orchestrator.settings import OrchestratorSettings


def spec_of(calibration: dict, device: str = "phone1", preset: str = "none") -> DeviceSpec:
    return DeviceSpec("lab", device, DeviceCalibration.from_dict(calibration), VideoSpec(640, 480, 30.0), preset)


def test_device_plan_is_the_env_contract(make_settings, calibration, tmp_path):
    vocabulary = tmp_path / "voc.txt"
    vocabulary.write_text("vocabulary")
    plans = device_plan(spec_of(calibration, preset="orbslam3-mono-inertial"), make_settings(vocabulary=vocabulary))
    by_name = {p.name: p for p in plans}
    assert list(by_name) == ["decoder", "engine:orbslam3-mono-inertial", "selector"]
    assert by_name["decoder"].module == "arcoord.decoder"
    assert by_name["decoder"].env["ARCOORD_WIDTH"] == "640" and by_name["decoder"].env["ARCOORD_HEIGHT"] == "480"
    engine = by_name["engine:orbslam3-mono-inertial"]
    assert engine.module == "arcoord.engines" and engine.env["ARCOORD_ENGINE"] == "orbslam3-mono-inertial"
    assert engine.env["ARCOORD_VOCABULARY"] == str(vocabulary)
    assert DeviceCalibration.from_json(engine.env["ARCOORD_CALIBRATION"]).camera.fu == calibration["camera"]["fu"]
    selector = by_name["selector"].env
    assert set(selector) == {"ARCOORD_ENGINES", "ARCOORD_CALIBRATION", "ARCOORD_SELECTOR_MODEL"}
    assert selector["ARCOORD_SELECTOR_MODEL"] == "shipped"  # the selector finds whether one reads its engines
    assert selector["ARCOORD_ENGINES"] == "orbslam3-mono-inertial"
    assert selector["ARCOORD_CALIBRATION"] == engine.env["ARCOORD_CALIBRATION"]  # T_body_cam: body to camera poses

    with pytest.raises(StartError, match="ARCOORD_VOCABULARY is unset"):
        device_plan(spec_of(calibration, preset="orbslam3-mono"), make_settings())
    with pytest.raises(StartError, match="is missing"):
        device_plan(spec_of(calibration, preset="orbslam3-mono"), make_settings(vocabulary=tmp_path / "no.txt"))


def test_children_get_the_env_contract_and_nothing_else(backend_of, calibration, router_endpoint, monkeypatch, alive):
    monkeypatch.setenv("ARCOORD_TOKEN_SECRET", "must-not-reach-the-children-xxxxxxxxxx")
    monkeypatch.setenv("ARCOORD_API_PORT", "1234")
    backend = backend_of()
    handle = backend.start_device(spec_of(calibration))
    assert handle.state == "running"
    ports = set()
    for service in handle.services:
        process = psutil.Process(service.pid)
        env = process.environ()
        assert env["ARCOORD_SPACE"] == "lab" and env["ARCOORD_DEVICE"] == "phone1"
        assert env["ARCOORD_BUS__MODE"] == "peer" and env["ARCOORD_BUS__CONNECT"] == router_endpoint
        assert env["ARCOORD_BUS__LISTEN"] == "tcp/127.0.0.1:0"
        assert service.grpc == f"127.0.0.1:{env['ARCOORD_GRPC_PORT']}"
        assert int(env["ARCOORD_METRICS_PORT"]) == service.metrics_port
        assert "ARCOORD_TOKEN_SECRET" not in env and "ARCOORD_API_PORT" not in env
        assert os.getpgid(service.pid) == service.pid  # each leads its own process group
        ports |= {int(env["ARCOORD_GRPC_PORT"]), service.metrics_port}
        # Its own /metrics answers on the port it was given.
        text = httpx.get(f"http://127.0.0.1:{service.metrics_port}/metrics", timeout=5).text
        assert "arcoord_" in text
        assert service.log_path.endswith(".log")
    assert len(ports) == 2 * len(handle.services)
    decoder = handle.service("decoder")
    assert "ARCOORD_CALIBRATION" in psutil.Process(decoder.pid).environ()

    with pytest.raises(DeviceExistsError):
        backend.start_device(spec_of(calibration))
    backend.stop_device(DeviceId("lab", "phone1"))
    assert not any(alive(s.pid) for s in handle.services)
    with pytest.raises(UnknownDeviceError):
        backend.status(DeviceId("lab", "phone1"))
    with pytest.raises(UnknownDeviceError):
        backend.stop_device(DeviceId("lab", "phone1"))


def test_child_failing_at_start_is_a_start_error(backend_of, calibration):
    dead_router = f"tcp/127.0.0.1:{free_port()}"  # nothing listens: the services cannot join the bus
    backend = backend_of(bus={"mode": "client", "connect": dead_router}, start_timeout_s=30.0)
    started = time.monotonic()
    with pytest.raises(StartError, match=r"exited with code 1 before serving; its log .* ends:\n"):
        backend.start_device(spec_of(calibration))
    assert time.monotonic() - started < 25.0  # noticed the exit, did not wait for the timeout
    assert backend.list() == []


def test_start_timeout_is_a_start_error(backend_of, calibration):
    backend = backend_of(start_timeout_s=0.2)
    with pytest.raises(StartError, match=r"not SERVING after"):
        backend.start_device(spec_of(calibration))
    assert backend.list() == []
    # The id is free again (for the next orchestrator on this data dir: one holds it at a time).
    backend.close()
    backend_ok = backend_of()
    assert backend_ok.start_device(spec_of(calibration)).state == "running"


def test_missing_interpreter_is_a_start_error(backend_of, calibration):
    backend = backend_of(python="/nonexistent/python")
    with pytest.raises(StartError, match="cannot start decoder"):
        backend.start_device(spec_of(calibration))


def test_settings_errors_name_the_variable(monkeypatch):
    monkeypatch.delenv("ARCOORD_TOKEN_SECRET", raising=False)
    with pytest.raises(SettingsError, match="ARCOORD_TOKEN_SECRET"):
        load_settings(OrchestratorSettings)
    monkeypatch.setenv("ARCOORD_TOKEN_SECRET", secrets.token_hex(32))
    monkeypatch.setenv("ARCOORD_BACKEND", "kubernetes")
    with pytest.raises(SettingsError, match="ARCOORD_ADMIN_TOKEN: .*required with the 'kubernetes' backend"):
        load_settings(OrchestratorSettings)
    monkeypatch.setenv("ARCOORD_BACKEND", "nowhere")
    monkeypatch.setenv("ARCOORD_ADMIN_TOKEN", secrets.token_hex(32))
    with pytest.raises(OrchestratorError, match="not a backend"):
        create_backend(load_settings(OrchestratorSettings))


def test_children_die_with_a_killed_orchestrator(router_endpoint, calibration, tmp_path, alive):
    """The parent-death signal (no successor may take them over: adopt_window_s 0): a SIGKILLed orchestrator (no
    clean-up at all) leaves no service behind."""
    script = textwrap.dedent(
        f"""
        import json, sys, time
        from arcoord.common.calibration import DeviceCalibration
        from arcoord.orchestrator.backends import DeviceSpec, VideoSpec, create_backend
        from arcoord.orchestrator.settings import OrchestratorSettings

        settings = OrchestratorSettings(
            token_secret={secrets.token_hex(32)!r}, bus={{"mode": "client", "connect": {router_endpoint!r}}},
            run_dir={str(tmp_path / "run")!r}, adopt_window_s=0,
        )
        backend = create_backend(settings)
        calibration = DeviceCalibration.from_dict(json.loads({json.dumps(calibration)!r}))
        handle = backend.start_device(DeviceSpec("lab", "orphan", calibration, VideoSpec(640, 480, 30.0), "none"))
        print(json.dumps([s.pid for s in handle.services]), flush=True)
        time.sleep(120)
        """
    )
    orchestrator = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        pids = json.loads(orchestrator.stdout.readline())
        assert len(pids) == 2 and all(alive(pid) for pid in pids)
    finally:
        orchestrator.send_signal(signal.SIGKILL)
        orchestrator.wait()
    deadline = time.monotonic() + 10.0
    while any(alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(pid) for pid in pids)


def test_a_port_taken_before_its_service_binds_it_is_retried_on_fresh_ports(backend_of, calibration, caplog):
    """free_port is racy: another process can take a port between allocation and bind. The device starts again
    once on fresh ports instead of failing."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        backend = backend_of()
        real = backend._ports.allocate
        calls = []

        def allocate(kind="tcp"):
            calls.append(kind)
            return port if len(calls) == 2 else real(kind)  # the decoder's metrics port: already taken

        backend._ports.allocate = allocate
        with caplog.at_level("WARNING", logger="arcoord.orchestrator.backends.local"):
            handle = backend.start_device(spec_of(calibration))
    assert [s.name for s in handle.services] == ["decoder", "selector"]
    assert "a port was taken before its service bound it" in caplog.text
    assert len(calls) == 8  # two services, two ports each, twice
    backend.stop_device(handle.id)


def test_a_second_backend_on_the_same_data_dir_is_refused_with_the_holders_pid(backend_of, make_settings, tmp_path):
    """One orchestrator per data_dir: a second backend on it stops at start naming the first one's pid; once the first
    is closed, the folder is free again."""
    first = backend_of(data_dir=tmp_path / "data")
    with pytest.raises(OrchestratorError, match=f"in use by another orchestrator \\(pid {os.getpid()}\\)"):
        create_backend(make_settings(data_dir=tmp_path / "data"))
    first.close()
    backend_of(data_dir=tmp_path / "data")  # free again
